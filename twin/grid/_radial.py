"""Newton-Raphson power flow for radial networks, factored along the tree (numba kernel).

The polar Newton Jacobian of a radial network has the sparsity of its bus
admittance matrix: a tree of 2x2 blocks (one block row and column per bus,
unknowns [va, vm]). Eliminating the buses leaves first, each into its parent,
produces no fill-in, so one Newton step costs O(n) 2x2 block operations
instead of a sparse LU. A PV bus keeps its block: its reactive row is replaced
by the equation d(vm) = 0, so the pattern, and hence the elimination order,
stays the same whatever the mix of PV and PQ buses.

The iterate never leaves the finite numbers: a step that would produce a NaN,
a singular pivot, or a voltage outside (0, 3) p.u. stops the iteration and the
point is reported as not converged, with its last finite state and mismatch.

Everything here is in p.u.; :mod:`twin.grid.powerflow` converts units.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

# status codes returned per point
CONVERGED = 0
MAX_ITER = 1
SINGULAR = 2
DIVERGED = 3


@njit(cache=True, fastmath=False, nogil=True)
def _currents(order, parent, y_diag, y_cp, y_pc, v, cur):
    """cur = Ybus @ v along the tree."""
    n = order.shape[0]
    for i in range(n):
        cur[i] = y_diag[i] * v[i]
    for idx in range(1, n):
        i = order[idx]
        p = parent[i]
        cur[i] += y_cp[i] * v[p]
        cur[p] += y_pc[i] * v[i]


@njit(cache=True, fastmath=False, nogil=True)
def _mismatch(order, s_spec, is_pv, v, cur, fp, fq):
    """Power mismatch per bus (root excluded); returns its largest magnitude."""
    n = order.shape[0]
    worst = 0.0
    for idx in range(1, n):
        i = order[idx]
        s = v[i] * np.conj(cur[i]) - s_spec[i]
        fp[i] = s.real
        fq[i] = 0.0 if is_pv[i] else s.imag
        a = abs(fp[i])
        if a > worst:
            worst = a
        a = abs(fq[i])
        if a > worst:
            worst = a
    return worst


@njit(cache=True, fastmath=False, nogil=True)
def solve_point(order, parent, y_diag, y_cp, y_pc, s_spec, is_pv, vm, va,
                tol, max_iter, cur, fp, fq, d, lo, up, xa, xm):
    """Newton iterations for one operating point, in place on ``vm``, ``va``.

    ``vm`` and ``va`` come in as the initial guess (the root and PV magnitudes
    at their setpoints) and leave as the solution, or the last finite iterate.
    Returns (status, iterations, final largest mismatch in p.u.).
    """
    n = order.shape[0]
    root = order[0]
    v = np.empty(n, dtype=np.complex128)
    for i in range(n):
        v[i] = vm[i] * np.exp(1j * va[i])
    status = MAX_ITER
    it = 0
    _currents(order, parent, y_diag, y_cp, y_pc, v, cur)
    worst = _mismatch(order, s_spec, is_pv, v, cur, fp, fq)
    polish = True
    while True:
        if not np.isfinite(worst):
            status = DIVERGED
            break
        if worst < tol:
            # Within tolerance. If only just, take one more (quadratic) step: the sum of
            # the buses' mismatches is the power-balance error, and one step takes it
            # from ~tol * n_bus to round-off.
            if not polish or worst < 1e-3 * tol or it >= max_iter:
                status = CONVERGED
                break
            polish = False
        elif it >= max_iter:
            status = MAX_ITER
            break
        # Jacobian blocks. d[i]: diagonal block of bus i; up[i]: block (row i, col parent);
        # lo[i]: block (row parent, col i). Entries [0]=dP/dva [1]=dP/dvm [2]=dQ/dva [3]=dQ/dvm.
        for idx in range(1, n):
            i = order[idx]
            vi = v[i]
            vni = vi / vm[i]
            dva = 1j * vi * np.conj(cur[i] - y_diag[i] * vi)
            dvm = vi * np.conj(y_diag[i] * vni) + np.conj(cur[i]) * vni
            d[i, 0] = dva.real
            d[i, 1] = dvm.real
            d[i, 2] = dva.imag
            d[i, 3] = dvm.imag
        for idx in range(1, n):
            i = order[idx]
            p = parent[i]
            vi = v[i]
            vp = v[p]
            # off-diagonal blocks of row i (towards the parent) and of row p (towards i)
            a1 = -1j * vi * np.conj(y_cp[i] * vp)
            m1 = vi * np.conj(y_cp[i] * vp / vm[p])
            up[i, 0] = a1.real
            up[i, 1] = m1.real
            up[i, 2] = a1.imag
            up[i, 3] = m1.imag
            a2 = -1j * vp * np.conj(y_pc[i] * vi)
            m2 = vp * np.conj(y_pc[i] * vi / vm[i])
            lo[i, 0] = a2.real
            lo[i, 1] = m2.real
            lo[i, 2] = a2.imag
            lo[i, 3] = m2.imag
        # a PV bus: its reactive row becomes d(vm) = 0, its vm column drops out
        for idx in range(1, n):
            i = order[idx]
            if is_pv[i]:
                d[i, 1] = 0.0
                d[i, 2] = 0.0
                d[i, 3] = 1.0
                up[i, 2] = 0.0
                up[i, 3] = 0.0
                lo[i, 1] = 0.0
                lo[i, 3] = 0.0
            p = parent[i]
            if p != root and is_pv[p]:
                up[i, 1] = 0.0
                up[i, 3] = 0.0
                lo[i, 2] = 0.0
                lo[i, 3] = 0.0
        # eliminate leaves first: fold each bus into its parent (Schur complement)
        singular = False
        for idx in range(n - 1, 0, -1):
            i = order[idx]
            det = d[i, 0] * d[i, 3] - d[i, 1] * d[i, 2]
            scale = abs(d[i, 0]) + abs(d[i, 1]) + abs(d[i, 2]) + abs(d[i, 3])
            if not (abs(det) > 1e-14 * scale * scale) or not np.isfinite(det):
                singular = True
                break
            inv0 = d[i, 3] / det
            inv1 = -d[i, 1] / det
            inv2 = -d[i, 2] / det
            inv3 = d[i, 0] / det
            d[i, 0] = inv0
            d[i, 1] = inv1
            d[i, 2] = inv2
            d[i, 3] = inv3
            p = parent[i]
            if p == root:
                continue
            # t = lo_i @ inv(d_i)
            t0 = lo[i, 0] * inv0 + lo[i, 1] * inv2
            t1 = lo[i, 0] * inv1 + lo[i, 1] * inv3
            t2 = lo[i, 2] * inv0 + lo[i, 3] * inv2
            t3 = lo[i, 2] * inv1 + lo[i, 3] * inv3
            d[p, 0] -= t0 * up[i, 0] + t1 * up[i, 2]
            d[p, 1] -= t0 * up[i, 1] + t1 * up[i, 3]
            d[p, 2] -= t2 * up[i, 0] + t3 * up[i, 2]
            d[p, 3] -= t2 * up[i, 1] + t3 * up[i, 3]
            fp[p] -= t0 * fp[i] + t1 * fq[i]
            fq[p] -= t2 * fp[i] + t3 * fq[i]
        if singular:
            status = SINGULAR
            break
        # back-substitute root first
        xa[root] = 0.0
        xm[root] = 0.0
        for idx in range(1, n):
            i = order[idx]
            p = parent[i]
            r0 = fp[i] - (up[i, 0] * xa[p] + up[i, 1] * xm[p])
            r1 = fq[i] - (up[i, 2] * xa[p] + up[i, 3] * xm[p])
            xa[i] = d[i, 0] * r0 + d[i, 1] * r1
            xm[i] = d[i, 2] * r0 + d[i, 3] * r1
        ok = True
        for idx in range(1, n):
            i = order[idx]
            if not (np.isfinite(xa[i]) and np.isfinite(xm[i])):
                ok = False
                break
            newm = vm[i] - xm[i]
            if not (0.0 < newm < 3.0):
                ok = False
                break
        if not ok:
            status = DIVERGED
            break
        for idx in range(1, n):
            i = order[idx]
            va[i] -= xa[i]
            vm[i] -= xm[i]
            v[i] = vm[i] * np.exp(1j * va[i])
        it += 1
        _currents(order, parent, y_diag, y_cp, y_pc, v, cur)
        worst = _mismatch(order, s_spec, is_pv, v, cur, fp, fq)
    return status, it, worst


@njit(cache=True, parallel=True, nogil=True)
def solve_batch(order, parent, y_diag, y_cp, y_pc, s_spec, is_pv, vm, va, tol, max_iter,
                status, iters, worst):
    """Solve B operating points (rows of ``s_spec``, ``is_pv``, ``vm``, ``va``) in parallel."""
    nb = s_spec.shape[0]
    n = order.shape[0]
    for b in prange(nb):
        cur = np.empty(n, dtype=np.complex128)
        fp = np.empty(n)
        fq = np.empty(n)
        d = np.empty((n, 4))
        lo = np.zeros((n, 4))
        up = np.zeros((n, 4))
        xa = np.empty(n)
        xm = np.empty(n)
        s, k, w = solve_point(order, parent, y_diag, y_cp, y_pc, s_spec[b], is_pv[b], vm[b],
                              va[b], tol, max_iter, cur, fp, fq, d, lo, up, xa, xm)
        status[b] = s
        iters[b] = k
        worst[b] = w


@njit(cache=True, nogil=True)
def solve_single(order, parent, y_diag, y_cp, y_pc, s_spec, is_pv, vm, va, tol, max_iter,
                 status, iters, worst):
    """The same as :func:`solve_batch` without the thread pool (cheaper for B = 1)."""
    n = order.shape[0]
    cur = np.empty(n, dtype=np.complex128)
    fp = np.empty(n)
    fq = np.empty(n)
    d = np.empty((n, 4))
    lo = np.zeros((n, 4))
    up = np.zeros((n, 4))
    xa = np.empty(n)
    xm = np.empty(n)
    for b in range(s_spec.shape[0]):
        s, k, w = solve_point(order, parent, y_diag, y_cp, y_pc, s_spec[b], is_pv[b], vm[b],
                              va[b], tol, max_iter, cur, fp, fq, d, lo, up, xa, xm)
        status[b] = s
        iters[b] = k
        worst[b] = w
