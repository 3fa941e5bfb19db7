"""One ST component of the MG-ASTGCN (paper Sec. III-A, Fig. structure_ST_component) and its parts.

- :class:`Graph`: the index structure of the Chebyshev polynomials T_k(L~) of
  Eq. spatial_graph_conv_rewrite (each bus's ball within K-1 hops, each
  order's diagonal and edges), derived once from the polynomials.
- temporal attention E (Eqs. temporal_att, temporal_att_softmax) and spatial
  attention S (Eqs. spatial_att, spatial_att_softmax);
- the attended Chebyshev convolution ReLU(sum_k theta_k [T_k(L~) * S] X~)
  (Eq. spatial_graph_conv_rewrite), on each order's nonzeros for a large
  batch, dense N x N operators for a small one;
- the temporal convolution h_theta (Eq. temporal_conv) and ASTGCN's strided
  1 x 1 residual;
- :class:`STBlock`, one ST component of them.

The encoder that stacks them is :mod:`twin.controllers.ddpg.astgcn`; the shapes,
softmax axes and scalings chosen where the paper is loose, and what each
speed choice costs: docs/astgcn.md.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as fn

__all__ = ["Graph", "STBlock", "steps_after", "DENSE_LIMIT"]

DENSE_LIMIT = 1 << 17
"""Batch x N x N up to which the graph convolution uses dense N x N operators (B = 1 inference)."""


def steps_after(n_steps: int, stride: int) -> int:
    """Length of a time axis of ``n_steps`` after a block of ``stride``: ceil(n_steps / stride)."""
    # both temporal convolutions (kernel 3 / patch) and the residual keep ceil(T / stride) steps
    return -(-n_steps // stride)


class Graph(nn.Module):
    """Index structure of the Chebyshev polynomials, derived once from ``cheb`` (K, N, N).

    The *ball* of bus i is the support of row i of any T_k: the buses within
    K-1 hops, itself included. Attention on the ball is held padded, (B, N, D)
    with D the largest ball, column d of row i being bus ``nbr[i, d]``. Order k
    is its diagonal ``diag{k}`` (N,) and its off-diagonal entries: edges
    ``rows{k}``/``cols{k}`` with values ``vals{k}`` and their position
    ``slot{k}`` in the flattened (N * D) ball layout. Buffers are not saved:
    they follow from the (saved) polynomials.
    """

    cheb: torch.Tensor              # buffers (register_buffer, via _buffer), named for a type checker
    cheb_ball: torch.Tensor
    cheb_all: torch.Tensor
    ball: torch.Tensor
    outside_ball: torch.Tensor
    nbr: torch.Tensor
    valid: torch.Tensor
    ball_flat: torch.Tensor
    ball_size: torch.Tensor
    self_slot: torch.Tensor
    valid_slots: torch.Tensor
    valid_flat: torch.Tensor

    def __init__(self, cheb: torch.Tensor, *, rtol: float = 1e-9) -> None:
        super().__init__()
        c = cheb.detach().cpu().double().numpy()
        k, n, _ = c.shape
        # T_1 of a tree has a zero diagonal up to rounding (lambda_max = 2): drop such dust
        support = np.abs(c) > rtol * np.abs(c).reshape(k, -1).max(axis=1)[:, None, None]
        ball = support.any(axis=0) | np.eye(n, dtype=bool)
        size = ball.sum(axis=1)
        d = int(size.max())
        valid = np.arange(d)[None, :] < size[:, None]
        # each row's ball in ascending bus order, padded with the bus itself
        nbr = np.where(valid, np.argsort(~ball, axis=1, kind="stable")[:, :d], np.arange(n)[:, None])
        slot_of = np.full((n, n), -1)
        slot_of[np.nonzero(valid)[0], nbr[valid]] = np.nonzero(valid)[1]
        self.k, self.n, self.d = k, n, d
        self._buffer("cheb", c.astype(np.float32))
        # T_k scaled as the attention enters it (see _ChebConv), per scope, for the dense path
        self._buffer("cheb_ball", (c * size[None, :, None]).astype(np.float32))
        self._buffer("cheb_all", (c * n).astype(np.float32))
        self._buffer("ball", ball)
        self._buffer("outside_ball", ~ball)          # the dense path's mask, not rebuilt per call
        self._buffer("nbr", nbr)
        self._buffer("valid", valid)
        self._buffer("ball_flat", (np.arange(n)[:, None] * n + nbr).ravel())
        self._buffer("ball_size", size.astype(np.float32))
        self._buffer("self_slot", np.arange(n) * d + slot_of[np.arange(n), np.arange(n)])
        self._buffer("valid_slots", np.flatnonzero(valid.ravel()))
        self._buffer("valid_flat", (np.arange(n)[:, None] * n + nbr).ravel()[valid.ravel()])
        self.has_diag, self.has_edges = [], []
        for j in range(k):
            off = support[j] & ~np.eye(n, dtype=bool)
            rows, cols = np.nonzero(off)
            self._buffer(f"diag{j}", np.where(support[j].diagonal(), c[j].diagonal(), 0.0).astype(np.float32))
            self._buffer(f"rows{j}", rows)
            self._buffer(f"cols{j}", cols)
            self._buffer(f"vals{j}", c[j][rows, cols].astype(np.float32))
            self._buffer(f"slot{j}", rows * d + slot_of[rows, cols])
            self.has_diag.append(bool(support[j].diagonal().any()))
            self.has_edges.append(rows.size > 0)

    def _buffer(self, name: str, value: np.ndarray) -> None:
        self.register_buffer(name, torch.as_tensor(value), persistent=False)

    def prefers_dense(self, batch: int) -> bool:
        """Dense N x N operators for a small batch: fewer, larger operations (same result)."""
        return batch * self.n * self.n <= DENSE_LIMIT

    def order(self, j: int) -> tuple[torch.Tensor, ...]:
        """(diag, rows, cols, vals, slot) of T_j."""
        return tuple(getattr(self, f"{name}{j}") for name in ("diag", "rows", "cols", "vals", "slot"))

    def to_dense(self, s_ball: torch.Tensor) -> torch.Tensor:
        """Ball layout (..., N, D) scattered into (..., N, N), zero outside the balls."""
        lead = s_ball.shape[:-2]
        flat = s_ball.reshape(-1, self.n * self.d)
        out = flat.new_zeros(flat.shape[0], self.n * self.n)
        out[:, self.valid_flat] = flat[:, self.valid_slots]
        return out.view(*lead, self.n, self.n)

    def to_ball(self, dense: torch.Tensor) -> torch.Tensor:
        """(..., N, N) read on the balls, (..., N, D) (padding slots repeat the diagonal)."""
        lead = dense.shape[:-2]
        return dense.reshape(-1, self.n * self.n)[:, self.ball_flat].view(*lead, self.n, self.d)


def _messages(coef: torch.Tensor, y: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """out[b, i] = sum over edges e with rows[e] = i of coef[b, e] * y[b, cols[e]].

    One gather and one index_add over the edge list of a Chebyshev order, batch
    and time (and channels) together in the last axis: (B, N, W) -> (B, N, W).
    Autograd's backward is the same two operations the other way round.
    """
    gathered = y.index_select(1, cols)                                  # (B, E, W)
    return y.new_zeros(y.shape).index_add(1, rows, gathered * coef.unsqueeze(-1))


class _TemporalAttention(nn.Module):
    """E of Eqs. temporal_att, temporal_att_softmax: (B, T, T), each column summing to 1.

    E = V_e * sigmoid((X^T U_N) U_FN (U_F X) + b_e): U_N (N,) folds the buses,
    U_FN (F, N) and U_F (F,) the features. The segment is attended as
    X~ = X E (Sec. III-A-2): column j of E mixes the input steps into step j,
    so the softmax runs over the source axis (-2) and every attended step is a
    convex combination of input steps (see "Ambiguities" in docs/astgcn.md).
    """

    def __init__(self, n_nodes: int, n_features: int, n_steps: int) -> None:
        super().__init__()
        # scales keep each contraction O(1) for O(1) inputs, so the sigmoid starts unsaturated
        self.u_n = nn.Parameter(torch.randn(n_nodes) / math.sqrt(n_nodes))
        self.u_fn = nn.Parameter(torch.randn(n_features, n_nodes) / math.sqrt(n_features * n_nodes))
        self.u_f = nn.Parameter(torch.randn(n_features) / math.sqrt(n_features))
        self.b_e = nn.Parameter(torch.zeros(n_steps, n_steps))
        self.v_e = nn.Parameter(nn.init.xavier_uniform_(torch.empty(n_steps, n_steps)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, t, f = x.shape
        # every contraction is a flat matrix product on a contiguous view: einsum's
        # broadcasting backward over the short feature axis is tens of times slower
        lhs = torch.bmm(self.u_n.expand(b, 1, n), x.view(b, n, t * f)).view(b, t, f) @ self.u_fn
        rhs = (x.view(-1, f) @ self.u_f.view(f, 1)).view(b, n, t)
        e = self.v_e * torch.sigmoid(torch.bmm(lhs, rhs) + self.b_e)
        return torch.softmax(e, dim=-2)


class _SpatialAttention(nn.Module):
    """S of Eqs. spatial_att, spatial_att_softmax, each row summing to 1.

    S = V_s * sigmoid((X W_T) W_FT (W_F X)^T + b_s): W_T (T,) folds time, W_FT
    (F, T) and W_F (F,) the features. Row i weighs the buses j that bus i
    draws on in the graph convolution, so the softmax runs over j. Returns the
    ball layout (B, N, D) of :class:`Graph` and, on request or for scope
    ``"all"``, the dense (B, N, N) matrix.
    """

    def __init__(self, n_nodes: int, n_features: int, n_steps: int, scope: str, ball_width: int) -> None:
        super().__init__()
        self.scope = scope
        self.w_t = nn.Parameter(torch.randn(n_steps) / math.sqrt(n_steps))
        self.w_ft = nn.Parameter(torch.randn(n_features, n_steps) / math.sqrt(n_features * n_steps))
        self.w_f = nn.Parameter(torch.randn(n_features) / math.sqrt(n_features))
        # V_s and b_s where the softmax reads them: (N, N) for scope "all"; on the balls,
        # (N, D) in the layout of Graph (padding slots never reach the output), 1/10 the size
        shape = (n_nodes, n_nodes) if scope == "all" else (n_nodes, ball_width)
        bound = math.sqrt(3.0 / n_nodes)                          # Xavier's for (N, N) in both
        self.b_s = nn.Parameter(torch.zeros(shape))
        self.v_s = nn.Parameter(torch.empty(shape).uniform_(-bound, bound))
        self._cache: tuple | None = None
        self._fold_cache: tuple | None = None

    def forward(self, x: torch.Tensor, graph: Graph, *, dense: bool = False):
        """(S on the balls (B, N, D) or None, S (B, N, N) or None).

        The ball layout feeds the sparse graph convolution; the dense matrix comes
        with ``dense`` (the small-batch path) and, as it is computed anyway, for
        scope ``"all"``.
        """
        b, n, t, f = x.shape
        lhs = (x.reshape(b * n, t * f) @ self._fold_time(x)).view(b, n, f) @ self.w_ft  # (B, N, T)
        rhs = (x.reshape(-1, f) @ self.w_f.view(f, 1)).view(b, n, t)            # (B, N, T)
        if self.scope == "all":
            s = torch.softmax(self.v_s * torch.sigmoid(torch.bmm(lhs, rhs.transpose(1, 2)) + self.b_s), -1)
            return (None, s) if dense else (graph.to_ball(s), s)
        if dense:
            v, bias = self._dense_params(graph)
            logits = v * torch.sigmoid(torch.bmm(lhs, rhs.transpose(1, 2)) + bias)
            return None, torch.softmax(logits.masked_fill(graph.outside_ball, float("-inf")), dim=-1)
        if t * graph.d <= n:                                 # logits on the ball only
            p = (lhs[:, :, None, :] * rhs[:, graph.nbr]).sum(-1)
        else:                                                # cheaper as one product, then gathered
            p = graph.to_ball(torch.bmm(lhs, rhs.transpose(1, 2)))
        logits = (self.v_s * torch.sigmoid(p + self.b_s)).masked_fill(~graph.valid, float("-inf"))
        return torch.softmax(logits, dim=-1), None

    def _fold_time(self, x: torch.Tensor) -> torch.Tensor:
        """kron(W_T, I_F) (T * F, F): the sum over time of the (t, f) rows as one product.
        Without autograd it is built once per weights, as :meth:`_dense_params` is."""
        f = x.shape[-1]
        key = (self.w_t._version, self.w_t.data_ptr(), x.dtype, x.device, f)
        if not torch.is_grad_enabled() and self._fold_cache is not None \
                and self._fold_cache[0] == key:
            return self._fold_cache[1]
        fold = (self.w_t[:, None, None] * torch.eye(f, dtype=x.dtype, device=x.device)
                ).reshape(-1, f)
        self._fold_cache = None if torch.is_grad_enabled() else (key, fold)
        return fold

    def _dense_params(self, graph: Graph) -> tuple[torch.Tensor, torch.Tensor]:
        # V_s, b_s scattered to (N, N) for the small-batch path; acting and evaluation run
        # without autograd, and there the scatter is redone only when the weights change
        key = (self.v_s._version, self.b_s._version, self.v_s.data_ptr(), self.b_s.data_ptr(),
               id(graph), self.v_s.dtype)
        if not torch.is_grad_enabled() and self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        out = (graph.to_dense(self.v_s), graph.to_dense(self.b_s))
        self._cache = None if torch.is_grad_enabled() else (key, out)
        return out


class _ChebConv(nn.Module):
    """ReLU(sum_k theta_k [T_k(L~) * S] X~), Eq. spatial_graph_conv_rewrite, all K orders attended.

    ``forward(x, s, graph, scale, dense=False, scope="ball")``: x (B, N, T, F);
    s the spatial attention, in the ball layout (B, N, D) or, with ``dense``,
    as (B, N, N), or None (no attention); returns (B, N, T, C).

    The attention enters scaled by the size of its softmax domain (the ball,
    or N for scope ``"all"``), so a uniform attention gives back the plain
    Chebyshev filter sum_k theta_k T_k X: a softmax over n entries is ~1/n,
    which would otherwise shrink the graph term next to the residual at
    initialisation (a rescaling of theta_k, not a new model).

    T_k * S is zero wherever T_k is, so each order is applied on its own
    entries only: its diagonal elementwise, its off-diagonal entries as one
    gather / index_add over the edges (:func:`_messages`), batch and time
    together; on 118 buses that is 2 % of the dense N x N product's work.
    theta_k is applied before the product when it narrows the features
    (C <= F) and after it otherwise, so the messages have width min(F, C) * T.
    """

    def __init__(self, k: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.k, self.in_features, self.out_features = k, in_features, out_features
        self.theta = nn.Parameter(torch.randn(k, in_features, out_features)
                                  * math.sqrt(2.0 / (k * in_features)))

    def forward(self, x: torch.Tensor, s: torch.Tensor | None, graph: Graph,
                scale: torch.Tensor | float = 1.0, *, dense: bool = False,
                scope: str = "ball") -> torch.Tensor:
        b, n, t, f = x.shape
        c = self.out_features
        theta_first = c <= f
        flat = x.reshape(-1, f)
        xs = x.reshape(b, n, t * f)
        s_flat = s_self = None
        if s is not None and not dense:
            s_flat = s.reshape(b, -1)
            s_self = s_flat[:, graph.self_slot] * scale                    # (B, N)
        scaled = graph.cheb_ball if scope == "ball" else graph.cheb_all
        out = None
        for j in range(self.k):
            y = (flat @ self.theta[j]).view(b, n, t * c) if theta_first else xs
            if dense:                                                    # few buses x batch: N x N ops
                op = graph.cheb[j] if s is None else scaled[j] * s
                term = torch.matmul(op, y)
            else:
                term = self._sparse_term(j, y, s_flat, s_self, graph, scale)
                if term is None:
                    continue
            if not theta_first:
                term = term.view(-1, f) @ self.theta[j]
            out = term if out is None else out + term
        assert out is not None                                   # order 0 (T_0 = I) gives a term
        return torch.relu(out.reshape(b, n, t, c))

    @staticmethod
    def _sparse_term(j, y, s_flat, s_self, graph: Graph, scale):
        # [T_j * S] y on T_j's entries: its diagonal, then its edges as messages
        diag, rows, cols, vals, slot = graph.order(j)
        term = None
        if graph.has_diag[j]:
            term = y * (diag if s_self is None else s_self * diag)[..., None]
        if graph.has_edges[j]:
            if s_flat is None:
                coef = vals.expand(y.shape[0], -1)
            else:
                coef = s_flat[:, slot] * (vals * (scale[rows] if torch.is_tensor(scale) else scale))
            m = _messages(coef, y, rows, cols)
            term = m if term is None else term + m
        return term


class _TimeConv(nn.Module):
    """A convolution along time, (B, N, T, C_in) -> (B, N, ceil(T / s), C_out), as one matrix product.

    h_theta of Eq. temporal_conv. For stride s < 3 it is ASTGCN's 1 x 3
    convolution with padding 1; for s >= 3 a *patch* convolution whose kernel
    is the stride: a kernel-3 convolution with stride 4 would read only 3 of
    every 4 hours, this one reads each step once (windows end on the latest
    step, the front is zero-padded).

    The patch windows are a reshape of the input (no copy); the kernel-3 one is
    a block-Toeplitz matrix (T * C_in, T' * C_out) built from the weights and
    applied to the (B * N, T * C_in) view: no im2col copy, and backward is two
    matrix products. Its T / 3-fold zeros are cheap at the short T after a
    strided first block.
    """

    taps: torch.Tensor              # a buffer (register_buffer, kernel 3), named for a type checker

    def __init__(self, n_steps: int, in_channels: int, out_channels: int, *, stride: int) -> None:
        super().__init__()
        self.n_steps, self.stride, self.out_channels = n_steps, stride, out_channels
        self.steps_out = steps_after(n_steps, stride)
        self._cache: tuple | None = None
        self.patch = stride >= 3
        self.kernel = stride if self.patch else 3
        self.front = self.steps_out * stride - n_steps if self.patch else 0    # zero steps in front
        bound = 1.0 / math.sqrt(in_channels * self.kernel)                     # PyTorch's Conv1d default
        self.weight = nn.Parameter(torch.empty(self.kernel, in_channels, out_channels).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(out_channels).uniform_(-bound, bound))
        if not self.patch:
            taps = [(s * stride + tap - 1, s, tap) for s in range(self.steps_out) for tap in range(3)]
            taps = [r for r in taps if 0 <= r[0] < n_steps]
            self.register_buffer("taps", torch.tensor(taps, dtype=torch.int64).T.contiguous(),
                                 persistent=False)

    @property
    def last_step(self) -> int:
        """Index of the input step that output step 0 is aligned to (the residual reads it)."""
        return self.stride - 1 - self.front if self.patch else 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, t, c = x.shape
        t_out, co = self.steps_out, self.out_channels
        if self.patch:
            xp = fn.pad(x, (0, 0, self.front, 0)) if self.front else x
            y = xp.reshape(-1, self.kernel * c) @ self.weight.view(-1, co)
            return (y + self.bias).view(b, n, t_out, co)
        mat, bias = self._matrix()
        return torch.addmm(bias, x.reshape(b * n, t * c), mat).view(b, n, t_out, co)

    def _matrix(self) -> tuple[torch.Tensor, torch.Tensor]:
        # without autograd (acting, evaluation) the matrix is rebuilt only when the weights
        # change: every in-place update (optimizer step, load_state_dict) bumps _version
        key = (self.weight._version, self.bias._version, self.weight.data_ptr(), self.bias.data_ptr(),
               self.weight.dtype)
        if not torch.is_grad_enabled() and self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        t_in, s_out, tap = self.taps[0], self.taps[1], self.taps[2]
        t, t_out = self.n_steps, self.steps_out
        c, co = self.weight.shape[1], self.out_channels
        mat = self.weight.new_zeros(t, t_out, c, co).index_put((t_in, s_out), self.weight[tap])
        out = (mat.permute(0, 2, 1, 3).reshape(t * c, t_out * co), self.bias.repeat(t_out))
        self._cache = None if torch.is_grad_enabled() else (key, out)
        return out


class _Residual(nn.Module):
    """ASTGCN's strided 1 x 1 residual convolution: steps first, first + s, ... of X, mixed."""

    def __init__(self, in_channels: int, out_channels: int, *, stride: int, first: int) -> None:
        super().__init__()
        self.stride, self.first = stride, first
        self.linear = nn.Linear(in_channels, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        picked = x if self.stride == 1 else x[:, :, self.first::self.stride]
        return self.linear(picked)


class STBlock(nn.Module):
    """One ST component (Fig. structure_ST_component): ST attention, graph and temporal convolution.

    X~ = X E (Eq. temporal_att), S from X~ (Eq. spatial_att), the attended
    Chebyshev convolution of X~ (Eq. spatial_graph_conv_rewrite), a temporal
    convolution with a stride (Eq. temporal_conv), plus a strided 1 x 1
    residual convolution of X, ReLU, and layer norm over the channels (ASTGCN).
    Channels-last: ``forward(x, graph)`` maps (B, N, T, F) to (B, N, T', C_t).
    """

    def __init__(self, n_nodes: int, in_features: int, n_steps: int, *, k: int, cheb_filters: int,
                 time_filters: int, stride: int, attention: bool = True, scope: str = "ball",
                 ball_width: int = 1) -> None:
        super().__init__()
        self.scope = scope
        # one step has nothing to attend to in time
        self.t_att = _TemporalAttention(n_nodes, in_features, n_steps) if attention and n_steps > 1 else None
        self.s_att = _SpatialAttention(n_nodes, in_features, n_steps, scope, ball_width) if attention else None
        self.graph_conv = _ChebConv(k, in_features, cheb_filters)
        self.time_conv = _TimeConv(n_steps, cheb_filters, time_filters, stride=stride)
        self.residual = _Residual(in_features, time_filters, stride=stride, first=self.time_conv.last_step)
        self.norm = nn.LayerNorm(time_filters)
        self.steps_out = self.time_conv.steps_out

    def forward(self, x: torch.Tensor, graph: Graph, *, attention: bool = False):
        """(B, N, T, F) -> ((B, N, T', C_t), S (B, N, N) or None, E (B, T, T) or None).

        S and E come back only with ``attention=True`` (and an attended block);
        computing S densely for a large batch costs an extra scatter.
        """
        e = s_ball = s_dense = None
        x_att = x
        if self.t_att is not None:
            e = self.t_att(x)
            x_att = torch.einsum("bij,bnif->bnjf", e, x).contiguous()     # X~ = X E
        elif self.s_att is not None:
            e = x.new_ones(x.shape[0], 1, 1)
        dense = graph.prefers_dense(x.shape[0])
        scale: float | torch.Tensor = 1.0
        if self.s_att is not None:
            s_ball, s_dense = self.s_att(x_att, graph, dense=dense)
            scale = float(graph.n) if self.scope == "all" else graph.ball_size
        g = self.graph_conv(x_att, s_dense if dense else s_ball, graph, scale, dense=dense,
                            scope=self.scope)
        h = self.norm(torch.relu(self.time_conv(g) + self.residual(x)))
        if not attention:
            return h, None, None
        if s_dense is None and s_ball is not None:
            s_dense = graph.to_dense(s_ball)
        return h, s_dense, e
