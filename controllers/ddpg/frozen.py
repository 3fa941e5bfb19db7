"""The frozen policy's own inference engine: encoder and actor for one scenario.

At B = 1 on ieee118 the traced torch forward spends most of its time dispatching ~150 small
operations and multiplying the dense N x N graph operators, 98 % of whose entries are zero
(docs/ddpg.md, "Cost"). :class:`FrozenPolicy` takes the weights out of a
:class:`~twin.controllers.ddpg.networks.Policy` once, as float32 copies, and runs the same
model (Eqs. temporal_att to output_ASTGCN, the actor of Eq. action) time-major: per ST
component the attention and the graph convolution on each bus's ball only
(:class:`~twin.controllers.ddpg.stblock.Graph`) in numba kernels, X E, X~ theta and the
temporal convolution as three products on torch's BLAS, then one kernel for the fold, the
output layer and the actor. Four kernels in all, explicit loops of one compiled signature
each (a machine's first run compiles them: see the note above them), fed argument tuples
made once. The arithmetic is the model's but not torch's summation order, so
the action is not bit for bit the torch path's: within a few 1e-6 (tests/test_ddpg_frozen.py
pins it; the closed-loop figures are in docs/ddpg.md, "Cost").

It serves acting only, one scenario at a time: a batch of B scenarios goes through the same
kernels row by row, so each row's action is the one that scenario gets alone (the twin's
batched-equals-lone rule) and a batch costs B single forwards (on ieee118 about half of the
torch path's batched forward at B = 100: 0.11 against 0.25 s an hour of the evaluation
protocol). Training and encoder variants keep the torch path (:meth:`FrozenPolicy.of` returns
None for what it does not cover).
"""

from __future__ import annotations

from typing import cast

import numba
import numpy as np
import torch
from torch import nn

from twin.controllers.ddpg.astgcn import GRAIN_NAMES, MGASTGCN
from twin.controllers.ddpg.networks import Policy

__all__ = ["FrozenPolicy", "window_runs", "fill_window"]

_F32 = np.float32


def _f32(t: torch.Tensor) -> np.ndarray:
    return np.array(t.detach().cpu().numpy(), dtype=_F32, order="C", copy=True)


def _time_matrix(conv) -> tuple[np.ndarray, np.ndarray]:
    """The temporal convolution as (T C_in, T' C_out) and its bias (T' C_out,), its weights
    copied into place (no arithmetic, so the entries are the weights themselves)."""
    if not conv.patch:
        with torch.no_grad():
            mat, bias = conv._matrix()
        return _f32(mat), _f32(bias)
    w = conv.weight.detach().cpu().numpy()                       # (kernel, C_in, C_out)
    kernel, c, co = w.shape
    t, t_out = conv.n_steps, conv.steps_out
    mat = np.zeros((t, c, t_out, co), dtype=_F32)
    for s in range(t_out):
        for k in range(kernel):
            step = s * kernel + k - conv.front                   # the front is zero padding
            if 0 <= step < t:
                mat[step, :, s, :] = w[k]
    return mat.reshape(t * c, t_out * co), np.tile(_f32(conv.bias), t_out)


class _Block:
    """One ST component's weights as the kernels read them (float32, contiguous) and its work
    arrays, torch tensors whose ``numpy()`` views the kernels fill: the three larger matrix
    products go to torch's BLAS, on the thread count the controller set (numba's BLAS would
    start threads of its own).

    Every view and argument tuple a call needs is made once, in :meth:`bind` (for the block's
    input) and here (for its own arrays): a call is the products and the kernels, with no
    conversion in between (Python's share of the forward was ~0.1 ms of ~1 ms)."""

    def __init__(self, block, graph, nbr: np.ndarray, n_valid: np.ndarray) -> None:
        t_att, s_att = block.t_att, block.s_att
        self.has_t, self.has_s = t_att is not None, s_att is not None
        t_params = () if t_att is None else tuple(
            _f32(p) for p in (t_att.u_n, t_att.u_fn, t_att.b_e, t_att.v_e))
        self.u_f = torch.ones(1) if t_att is None else torch.from_numpy(_f32(t_att.u_f))
        # without spatial attention the kernel reads none of these: dummies of the same types
        s_params: tuple[np.ndarray, ...] = (
            (np.ones(1, _F32), *(np.ones((1, 1), _F32) for _ in range(3))) if s_att is None
            else tuple(_f32(p) for p in (s_att.w_t, s_att.w_ft, s_att.v_s, s_att.b_s)))
        self.w_f = torch.ones(1) if s_att is None else torch.from_numpy(_f32(s_att.w_f))
        valid = graph.valid.numpy()
        coef = graph.cheb.double().numpy()[:, np.arange(graph.n)[:, None], graph.nbr.numpy()]
        if s_att is not None:                # T_k scaled as the attention enters it (_ChebConv)
            coef = coef * graph.ball_size.double().numpy()[None, :, None]
        coef = np.ascontiguousarray(np.where(valid[None], coef.astype(_F32), _F32(0.0)))
        theta = block.graph_conv.theta.detach()                                      # (K, F, C)
        k, f, c = theta.shape
        self.theta = torch.from_numpy(_f32(theta.permute(1, 0, 2).reshape(f, k * c)))
        tmat, tbias = _time_matrix(block.time_conv)
        self.tmat, self.tbias = torch.from_numpy(tmat), torch.from_numpy(tbias)
        res = block.residual
        steps = np.arange(block.time_conv.n_steps)[res.first::res.stride].astype(np.int64)
        self.wr = torch.from_numpy(_f32(res.linear.weight.T))
        self.br = torch.from_numpy(_f32(res.linear.bias))
        t, n, co = block.time_conv.n_steps, graph.n, self.br.numel()
        self.shape = (t, n, f)
        self.rhs = torch.empty((t, n))
        self.e_t = torch.empty((t, t))
        self.xa = torch.empty((t, n, f))
        y_steps = torch.empty((t, n, k, c))
        self.picked = torch.empty((steps.size * n, f))
        self.res = torch.empty((steps.size * n, co))
        self.g = torch.empty((n, t * c))
        self.tc = torch.empty((n, steps.size * co))
        self.h = torch.empty((steps.size, n, co))
        self.rhs_flat, self.y_rows = self.rhs.view(-1), y_steps.view(t * n, -1)
        self.xa_rows, self.xa_tn = self.xa.view(t * n, f), self.xa.view(t, n * f)
        # the kernels' arguments but the block input's (bind puts those in)
        self._t_params = (self.rhs.numpy(), *t_params, self.e_t.numpy(), np.empty((t, f), _F32),
                          np.empty((t, n), _F32), np.empty((n, t), _F32), np.empty((t, t), _F32))
        weight = np.ones((n, coef.shape[2]), _F32)          # S, 1 without spatial attention
        self._g_params = (self.rhs.numpy(), y_steps.numpy(), nbr, n_valid, *s_params,
                          self.has_s, coef, weight, np.empty((k, n, t * c), _F32),
                          self.g.numpy())
        self.g_tail = (steps, self.picked.numpy(), np.empty((n, f), _F32),
                       np.empty((n, t), _F32), np.empty(coef.shape[2], _F32))
        self.f_args = (self.tc.numpy(), self.res.numpy(), _f32(block.norm.weight),
                       _f32(block.norm.bias), float(block.norm.eps), self.h.numpy())

    def bind(self, x: torch.Tensor) -> None:
        """Take ``x`` (T, N, F), float32 contiguous, as the input of every later call (its
        values are read at each call: the views share its memory)."""
        self.use(self.binding(x))

    def binding(self, x: torch.Tensor) -> tuple:
        """The views and argument tuples of ``x`` as input (checked), for :meth:`use`."""
        if x.shape != self.shape or x.dtype != torch.float32 or not x.is_contiguous():
            raise ValueError(f"FrozenPolicy: a window must be a contiguous float32 tensor of "
                             f"(B, {', '.join(map(str, self.shape))}), got {x.dtype} "
                             f"{tuple(x.shape)}{'' if x.is_contiguous() else ' (strided)'}")
        t, n, f = self.shape
        xn = x.numpy()
        x_rows = x.view(t * n, f)
        return (x_rows, x.view(t, n * f), (xn, *self._t_params),
                self.xa_rows if self.has_t else x_rows,
                (self.xa.numpy() if self.has_t else xn, *self._g_params, xn, *self.g_tail))

    def use(self, binding: tuple) -> None:
        """Read the input of ``binding`` (:meth:`binding`) from the next call on."""
        self.x_rows, self.x_tn, self.t_args, self.rows, self.g_args = binding

    def __call__(self) -> None:
        """STBlock.forward on the bound input, time-major: (T, N, F) -> ``h`` (T', N, C_t)."""
        if self.has_t:                                                     # X~ = X E
            torch.mv(self.x_rows, self.u_f, out=self.rhs_flat)
            _temporal(*self.t_args)
            torch.mm(self.e_t, self.x_tn, out=self.xa_tn)
        torch.mm(self.rows, self.theta, out=self.y_rows)                   # theta_k X~
        if self.has_s:
            torch.mv(self.rows, self.w_f, out=self.rhs_flat)
        _graph(*self.g_args)
        torch.addmm(self.tbias, self.g, self.tmat, out=self.tc)
        torch.addmm(self.br, self.picked, self.wr, out=self.res)          # the residual
        _finish(*self.f_args)


class FrozenPolicy:
    """A :class:`Policy`'s action for one scenario, ``policy(x, recent, daily, weekly)``, on
    weights taken out once (later changes to the policy's weights are not seen).

    ``x`` is the state's node part (B, K [+ K_h]) and the windows time-major
    (B, T, N, F'), float32 contiguous torch tensors (what ``DDPGController`` builds for it);
    returns the tanh action (B, 2 n_gen) float32 as a new numpy array, row by row (each row
    the bits it has alone). The engine keeps views of the last tensors it was given, per row:
    called again with the same ones (the controller's work arrays), it reads their new values
    without making any view again.
    """

    def __init__(self, policy: Policy) -> None:
        enc = policy.encoder
        assert isinstance(enc, MGASTGCN)
        graph = enc.graph
        nbr = np.ascontiguousarray(graph.nbr.numpy().astype(np.int64))
        n_valid = graph.valid.numpy().sum(axis=1).astype(np.int64)
        self.grains = [[_Block(b, graph, nbr, n_valid)
                        for b in cast(nn.ModuleList, enc.blocks[name])] for name in GRAIN_NAMES]
        for blocks in self.grains:                   # each later block reads the one before
            for before, block in zip(blocks, blocks[1:]):
                block.bind(before.h)
        self.blocks = [b for blocks in self.grains for b in blocks]
        folds = [cast(nn.Linear, enc.fold[name]) for name in GRAIN_NAMES]
        linears = [m for m in policy.actor.net if isinstance(m, nn.Linear)]
        n, nd = graph.n, folds[0].bias.numel()
        self._head_params = (
            tuple(blocks[-1].h.numpy() for blocks in self.grains),
            tuple(_f32(f.weight.T) for f in folds), tuple(_f32(f.bias) for f in folds),
            _f32(enc.fc.weight.T), _f32(enc.fc.bias),
            tuple((_f32(m.weight.T), _f32(m.bias), np.empty(m.out_features, _F32))
                  for m in linears),
            np.empty(n * 3 * nd, _F32), np.empty(nd, _F32), np.empty(nd, _F32),
            np.empty(enc.fc.out_features, _F32), np.empty(linears[0].in_features, _F32))
        self.n_actions = linears[-1].out_features
        self.n_state = linears[0].in_features - enc.fc.out_features
        self._inputs: tuple[torch.Tensor, ...] = ()
        self._rows: list[tuple] = []
        self.head_args: tuple = ()

    @classmethod
    def of(cls, policy: Policy) -> "FrozenPolicy | None":
        """The engine for ``policy``, or None where it does not apply: an encoder other than
        :class:`MGASTGCN`, attention over every bus (scope ``"all"``), or an actor that is not
        Linear / ReLU layers ending in a Linear."""
        enc = policy.encoder
        if type(enc) is not MGASTGCN or enc.config.attention_scope != "ball":
            return None
        layers = list(policy.actor.net)
        want = [nn.Linear, nn.ReLU] * (len(layers) // 2) + [nn.Linear]
        if [type(m) for m in layers] != want:
            return None
        return cls(policy)

    def _bind(self, inputs: tuple[torch.Tensor, ...]) -> None:
        """Views of ``inputs`` (x and the three windows) for the kernels, row by row, checked:
        they read without bounds checks."""
        self._inputs = ()                    # until every row's views are made
        x = inputs[0]
        if (x.ndim != 2 or x.shape[1] != self.n_state or x.dtype != torch.float32
                or not x.is_contiguous()):
            raise ValueError(f"FrozenPolicy: the state must be a contiguous float32 tensor of "
                             f"(B, {self.n_state}), got {x.dtype} {tuple(x.shape)}")
        n_rows = x.shape[0]
        for window in inputs[1:]:
            if window.shape[0] != n_rows:
                raise ValueError(f"FrozenPolicy: every window must have the state's {n_rows} "
                                 f"row(s), got {tuple(window.shape)}")
        self._rows = [([blocks[0].binding(window[i]) for blocks, window in
                        zip(self.grains, inputs[1:])], (x[i].numpy(), *self._head_params))
                      for i in range(n_rows)]
        self._use(self._rows[0])
        self._inputs = inputs

    def _use(self, row: tuple) -> None:
        bindings, self.head_args = row
        for blocks, binding in zip(self.grains, bindings):
            blocks[0].use(binding)

    def __call__(self, x: torch.Tensor, recent: torch.Tensor, daily: torch.Tensor,
                 weekly: torch.Tensor) -> np.ndarray:
        bound = self._inputs
        if not bound or (x is not bound[0] or recent is not bound[1] or daily is not bound[2]
                         or weekly is not bound[3]):
            self._bind((x, recent, daily, weekly))
        rows = self._rows
        action = np.empty((len(rows), self.n_actions), _F32)
        for i, row in enumerate(rows):
            if len(rows) > 1:                # one row's views are in place from the binding
                self._use(row)
            for block in self.blocks:
                block()
            _head(*self.head_args + (action[i:i + 1],))
        return action


# The kernels are explicit loops, one compiled signature each: numba types and lowers numpy
# array expressions (a + b, np.exp(v), x.max(), slices assigned from arrays) into far more code
# than a loop, seconds of compile on a machine's first run. Each keeps the float32 operations,
# and the order of every sum, of the array expressions it replaced, so its results are the
# same bits: a sum runs from 0 in its index's order, sigmoid(v) is 1 / (1 + exp(-v)).


@numba.njit(cache=True, error_model="numpy")
def _temporal(x, rhs_tn, u_n, u_fn, b_e, v_e, e_t, a, lhs, rhs, e):
    """E^T (T, T) of Eqs. temporal_att, temporal_att_softmax, into ``e_t``, for x time-major
    (T, N, F) and its features folded by U_F, rhs_tn (T, N); ``a`` (T, F), ``lhs`` (T, N),
    ``rhs`` (N, T) and ``e`` (T, T) are work arrays."""
    t_n, n, f = x.shape
    for t in range(t_n):                 # rows as views in the inner loops: they vectorise
        a_t, lhs_t = a[t], lhs[t]
        for q in range(f):
            a_t[q] = 0.0
        for i in range(n):                                                 # U_1 X
            u, x_ti = u_n[i], x[t, i]
            for q in range(f):
                a_t[q] += u * x_ti[q]
            lhs_t[i] = 0.0
        for q in range(f):                                                 # (U_1 X) U_2
            av, u_q = a_t[q], u_fn[q]
            for i in range(n):
                lhs_t[i] += av * u_q[i]
    for s in range(t_n):                 # rhs_tn's transpose: the sums below run along its
        for i in range(n):               # rows, s innermost
            rhs[i, s] = rhs_tn[s, i]
    for t in range(t_n):
        row = e[t]
        for s in range(t_n):
            row[s] = 0.0
        for i in range(n):
            av, rhs_i = lhs[t, i], rhs[i]
            for s in range(t_n):
                row[s] += av * rhs_i[s]
        for s in range(t_n):
            v = row[s] + b_e[t, s]
            row[s] = v_e[t, s] * (np.float32(1.0) / (np.float32(1.0) + np.exp(-v)))
    for s in range(t_n):                                                   # softmax over sources
        top = e[0, s]
        for t in range(1, t_n):
            if e[t, s] > top:
                top = e[t, s]
        total = np.float32(0.0)
        for t in range(t_n):
            e[t, s] = np.exp(e[t, s] - top)
            total += e[t, s]
        for t in range(t_n):
            e_t[s, t] = e[t, s] / total


@numba.njit(cache=True, error_model="numpy")
def _graph(xa, rhs_tn, y_steps, nbr, n_valid, w_t, w_ft, v_s, b_s, has_s, coef, weight,  # noqa: C901 (one kernel, not two: each costs ~0.2 s of compile on a first run)
           y, g, x, steps, picked, fold, lhs, logit):
    """The attended graph convolution, Eq. spatial_graph_conv_rewrite, into g (N, T C):
    S on the balls (Eqs. spatial_att, spatial_att_softmax) of X~ (T, N, F) into ``weight``
    (N, D) where ``has_s`` (else its ones: the same bits as T_k alone), times T_k's entries,
    applied to y = X~ theta_k (T, N, K, C) per bus over its ball, ReLU; rhs_tn (T, N) is X~
    folded by W_F, ``y`` (K, N, T C) the work array y is laid out in per order and bus, so
    each ball's sum runs over rows of T C values. Also the residual's input: the block input
    x's time ``steps`` (T, N, F) into ``picked`` (T' N, F). ``fold`` (N, F), ``lhs`` (N, T)
    and ``logit`` (D,) are work arrays."""
    t_n, n, f = xa.shape
    if has_s:
        for i in range(n):                                                 # X~ w_1
            for q in range(f):
                fold[i, q] = 0.0
        for t in range(t_n):
            wv = w_t[t]
            for i in range(n):
                fold_i, xa_ti = fold[i], xa[t, i]
                for q in range(f):
                    fold_i[q] += wv * xa_ti[q]
        for i in range(n):                                                 # (X~ w_1) W_2
            lhs_i = lhs[i]
            for t in range(t_n):
                lhs_i[t] = 0.0
            for q in range(f):
                av, w_q = fold[i, q], w_ft[q]
                for t in range(t_n):
                    lhs_i[t] += av * w_q[t]
        for i in range(n):
            m = n_valid[i]
            for d in range(m):
                j = nbr[i, d]
                total = np.float32(0.0)
                for t in range(t_n):
                    total += lhs[i, t] * rhs_tn[t, j]
                v = total + b_s[i, d]
                logit[d] = v_s[i, d] * (np.float32(1.0) / (np.float32(1.0) + np.exp(-v)))
            top = logit[0]
            for d in range(1, m):
                if logit[d] > top:
                    top = logit[d]
            total = np.float32(0.0)
            for d in range(m):
                logit[d] = np.exp(logit[d] - top)
                total += logit[d]
            for d in range(m):
                weight[i, d] = logit[d] / total
    k, c = y_steps.shape[2], y_steps.shape[3]
    for jj in range(k):                  # in y's order: its writes run on, 2x faster a copy
        for i in range(n):
            row = y[jj, i]
            for t in range(t_n):
                src = y_steps[t, i, jj]
                for q in range(c):
                    row[t * c + q] = src[q]
    width = g.shape[1]
    for i in range(n):
        out = g[i]
        for m in range(width):
            out[m] = 0.0
        for jj in range(k):
            for d in range(n_valid[i]):
                a = coef[jj, i, d] * weight[i, d]
                src = y[jj, nbr[i, d]]
                for m in range(width):
                    out[m] += a * src[m]
        for m in range(width):
            out[m] = max(out[m], np.float32(0.0))
    for s in range(steps.size):
        src = x[steps[s]]
        for i in range(n):
            for q in range(f):
                picked[s * n + i, q] = src[i, q]


@numba.njit(cache=True, error_model="numpy")
def _finish(tc, res, ln_w, ln_b, eps, h):
    """The temporal convolution's output tc (N, T' C_t) plus the strided 1 x 1 residual
    res (T' N, C_t), biases in, ReLU, layer norm over the channels, into h (T', N, C_t)."""
    t_out, n, co = h.shape
    for s in range(t_out):
        for i in range(n):
            mean = np.float32(0.0)
            for o in range(co):
                v = max(tc[i, s * co + o] + res[s * n + i, o], np.float32(0.0))
                h[s, i, o] = v
                mean += v
            mean /= co
            var = np.float32(0.0)
            for o in range(co):
                dv = h[s, i, o] - mean
                var += dv * dv
            inv = np.float32(1.0) / np.sqrt(var / co + np.float32(eps))
            for o in range(co):
                h[s, i, o] = (h[s, i, o] - mean) * inv * ln_w[o] + ln_b[o]


@numba.njit(cache=True, error_model="numpy")
def _head(x, hs, fold_w, fold_b, fc_w, fc_b, actor, fused, part, step, y, v, action):  # noqa: C901
    """Each grain's last output (T', N, C_t) folded per bus and the folds side by side into
    ``fused`` (N 3 n_d,), the output layer with ReLU (Eq. output_ASTGCN), then the actor on
    [x, y] (``v``): the tanh action into ``action`` (1, 2 n_gen). Each fold is a sum over T'
    of per-step sums over C_t (``part``, ``step``: (n_d,)); each product is rows of the
    weights added into its own output array (``y``; ``actor``: (W, b, out) each), the inner
    loop along a row (vectorised, every sum's order kept). One kernel, not three: each
    compiled function costs about 0.2 s on a machine's first run."""
    n = hs[0].shape[1]
    nd = fold_b[0].size
    for grain in range(3):
        h, w, b = hs[grain], fold_w[grain], fold_b[grain]
        t_out, _, co = h.shape
        for i in range(n):
            for c in range(nd):
                part[c] = 0.0
            for s in range(t_out):
                for c in range(nd):
                    step[c] = 0.0
                for q in range(co):
                    hv = h[s, i, q]
                    row = w[s * co + q]
                    for c in range(nd):
                        step[c] += hv * row[c]
                for c in range(nd):
                    part[c] += step[c]
            for c in range(nd):
                fused[i * 3 * nd + grain * nd + c] = part[c] + b[c]
    k = x.size
    for j in range(y.size):
        y[j] = 0.0
    for q in range(fused.size):
        av = fused[q]
        row = fc_w[q]
        for j in range(y.size):
            y[j] += av * row[j]
    for q in range(v.size):                                                # [x, y]
        v[q] = x[q] if q < k else max(y[q - k] + fc_b[q - k], np.float32(0.0))
    last = len(actor) - 1
    for layer, (w, b, out) in enumerate(actor):
        for j in range(out.size):
            out[j] = 0.0
        for q in range(v.size):
            av = v[q]
            if av == 0.0:           # a ReLU's zero: adding its products would add +-0, so
                continue            # every sum is the same bits without reading its row
            row = w[q]
            for j in range(out.size):
                out[j] += av * row[j]
        for j in range(out.size):
            out[j] = out[j] + b[j] if layer == last else max(out[j] + b[j], np.float32(0.0))
        v = out
    for j in range(v.size):
        action[0, j] = np.tanh(v[j])


def window_runs(keep: np.ndarray) -> np.ndarray:
    """(R, 3) ``[source, target, length]`` of each run of consecutive kept entries of a bus
    feature mask ``keep`` (N, F'): where it starts among an hour's K kept entries (the order
    of ``flat_keep``), where in the hour's flattened (N F') row, and how many entries long."""
    flat = np.flatnonzero(np.asarray(keep, dtype=bool).ravel())
    if not flat.size:
        return np.zeros((0, 3), dtype=np.int64)
    start = np.flatnonzero(np.diff(flat, prepend=-2) != 1)       # a kept entry after a gap
    length = np.diff(np.append(start, flat.size))
    return np.ascontiguousarray(np.stack([start, flat[start], length], axis=1), dtype=np.int64)


@numba.njit(cache=True, error_model="numpy")
def fill_window(hist, rows, runs, out):
    """A time-major window (T, N F') of one scenario's normalised hours ``hist`` (R, K): hour
    ``rows[t]``'s kept entries copied run by run (:func:`window_runs`) into ``out[t]``; the
    entries no run covers are left as they are (zero in the controller's work arrays). Copies
    only, so the window holds the history's values themselves. The offsets are unsigned: with
    signed ones numba checks every index for a negative one, a branch that stops the copy
    from vectorising (3.5x slower)."""
    for t in range(rows.size):
        src = hist[rows[t]]
        dst = out[t]
        for r in range(runs.shape[0]):
            a, b, m = np.uint64(runs[r, 0]), np.uint64(runs[r, 1]), np.uint64(runs[r, 2])
            for j in range(m):
                dst[b + j] = src[a + j]
