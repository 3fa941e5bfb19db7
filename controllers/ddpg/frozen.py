"""The frozen policy's own inference engine: encoder and actor for one scenario.

At B = 1 on ieee118 the traced torch forward spends most of its time dispatching ~150 small
operations and multiplying the dense N x N graph operators, 98 % of whose entries are zero
(docs/ddpg.md, "Cost"). :class:`FrozenPolicy` takes the weights out of a
:class:`~twin.controllers.ddpg.networks.Policy` once, as float32 copies, and runs the same
model (Eqs. temporal_att to output_ASTGCN, the actor of Eq. action) time-major: per ST
component the attention and the graph convolution on each bus's ball only
(:class:`~twin.controllers.ddpg.stblock.Graph`) in numba kernels, X E, X~ theta and the
temporal convolution as three products on torch's BLAS, then one kernel for the fold, the
output layer and the actor. The arithmetic is the model's but not torch's summation order, so
the action is not bit for bit the torch path's: within a few 1e-6 (tests/test_ddpg_frozen.py
pins it; the closed-loop figures are in docs/ddpg.md, "Cost").

It serves acting only: training, batches of more than one scenario and encoder variants keep
the torch path (:meth:`FrozenPolicy.of` returns None for what it does not cover).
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
    """One ST component's weights as the kernels read them (float32, contiguous; dummies where
    the block has no spatial attention) and its work arrays, torch tensors whose ``numpy()``
    views the kernels fill: the three larger matrix products go to torch's BLAS, on the
    thread count the controller set (numba's BLAS would start threads of its own)."""

    def __init__(self, block, graph) -> None:
        one, one2 = np.ones(1, _F32), np.ones((1, 1), _F32)
        t_att, s_att = block.t_att, block.s_att
        self.has_t, self.has_s = t_att is not None, s_att is not None
        t_params: tuple[np.ndarray, ...] = (one, one2, one2, one2) if t_att is None else tuple(
            _f32(p) for p in (t_att.u_n, t_att.u_fn, t_att.b_e, t_att.v_e))
        self.u_n, self.u_fn, self.b_e, self.v_e = t_params
        self.u_f = torch.ones(1) if t_att is None else torch.from_numpy(_f32(t_att.u_f))
        s_params: tuple[np.ndarray, ...] = (one, one2, one2, one2) if s_att is None else tuple(
            _f32(p) for p in (s_att.w_t, s_att.w_ft, s_att.v_s, s_att.b_s))
        self.w_t, self.w_ft, self.v_s, self.b_s = s_params
        self.w_f = torch.ones(1) if s_att is None else torch.from_numpy(_f32(s_att.w_f))
        nbr, valid = graph.nbr.numpy(), graph.valid.numpy()
        coef = graph.cheb.double().numpy()[:, np.arange(graph.n)[:, None], nbr]      # (K, N, D)
        if s_att is not None:                # T_k scaled as the attention enters it (_ChebConv)
            coef = coef * graph.ball_size.double().numpy()[None, :, None]
        self.coef = np.ascontiguousarray(np.where(valid[None], coef.astype(_F32), _F32(0.0)))
        theta = block.graph_conv.theta.detach()                                      # (K, F, C)
        k, f, self.c = theta.shape
        self.theta = torch.from_numpy(_f32(theta.permute(1, 0, 2).reshape(f, k * self.c)))
        tmat, tbias = _time_matrix(block.time_conv)
        self.tmat, self.tbias = torch.from_numpy(tmat), torch.from_numpy(tbias)
        res = block.residual
        self.steps = np.arange(block.time_conv.n_steps)[res.first::res.stride].astype(np.int64)
        self.steps_t = torch.from_numpy(self.steps)
        self.wr = torch.from_numpy(_f32(res.linear.weight.T))
        self.br = torch.from_numpy(_f32(res.linear.bias))
        self.ln_w, self.ln_b = _f32(block.norm.weight), _f32(block.norm.bias)
        self.eps = float(block.norm.eps)
        t, n, co = block.time_conv.n_steps, graph.n, self.br.numel()
        self.xa = torch.empty((t, n, f))
        self.y_steps = torch.empty((t, n, k, self.c))
        self.rhs = torch.empty((t, n))
        self.y = torch.empty((k, n, t * self.c))
        self.picked = torch.empty((self.steps.size, n, f))
        self.res = torch.empty((self.steps.size * n, co))
        self.g = torch.empty((n, t * self.c))
        self.tc = torch.empty((n, self.steps.size * co))
        self.h = torch.empty((self.steps.size, n, co))
        # numpy views of the work arrays and flat views for the products, made once
        self.np = {name: getattr(self, name).numpy() for name in
                   ("xa", "y_steps", "y", "rhs", "g", "tc", "res", "h")}
        self.rhs_flat, self.xa_rows = self.rhs.view(-1), self.xa.view(t, n * f)
        self.y_rows, self.picked_rows = self.y_steps.view(t * n, -1), self.picked.view(-1, f)

    def __call__(self, x: torch.Tensor, nbr: np.ndarray, n_valid: np.ndarray) -> torch.Tensor:
        """STBlock.forward on one scenario, time-major: (T, N, F) -> (T', N, C_t)."""
        t, n, f = x.shape
        w = self.np
        xn, rows = x.numpy(), x.view(t * n, f)
        xa, xa_np = x, xn
        if self.has_t:                                                     # X~ = X E
            torch.mv(rows, self.u_f, out=self.rhs_flat)
            e_t = _temporal(xn, w["rhs"], self.u_n, self.u_fn, self.b_e, self.v_e)
            torch.mm(torch.from_numpy(e_t), x.view(t, n * f), out=self.xa_rows)
            xa, xa_np = self.xa, w["xa"]
            rows = xa.view(t * n, f)
        torch.mm(rows, self.theta, out=self.y_rows)                        # theta_k X~
        if self.has_s:
            torch.mv(rows, self.w_f, out=self.rhs_flat)
        _graph(xa_np, w["rhs"], w["y_steps"], nbr, n_valid, self.w_t, self.w_ft, self.v_s,
               self.b_s, self.has_s, self.coef, w["y"], w["g"])
        torch.addmm(self.tbias, self.g, self.tmat, out=self.tc)
        torch.index_select(x, 0, self.steps_t, out=self.picked)            # the residual's steps
        torch.addmm(self.br, self.picked_rows, self.wr, out=self.res)
        _finish(w["tc"], w["res"], self.ln_w, self.ln_b, self.eps, w["h"])
        return self.h


class FrozenPolicy:
    """A :class:`Policy`'s action for one scenario, ``policy(x, recent, daily, weekly)``, on
    weights taken out once (later changes to the policy's weights are not seen).

    ``x`` is the state's node part (1, K [+ K_h]) and the windows time-major
    (1, T, N, F'), float32 contiguous torch tensors (what ``DDPGController`` builds for it);
    returns the tanh action (1, 2 n_gen) float32 as a numpy array.
    """

    def __init__(self, policy: Policy) -> None:
        enc = policy.encoder
        assert isinstance(enc, MGASTGCN)
        graph = enc.graph
        self.nbr = np.ascontiguousarray(graph.nbr.numpy().astype(np.int64))
        self.n_valid = graph.valid.numpy().sum(axis=1).astype(np.int64)
        self.grains = [[_Block(b, graph) for b in cast(nn.ModuleList, enc.blocks[name])]
                       for name in GRAIN_NAMES]
        folds = [cast(nn.Linear, enc.fold[name]) for name in GRAIN_NAMES]
        self.fold = [(_f32(f.weight.T), _f32(f.bias)) for f in folds]
        self.fc = (_f32(enc.fc.weight.T), _f32(enc.fc.bias))
        linears = [m for m in policy.actor.net if isinstance(m, nn.Linear)]
        self.actor = tuple((_f32(m.weight.T), _f32(m.bias)) for m in linears)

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

    def __call__(self, x: torch.Tensor, recent: torch.Tensor, daily: torch.Tensor,
                 weekly: torch.Tensor) -> np.ndarray:
        hs = []
        for blocks, h in zip(self.grains, (recent, daily, weekly)):
            h = h[0]
            for block in blocks:
                h = block(h, self.nbr, self.n_valid)
            hs.append(h.numpy())
        (f0, b0), (f1, b1), (f2, b2) = self.fold
        return _head(x[0].numpy(), hs[0], f0, b0, hs[1], f1, b1, hs[2], f2, b2,
                     self.fc[0], self.fc[1], self.actor)[None]


@numba.njit(cache=True)
def _mm(a, b):
    """a @ b for C-contiguous float32 (m, k) and (k, n), row by row as sums of b's rows: no
    BLAS (its threads stall on a busy machine), and each entry summed in k's order, so the
    result does not depend on the vector width of the processor."""
    m, kk = a.shape
    out = np.zeros((m, b.shape[1]), dtype=np.float32)
    for i in range(m):
        row = out[i]
        for q in range(kk):
            av = a[i, q]
            brow = b[q]
            for j in range(row.size):
                row[j] += av * brow[j]
    return out


@numba.njit(cache=True)
def _vm(v, b):
    """v @ b for a float32 vector (k,) and C-contiguous (k, n), as :func:`_mm`."""
    out = np.zeros(b.shape[1], dtype=np.float32)
    for q in range(v.size):
        av = v[q]
        brow = b[q]
        for j in range(out.size):
            out[j] += av * brow[j]
    return out


@numba.njit(cache=True)
def _dot(a, b):
    total = np.float32(0.0)
    for q in range(a.size):
        total += a[q] * b[q]
    return total


@numba.njit(cache=True)
def _sigmoid(v):
    return _F32(1.0) / (_F32(1.0) + np.exp(-v))


@numba.njit(cache=True)
def _temporal(x, rhs_tn, u_n, u_fn, b_e, v_e):
    """E^T (T, T) of Eqs. temporal_att, temporal_att_softmax for x time-major (T, N, F) and
    its features folded by U_F, rhs_tn (T, N)."""
    t_n, n, f = x.shape
    a = np.zeros((t_n, f), dtype=np.float32)
    for t in range(t_n):
        for i in range(n):
            u = u_n[i]
            for q in range(f):
                a[t, q] += u * x[t, i, q]
    lhs = _mm(a, u_fn)                                                     # (T, N)
    e = v_e * _sigmoid(_mm(lhs, np.ascontiguousarray(rhs_tn.T)) + b_e)
    e_t = np.empty((t_n, t_n), dtype=np.float32)
    for j in range(t_n):                                                   # softmax over sources
        top = e[:, j].max()
        col = np.exp(e[:, j] - top)
        total = col.sum()
        for i in range(t_n):       # element by element: no array-to-slice copy (see _fold)
            e_t[j, i] = col[i] / total
    return e_t


@numba.njit(cache=True)
def _graph(xa, rhs_tn, y_steps, nbr, n_valid, w_t, w_ft, v_s, b_s, has_s, coef, y, g):
    """The attended graph convolution, Eq. spatial_graph_conv_rewrite, into g (N, T C):
    S on the balls (Eqs. spatial_att, spatial_att_softmax) of X~ (T, N, F), times T_k's
    entries, applied to y = X~ theta_k (T, N, K, C) per bus over its ball, ReLU; rhs_tn
    (T, N) is X~ folded by W_F, ``y`` (K, N, T C) the work array y is laid out in per order
    and bus, so each ball's sum runs over rows of T C values."""
    t_n, n, f = xa.shape
    k, _, d_max = coef.shape
    amat = coef.copy()
    if has_s:
        fold = _vm(w_t, xa.reshape(t_n, n * f)).reshape(n, f)
        lhs = _mm(fold, w_ft)                                              # (N, T)
        rhs = np.ascontiguousarray(rhs_tn.T)                               # (N, T)
        logit = np.empty(d_max, dtype=np.float32)
        for i in range(n):
            m = n_valid[i]
            for d in range(m):
                logit[d] = v_s[i, d] * _sigmoid(_dot(lhs[i], rhs[nbr[i, d]]) + b_s[i, d])
            top = logit[:m].max()
            total = np.float32(0.0)
            for d in range(m):
                logit[d] = np.exp(logit[d] - top)
                total += logit[d]
            for d in range(m):
                s = logit[d] / total
                for jj in range(k):
                    amat[jj, i, d] = coef[jj, i, d] * s
    c = y_steps.shape[3]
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
        out[:] = 0.0
        for jj in range(k):
            for d in range(n_valid[i]):
                a = amat[jj, i, d]
                src = y[jj, nbr[i, d]]
                for m in range(width):
                    out[m] += a * src[m]
        for m in range(width):
            out[m] = max(out[m], np.float32(0.0))


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def _fold(h, w, b, out, at):
    """One grain's last output (T', N, C_t) folded per bus into ``out[:, at:at + nd]``."""
    t_out, n, co = h.shape
    nd = b.size
    part = np.zeros((n, nd), dtype=np.float32)
    for s in range(t_out):
        part += _mm(h[s], w[s * co:(s + 1) * co])
    # element by element: a slice assigned from an array brings in numba's shape-error
    # message (string formatting), about a second of compile on a machine's first run
    for i in range(n):
        for c in range(nd):
            out[i, at + c] = part[i, c] + b[c]


@numba.njit(cache=True)
def _head(x, h0, f0, b0, h1, f1, b1, h2, f2, b2, fc_w, fc_b, actor):
    """Each grain folded per bus, concatenated, the output layer with ReLU (Eq. output_ASTGCN),
    then the actor on [x, y]: the tanh action (2 n_gen,)."""
    n = h0.shape[1]
    nd = b0.size
    fused = np.empty((n, 3 * nd), dtype=np.float32)
    _fold(h0, f0, b0, fused, np.int64(0))       # not a literal: one compiled _fold
    _fold(h1, f1, b1, fused, nd)
    _fold(h2, f2, b2, fused, 2 * nd)
    y = np.maximum(_vm(fused.reshape(-1), fc_w) + fc_b, np.float32(0.0))
    v = np.concatenate((x, y))
    last = len(actor) - 1
    for i, (w, b) in enumerate(actor):
        v = _vm(v, w) + b
        if i < last:
            v = np.maximum(v, np.float32(0.0))
    return np.tanh(v)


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


@numba.njit(cache=True)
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
