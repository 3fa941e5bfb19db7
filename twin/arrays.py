"""Reductions that give the same bits for a row alone or inside a batch.

numpy sums a C-contiguous row pairwise, but an array made by fancy indexing
(``x[:, idx]``) may come out column-major, and its rows are then summed in a
different order: row b of a batch would differ from the same row alone in the
last bit. Every float reduction over units or buses that feeds the
simulation goes through :func:`row_sum`, so that a batched run equals
separate runs bit for bit.

Where a kernel must reduce without numpy's temporaries, :func:`pairwise_sum` adds a row in
numpy's own order (compiled with numba, cached on disk as the power flow's kernels are), so
the kernel gives numpy's bits.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np


def row_sum(x) -> np.ndarray:
    """Sum along the last axis, of a C-contiguous copy (``np.add.reduce``: what
    ``ndarray.sum`` runs, without its Python wrapper)."""
    return np.add.reduce(np.ascontiguousarray(x), axis=-1)


def owned(x, dtype) -> np.ndarray:
    """``x`` as a writable C-contiguous array of ``dtype``: ``x`` itself where it is one, else
    a copy. ``np.require(x, dtype, ("C", "W"))``'s array, without its Python cost (microseconds
    a call) on the hour's paths; what a compiled kernel takes as one argument type (numba
    compiles a read-only or non-contiguous array apart)."""
    a = np.asarray(x)
    if a.dtype == dtype and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=dtype, order="C")


def columns(idx) -> np.ndarray | slice:
    """The indices ``idx`` as a slice where they are a contiguous ascending run (a network's
    units of one kind usually are), else as they are: ``x[:, columns(idx)]`` has the values
    of ``x[:, idx]`` and is a view, without fancy indexing's copy and its cost on the hour's
    paths. Reduce it with :func:`row_sum` (a view's rows are not contiguous)."""
    a = np.asarray(idx, dtype=np.int64).reshape(-1)
    if a.size and np.array_equal(a, np.arange(a[0], a[0] + a.size)):
        return slice(int(a[0]), int(a[0]) + a.size)
    return a


def shaped(x, shape: tuple[int, ...], dtype=None) -> np.ndarray:
    """``x`` as an array of ``dtype`` broadcast to ``shape`` (a read-only view): ``x``
    itself where it has that shape already. The same values as ``np.broadcast_to``, without
    its cost (microseconds a call) on the hour's paths, where inputs mostly fit."""
    a = np.asarray(x, dtype=dtype)
    return a if a.shape == shape else np.broadcast_to(a, shape)


# -- numpy's pairwise summation, compiled --------------------------------------------------------
_PW_BLOCK = 128
"""numpy's PW_BLOCKSIZE: a row up to this long is summed with 8 interleaved accumulators."""


@numba.njit(cache=True)
def _block_sum(x: np.ndarray, start: int, n: int) -> float:  # pragma: no cover (compiled)
    """numpy's pairwise sum of a row of at most :data:`_PW_BLOCK` values (the tree's leaf)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += x[start + i]
        return res
    r0, r1, r2, r3 = x[start], x[start + 1], x[start + 2], x[start + 3]
    r4, r5, r6, r7 = x[start + 4], x[start + 5], x[start + 6], x[start + 7]
    i = 8
    while i < n - n % 8:
        j = start + i
        r0 += x[j]
        r1 += x[j + 1]
        r2 += x[j + 2]
        r3 += x[j + 3]
        r4 += x[j + 4]
        r5 += x[j + 5]
        r6 += x[j + 6]
        r7 += x[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += x[start + i]
        i += 1
    return res


@numba.njit(cache=True)
def pairwise_sum(x: np.ndarray, start: Any, n: int) -> float:  # pragma: no cover (compiled)
    """The sum of ``x[start:start + n]`` in exactly the order ``np.add.reduce`` takes over a
    contiguous row (numpy's ``pairwise_sum``): under 8 values one after another; up to
    :data:`_PW_BLOCK` in 8 interleaved accumulators combined as
    ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)), then the tail one by one; above that
    the sums of the two halves (the first rounded down to a multiple of 8) added.

    The halving runs on an explicit stack, not by recursion: numba's cache does not
    keep recursive functions. Callers pass ``start`` as a value (``np.int64(0)``, not ``0``):
    a literal compiles a second copy of this function and of its leaf."""
    if n <= _PW_BLOCK:
        return _block_sum(x, start, n)
    # frames of the halving tree, depth-first: a frame's segment, and the left half's sum
    # once it is known (``left_done``)
    seg_start = np.empty(64, np.int64)
    seg_n = np.empty(64, np.int64)
    left_sum = np.empty(64)
    left_done = np.zeros(64, np.bool_)
    top = 0
    seg_start[0], seg_n[0] = start, n
    while True:
        m = seg_n[top]
        if m > _PW_BLOCK:                     # split: descend into the left half
            half = m // 2
            half -= half % 8
            left_done[top] = False
            seg_start[top + 1], seg_n[top + 1] = seg_start[top], half
            top += 1
            continue
        value = _block_sum(x, seg_start[top], m)
        top -= 1
        while top >= 0 and left_done[top]:   # a right half: finish its parent
            value = left_sum[top] + value
            top -= 1
        if top < 0:
            return value
        left_sum[top], left_done[top] = value, True   # a left half: now the right one
        half = seg_n[top] // 2
        half -= half % 8
        seg_start[top + 1] = seg_start[top] + half
        seg_n[top + 1] = seg_n[top] - half
        top += 1


@numba.njit(cache=True)
def mismatch_rows(p, w, c_reserve, c_penalty, reserve, penalty):  # pragma: no cover (compiled)
    """The rows of :func:`twin.metrics.mismatch_costs`: ``reserve[i] = c_reserve *
    mean(max(p[i] - w[i], 0))`` and ``penalty[i] = c_penalty * mean(max(w[i] - p[i], 0))``
    over the Q points of row ``w[i]``, into ``reserve`` and ``penalty``.

    The numbers numpy gives for those expressions, bit for bit: the same differences,
    ``np.maximum``'s NaN and its +0.0 for a tie, the mean as :func:`pairwise_sum` divided by
    Q; in one pass over the rows, without numpy's (.., Q) temporaries, which at B = 100 cost
    more than any other part of the hour's metrics. It lives beside :func:`pairwise_sum`
    because numba's cache of a function is renewed when its own file changes, not when a
    function it calls from another file does."""
    q = w.shape[1]
    over = np.empty(q)
    under = np.empty(q)
    for i in range(w.shape[0]):
        for k in range(q):
            gap = p[i] - w[i, k]
            over[k] = gap if gap > 0.0 or gap != gap else 0.0      # np.maximum(gap, 0.0)
            under[k] = -gap if -gap > 0.0 or gap != gap else 0.0
        reserve[i] = c_reserve * (pairwise_sum(over, np.int64(0), q) / q)
        penalty[i] = c_penalty * (pairwise_sum(under, np.int64(0), q) / q)


# -- the hour's metrics, row by row ----------------------------------------------------------------
# What :class:`twin.components.reward.HourlyMetrics` grades, in two passes over the rows with
# numpy's exp between them (numpy's exp is kept: its bits may differ from the C library's,
# which a compiled exp would call). They live here for the reason mismatch_rows does.
# Rows of the float table the passes fill, by name (:data:`TERM_ROWS` gives the names):
_J_VOL, _J_RER, _J_GEN, _R_VOL, _R_RER, _R_GEN, _PENALTY, _REWARD, _OBJECTIVE = range(9)
_P_LOAD, _P_AVAIL, _P_REN, _P_CURT, _P_TH, _C_TH, _C_REN, _VM_MIN, _VM_MAX = range(9, 18)
TERM_ROWS = ("j_vol", "j_rer", "j_gen", "r_vol", "r_rer", "r_gen", "penalty", "reward",
             "objective", "p_load_mw", "p_renewable_avail_mw", "p_renewable_mw",
             "p_curtailed_mw", "p_thermal_mw", "thermal_cost", "renewable_cost", "vm_min_pu",
             "vm_max_pu")
COUNT_ROWS = ("n_violated", "j_rer_units", "n_vm_violations", "n_gen_q_violations",
              "n_branch_overloads")
FLAG_ROWS = ("load_voltage", "gen_q", "branch_rating", "power_balance")


@numba.njit(cache=True)
def _mismatch_one(p, w, c_reserve, c_penalty, over, under):  # pragma: no cover (compiled)
    """One row of :func:`mismatch_rows`: the reserve and penalty cost of ``p`` against the
    quantile points ``w`` (Q,), with the scratch ``over``, ``under`` (at least Q long)."""
    q = w.shape[0]
    for k in range(q):
        gap = p - w[k]
        over[k] = gap if gap > 0.0 or gap != gap else 0.0          # np.maximum(gap, 0.0)
        under[k] = -gap if -gap > 0.0 or gap != gap else 0.0
    return (c_reserve * (pairwise_sum(over, np.int64(0), q) / q),
            c_penalty * (pairwise_sum(under, np.int64(0), q) / q))


@numba.njit(cache=True)
def _count(flags, i, ok):  # pragma: no cover (compiled)
    """The True entries of row ``i`` of ``flags`` where ``ok``, 0 otherwise."""
    n = 0
    if ok:
        for k in range(flags.shape[1]):
            n += flags[i, k]
    return n


@numba.njit(cache=True)
def metric_rows(ok, p_ren, a_ren, q_w, q_s, c_th, vm_load, vm_bad, q_bad, br_bad, p_load,
                p_th, c_reserve, c_penalty):  # pragma: no cover (compiled)
    """The first pass: every term of the hour that needs no exp, and the exp's arguments.

    Rows b of: ``ok`` (B,) converged; the renewables' dispatched ``p_ren`` and available
    ``a_ren`` (B, N_R), wind's first, with their quantile points ``q_w`` (B, N_W, Q) and
    ``q_s`` (B, N_R - N_W, Q'); the thermal costs ``c_th`` (B, N_T); the load buses'
    voltages ``vm_load`` and flags ``vm_bad`` (B, N_L); the units' and branches' flags
    ``q_bad``, ``br_bad``; ``p_load`` (B, n_bus) and the thermal outputs ``p_th`` for their
    totals. Returns the float rows of :data:`TERM_ROWS` (those needing exp still empty),
    the counts of :data:`COUNT_ROWS` and flags of :data:`FLAG_ROWS` (each (rows, B)), the
    reserve and penalty costs (B, N_R), and the exp arguments (B, N_L + 2 N_R + N_T):
    ``-dev2``, ``ratio``, ``-c_th``, ``-(reserve + penalty)`` of each row.

    Each number is the one numpy gives for :func:`twin.metrics.hourly_metrics` and
    :meth:`twin.components.reward.HourlyMetrics.grade`: the same operations in the same
    order, every sum a contiguous row's :func:`pairwise_sum`."""
    b, nr = p_ren.shape
    nw, nl, nt = q_w.shape[1], vm_load.shape[1], c_th.shape[1]
    width = nl + 2 * nr + nt
    floats = np.empty((18, b))
    counts = np.zeros((5, b), np.int64)
    flags = np.zeros((4, b), np.bool_)
    reserve = np.empty((b, nr))
    penalty = np.empty((b, nr))
    args = np.empty((b, width))
    scratch = np.empty((4, max(nl, nr, 1)))
    over = np.empty(max(q_w.shape[2], q_s.shape[2], 1))
    under = np.empty(over.size)
    for i in range(b):
        dev2, ratio, c_ren, curt = scratch[0], scratch[1], scratch[2], scratch[3]
        vm_lo = vm_hi = vm_load[i, 0] if nl else np.nan
        for n in range(nl):
            v = vm_load[i, n]
            d = 1.0 - v
            # stored, then negated, as metric_rows does: -(d * d) in one expression compiles
            # to other instructions, which give a NaN voltage's term the other sign bit
            dev2[n] = d * d
            args[i, n] = -dev2[n]
            # np.minimum.reduce, np.maximum.reduce: a NaN, once met, is the result
            if vm_lo == vm_lo and (v < vm_lo or v != v):
                vm_lo = v
            if vm_hi == vm_hi and (v > vm_hi or v != v):
                vm_hi = v
        units = 0
        for j in range(nr):
            p, a = p_ren[i, j], a_ren[i, j]
            w = q_w[i, j] if j < nw else q_s[i, j - nw]
            r, c = _mismatch_one(p, w, c_reserve, c_penalty, over, under)
            reserve[i, j], penalty[i, j] = r, c
            c_ren[j] = r + c
            act = p if p < a or p != p else a                       # np.minimum(p, a)
            ratio[j] = act / a if a > 0.0 else 1.0
            units += a > 0.0
            gap = a - p
            curt[j] = gap if gap > 0.0 or gap != gap else 0.0     # np.maximum(gap, 0.0)
            args[i, nl + j] = ratio[j]
            args[i, nl + nr + nt + j] = -c_ren[j]
        for k in range(nt):
            args[i, nl + nr + k] = -c_th[i, k]
        floats[_J_VOL, i] = np.sqrt(pairwise_sum(dev2, np.int64(0), nl))
        floats[_J_RER, i] = pairwise_sum(ratio, np.int64(0), nr)
        floats[_C_TH, i] = pairwise_sum(c_th[i], np.int64(0), nt)
        floats[_C_REN, i] = pairwise_sum(c_ren, np.int64(0), nr)
        floats[_J_GEN, i] = floats[_C_TH, i] + floats[_C_REN, i]
        floats[_P_LOAD, i] = pairwise_sum(p_load[i], np.int64(0), p_load.shape[1])
        floats[_P_AVAIL, i] = pairwise_sum(a_ren[i], np.int64(0), nr)
        floats[_P_REN, i] = pairwise_sum(p_ren[i], np.int64(0), nr)
        floats[_P_CURT, i] = pairwise_sum(curt, np.int64(0), nr)
        floats[_P_TH, i] = pairwise_sum(p_th[i], np.int64(0), p_th.shape[1])
        floats[_VM_MIN, i] = vm_lo
        floats[_VM_MAX, i] = vm_hi
        good = ok[i]
        flags[0, i] = good and _count(vm_bad, i, True) > 0
        flags[1, i] = good and _count(q_bad, i, True) > 0
        flags[2, i] = good and _count(br_bad, i, True) > 0
        flags[3, i] = not good
        counts[0, i] = flags[0, i] + flags[1, i] + flags[2, i] + flags[3, i]
        counts[1, i] = units
        counts[2, i] = _count(vm_bad, i, good)
        counts[3, i] = _count(q_bad, i, good)
        counts[4, i] = _count(br_bad, i, good)
    return floats, counts, flags, reserve, penalty, args


@numba.njit(cache=True)
def metric_exp_terms(floats, counts, ok, e, nl, nr, nt, w_vol, w_rer, w_gen,
                     penalty):  # pragma: no cover (compiled)
    """The second pass, into ``floats``: the reward terms of each row from ``e``, the exp of
    :func:`metric_rows`' arguments, the penalty of its violated classes (``penalty`` each),
    the reward (an unconverged row's without its voltage term) and the objective, Eqs.
    (reward_func) and (optimization_obj) as :func:`twin.metrics.hourly_metrics` states them."""
    for i in range(e.shape[0]):
        r_vol = w_vol * np.sqrt(pairwise_sum(e[i], np.int64(0), nl))
        r_rer = w_rer * pairwise_sum(e[i], nl, nr)
        r_gen = w_gen * (pairwise_sum(e[i], nl + nr, nt) + pairwise_sum(e[i], nl + nr + nt, nr))
        pen = penalty * counts[0, i]
        reward = r_vol + r_rer + r_gen + pen
        floats[_R_VOL, i], floats[_R_RER, i], floats[_R_GEN, i] = r_vol, r_rer, r_gen
        floats[_PENALTY, i] = pen
        floats[_REWARD, i] = reward if ok[i] else reward - r_vol
        floats[_OBJECTIVE, i] = (w_vol / max(nl, 1) * floats[_J_VOL, i]
                                 - w_rer / max(nr, 1) * floats[_J_RER, i]
                                 + w_gen / max(nt + nr, 1) * floats[_J_GEN, i])


# -- the reward alone, of an optimizer's candidates ------------------------------------------------
# What the metaheuristics' screen (``controllers/screen.py``) reads of the hour's metrics: the
# reward, no other term. The same two passes as :func:`metric_rows` and
# :func:`metric_exp_terms` with numpy's exp between them, of the reward's numbers alone, taken
# straight from the screened power flow's arrays (no column copies).


@numba.njit(cache=True)
def _gaps(p, w):  # pragma: no cover (compiled)
    """``np.maximum(p - w, 0.0)`` and ``np.maximum(w - p, 0.0)`` of two floats (as
    :func:`_mismatch_one` computes them). The conditions are combined with ``|``, not
    ``or``: no branch to mispredict (a unit's points lie on both sides of its output), which
    more than halves the costs' time."""
    gap = p - w
    nan = gap != gap
    return (gap if (gap > 0.0) | nan else 0.0,
            -gap if (-gap > 0.0) | nan else 0.0)


@numba.njit(cache=True)
def _mismatch_block(p, w, c_reserve, c_penalty):  # pragma: no cover (compiled)
    """:func:`_mismatch_one`'s two costs, for Q of 8 to :data:`_PW_BLOCK` points (the caller
    sees to it: a call of :func:`_mismatch_one` in here, for the other Q, slows this one
    down by half) in one pass over ``w`` with no scratch: both sums in :func:`_block_sum`'s
    order (8 accumulators each, combined as it combines them, then the tail), the same bits."""
    q = w.shape[0]
    o0, u0 = _gaps(p, w[0])
    o1, u1 = _gaps(p, w[1])
    o2, u2 = _gaps(p, w[2])
    o3, u3 = _gaps(p, w[3])
    o4, u4 = _gaps(p, w[4])
    o5, u5 = _gaps(p, w[5])
    o6, u6 = _gaps(p, w[6])
    o7, u7 = _gaps(p, w[7])
    i = 8
    while i < q - q % 8:
        a, b = _gaps(p, w[i])
        o0, u0 = o0 + a, u0 + b
        a, b = _gaps(p, w[i + 1])
        o1, u1 = o1 + a, u1 + b
        a, b = _gaps(p, w[i + 2])
        o2, u2 = o2 + a, u2 + b
        a, b = _gaps(p, w[i + 3])
        o3, u3 = o3 + a, u3 + b
        a, b = _gaps(p, w[i + 4])
        o4, u4 = o4 + a, u4 + b
        a, b = _gaps(p, w[i + 5])
        o5, u5 = o5 + a, u5 + b
        a, b = _gaps(p, w[i + 6])
        o6, u6 = o6 + a, u6 + b
        a, b = _gaps(p, w[i + 7])
        o7, u7 = o7 + a, u7 + b
        i += 8
    s_over = ((o0 + o1) + (o2 + o3)) + ((o4 + o5) + (o6 + o7))
    s_under = ((u0 + u1) + (u2 + u3)) + ((u4 + u5) + (u6 + u7))
    while i < q:
        a, b = _gaps(p, w[i])
        s_over, s_under = s_over + a, s_under + b
        i += 1
    return c_reserve * (s_over / q), c_penalty * (s_under / q)


@numba.njit(cache=True)
def reward_args(ok, vm, load_bus, gen_p, ren, a_ren, quant, c_th, vm_bad, q_bad, br_bad,
                c_reserve, c_penalty, args, n_violated):  # pragma: no cover (compiled)
    """The first pass of the reward: the exp arguments of :func:`metric_rows` into ``args``
    (P, N_L + 2 N_R + N_T) and the violated classes' count into ``n_violated`` (P,).

    Rows i of: ``ok`` (P,) converged; every bus's voltage ``vm`` and flag ``vm_bad``
    (P, n_bus), read at the columns ``load_bus``; every unit's output ``gen_p`` (P, n_gen),
    read at the renewables' columns ``ren`` (wind's first); the renewables' available power
    ``a_ren`` (P, N_R) and quantile points ``quant`` (P, N_R, Q); the thermal costs ``c_th``
    (P, N_T); the units' and branches' flags ``q_bad``, ``br_bad``. Each number is the one
    :func:`metric_rows` gives for those columns (the same operations in the same order)."""
    nl, nr, nt = load_bus.size, ren.size, c_th.shape[1]
    over = np.empty(max(quant.shape[2], 1))
    under = np.empty(over.size)
    dev2 = np.empty(max(nl, 1))
    block = 8 <= quant.shape[2] <= _PW_BLOCK
    for i in range(ok.size):
        for n in range(nl):
            d = 1.0 - vm[i, load_bus[n]]
            dev2[n] = d * d
            args[i, n] = -dev2[n]
        for j in range(nr):
            p, a = gen_p[i, ren[j]], a_ren[i, j]
            if block:
                r, c = _mismatch_block(p, quant[i, j], c_reserve, c_penalty)
            else:
                r, c = _mismatch_one(p, quant[i, j], c_reserve, c_penalty, over, under)
            act = p if p < a or p != p else a                       # np.minimum(p, a)
            args[i, nl + j] = act / a if a > 0.0 else 1.0
            args[i, nl + nr + nt + j] = -(r + c)
        for k in range(nt):
            args[i, nl + nr + k] = -c_th[i, k]
        good = ok[i]
        n = 0
        if good:
            for m in range(nl):
                if vm_bad[i, load_bus[m]]:
                    n += 1
                    break
            n += _count(q_bad, i, True) > 0
            n += _count(br_bad, i, True) > 0
        else:
            n = 1
        n_violated[i] = n


@numba.njit(cache=True)
def reward_from_exp(e, n_violated, ok, nl, nr, nt, w_vol, w_rer, w_gen, penalty,
                    reward):  # pragma: no cover (compiled)
    """The second pass of the reward, into ``reward`` (P,): from ``e``, the exp of
    :func:`reward_args`' arguments, the reward :func:`metric_exp_terms` gives."""
    for i in range(e.shape[0]):
        r_vol = w_vol * np.sqrt(pairwise_sum(e[i], np.int64(0), nl))
        r_rer = w_rer * pairwise_sum(e[i], nl, nr)
        r_gen = w_gen * (pairwise_sum(e[i], nl + nr, nt) + pairwise_sum(e[i], nl + nr + nt, nr))
        total = r_vol + r_rer + r_gen + penalty * n_violated[i]
        reward[i] = total if ok[i] else total - r_vol
