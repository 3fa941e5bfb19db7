"""Newton-Raphson power flow on the sparse bus admittance matrix (any topology).

The general method, for meshed networks and as an independent check of the
radial kernel: polar coordinates, a sparse Jacobian assembled from
dS/dVa and dS/dVm and solved by SuperLU each iteration. Plain numpy/scipy,
one operating point at a time. Same inputs, outputs and status codes as
:mod:`twin.grid._radial`.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from twin.grid._radial import CONVERGED, DIVERGED, MAX_ITER, SINGULAR


def _ds_dv(ybus, v):
    """Partial derivatives of the complex bus injections with respect to va and vm."""
    cur = ybus @ v
    diag_v = sp.diags(v)
    diag_i = sp.diags(cur)
    diag_vn = sp.diags(v / np.abs(v))
    ds_dvm = diag_v @ np.conj(ybus @ diag_vn) + np.conj(diag_i) @ diag_vn
    ds_dva = 1j * diag_v @ np.conj(diag_i - ybus @ diag_v)
    return ds_dva, ds_dvm


def solve_point(ybus, slack: int, s_spec, is_pv, vm, va, tol: float, max_iter: int):
    """Newton iterations for one point, in place on ``vm``, ``va``; returns (status, iterations, mismatch)."""
    n = vm.shape[0]
    others = np.array([i for i in range(n) if i != slack], dtype=int)
    pv = others[is_pv[others]]
    pq = others[~is_pv[others]]
    pvpq = np.concatenate([pv, pq])
    npvpq = pvpq.size
    v = vm * np.exp(1j * va)

    def mismatch(v):
        mis = v * np.conj(ybus @ v) - s_spec
        f = np.concatenate([mis[pvpq].real, mis[pq].imag])
        return f, (np.max(np.abs(f)) if f.size else 0.0)

    f, worst = mismatch(v)
    it = 0
    polish = True
    while True:
        if not np.isfinite(worst):
            return DIVERGED, it, worst
        if worst < tol:
            # one more step when only just within tolerance (see twin.grid._radial)
            if not polish or worst < 1e-3 * tol or it >= max_iter:
                return CONVERGED, it, worst
            polish = False
        elif it >= max_iter:
            return MAX_ITER, it, worst
        ds_dva, ds_dvm = _ds_dv(ybus, v)
        j11 = ds_dva[pvpq][:, pvpq].real
        j12 = ds_dvm[pvpq][:, pq].real
        j21 = ds_dva[pq][:, pvpq].imag
        j22 = ds_dvm[pq][:, pq].imag
        jac = sp.bmat([[j11, j12], [j21, j22]], format="csc")
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    dx = spsolve(jac, f)
                except RuntimeError:
                    return SINGULAR, it, worst
        if not np.all(np.isfinite(dx)):
            return SINGULAR, it, worst
        new_vm = vm[pq] - dx[npvpq:]
        if np.any(~(new_vm > 0.0)) or np.any(new_vm >= 3.0):
            return DIVERGED, it, worst
        va[pvpq] -= dx[:npvpq]
        vm[pq] = new_vm
        v = vm * np.exp(1j * va)
        it += 1
        f, worst = mismatch(v)


def solve_batch(ybus, slack, s_spec, is_pv, vm, va, tol, max_iter, status, iters, worst):
    for b in range(s_spec.shape[0]):
        status[b], iters[b], worst[b] = solve_point(ybus, slack, s_spec[b], is_pv[b], vm[b],
                                                    va[b], tol, max_iter)
