"""The real arithmetic of the grid's outputs pass (:meth:`twin.grid.PowerFlowResult.derive`),
compiled: the branch loading and losses, the units' reactive output and limits with the
slack's power and the balance error, the voltage flags.

Each is numpy's arithmetic on the same values in the same order, element by element (IEEE
sums, products, quotients and square roots round the same wherever they run; no fused
multiply-add: numba compiles without fastmath), and numpy's pairwise order for row sums
(:func:`twin.arrays.pairwise_sum`): the same bits in one call instead of a dozen numpy calls.
Complex arithmetic stays in numpy, in :mod:`twin.grid.results`.
"""

from __future__ import annotations

import numba
import numpy as np

from twin.arrays import pairwise_sum


@numba.njit(cache=True, error_model="numpy")   # x / 0 is numpy's inf or nan, no exception
def _flow_rows(sf, st, s_f, s_t, rate, limit):  # pragma: no cover (compiled)
    """The branch results of the complex powers at both ends ``sf``, ``st`` and their
    magnitudes ``s_f``, ``s_t`` (B, n_branch): with ``s`` the larger end's
    (:func:`twin.grid.results._s_larger_end`: np.maximum's choice, a NaN kept), ``100 * s / rate``,
    ``s > limit``, and the rows' sums of ``sf.real + st.real`` and ``sf.imag + st.imag``
    (the losses)."""
    b, m = s_f.shape
    loading = np.empty((b, m))
    overload = np.empty((b, m), np.bool_)
    p_loss = np.empty(b)
    q_loss = np.empty(b)
    p_row = np.empty(m)
    q_row = np.empty(m)
    for i in range(b):
        for j in range(m):
            x, y = s_f[i, j], s_t[i, j]
            s = x if x > y or x != x else y
            loading[i, j] = 100.0 * s / rate[j]
            overload[i, j] = s > limit[j]
            p_row[j] = sf[i, j].real + st[i, j].real
            q_row[j] = sf[i, j].imag + st[i, j].imag
        p_loss[i] = pairwise_sum(p_row, np.int64(0), m)
        q_loss[i] = pairwise_sum(q_row, np.int64(0), m)
    return loading, overload, p_loss, q_loss


@numba.njit(cache=True)
def _unit_rows(s_rows, p_load, q_load, bus, k, q_fixed, q_min, q_set, pv_1, gen_p, on,
               s_max_sq, q_lo, q_hi, p_loss):  # pragma: no cover (compiled)
    """Each unit's reactive output (:func:`twin.grid.results._gen_q_alone`: ``q_set + pv_1 * (((q_inj +
    q_load[bus]) - q_fixed) - q_min)``, q_inj the imaginary part of column 1 + j of
    ``s_rows``) and whether it is outside its limits at its active output
    (:func:`twin.grid.results._gen_q_violation`, :meth:`~twin.grid.network.Generators.q_limits_mvar`:
    np.maximum's and np.minimum's choice, a NaN kept, the first of equal values taken); the
    slack's power (column 0 of ``s_rows`` plus the load at bus ``k``) and the balance error
    without shunts (``((slack_p + sum(gen_p)) - sum(p_load)) - p_loss``, numpy's row sums)."""
    b, g = gen_p.shape
    n = p_load.shape[1]
    q = np.empty((b, g))
    bad = np.empty((b, g), np.bool_)
    slack_p = np.empty(b)
    slack_q = np.empty(b)
    balance = np.empty(b)
    for i in range(b):
        for j in range(g):
            rest = ((s_rows[i, j + 1].imag + q_load[i, bus[j]]) - q_fixed[i, j]) - q_min[i, j]
            x = q_set[i, j] + pv_1[i, j] * rest
            q[i, j] = x
            p = gen_p[i, j]
            room = s_max_sq[j] - p * p
            room = room if (room >= 0.0 or room != room) else 0.0
            circle = np.sqrt(room)
            hi = q_hi[j] if (q_hi[j] <= circle or q_hi[j] != q_hi[j]) else circle
            lo = q_lo[j] if (q_lo[j] >= -circle or q_lo[j] != q_lo[j]) else -circle
            bad[i, j] = ((x < lo - 1e-6) or (x > hi + 1e-6)) and on[i, j]
        slack_p[i] = s_rows[i, 0].real + p_load[i, k]
        slack_q[i] = s_rows[i, 0].imag + q_load[i, k]
        balance[i] = (((slack_p[i] + pairwise_sum(gen_p[i], np.int64(0), g))
                       - pairwise_sum(p_load[i], np.int64(0), n)) - p_loss[i])
    return q, bad, slack_p, slack_q, balance


@numba.njit(cache=True)
def _outside(x, low, high):  # pragma: no cover (compiled)
    """``(x < low) | (x > high)`` (B, n) for limits (n,): :func:`twin.grid.results._vm_violation`'s flags."""
    b, n = x.shape
    out = np.empty((b, n), np.bool_)
    for i in range(b):
        for j in range(n):
            out[i, j] = x[i, j] < low[j] or x[i, j] > high[j]
    return out


def prepare_kernels() -> None:
    """Load (or compile) the pass's kernels on arguments of the types :func:`twin.grid.results._derive` hands
    them (writable C arrays; the units' kept terms read-only), before any hour."""
    z2, c1, c2 = np.zeros((1, 1)), np.zeros((1, 1), complex), np.zeros((1, 2), complex)
    ro = np.zeros((1, 1))
    ro.setflags(write=False)
    z1 = np.zeros(1)
    _flow_rows(c1, c1, z2, z2, z1, z1)
    _outside(z2, z1, z1)
    _unit_rows(c2, z2, z2, np.zeros(1, np.int64), 0, ro, ro, ro, ro, z2, np.zeros((1, 1), bool),
               z1, z1, z1, z1)
