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

The point's kernels are inlined into the row loop (``inline="always"``, numba's own IR, the
same arithmetic): compiled as one function they take about 1.1 s less on a machine's first run
than as five (about 4.3 against 5.4 CPU s).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# status codes returned per point
CONVERGED = 0
MAX_ITER = 1
SINGULAR = 2
DIVERGED = 3


@njit(cache=True, nogil=True, inline="always")
def solve_point(parent, y_diag, y_cp, y_pc, s_spec, is_pv, vm, va, tol, max_iter,
                v, cur, acc_f, acc_d, dinv, up, xa, xm):
    """Newton iterations for one operating point, in tree positions (root at 0, every
    bus after its parent), in place on ``vm``, ``va``; ``v`` receives the complex voltages.

    ``vm`` and ``va`` come in as the initial guess (the root and PV magnitudes at their
    setpoints) and leave as the solution, or the last finite iterate. The other arrays
    are workspace. Returns (status, iterations, final largest mismatch in p.u.).

    Each iteration is two passes over the tree:

    - leaves to root: finish each bus's current (its children have added theirs), take
      its power mismatch, build its Jacobian blocks and fold it into its parent (the
      Schur complement goes to ``acc_d``/``acc_f`` of the parent);
    - root to leaves: back-substitute, update the voltages, and start the next
      iterate's currents with the bus's own and its parent's terms.
    """
    n = parent.shape[0]
    for i in range(n):
        v[i] = vm[i] * complex(math.cos(va[i]), math.sin(va[i]))
    _start_currents(parent, y_diag, y_cp, v, cur, acc_f, acc_d)
    it = 0
    polish = True
    while True:
        worst, singular = _reverse_pass(parent, y_diag, y_cp, y_pc, s_spec, is_pv, vm, v, cur,
                                        acc_f, acc_d, dinv, up)
        if not np.isfinite(worst):
            return DIVERGED, it, worst
        if worst < tol:
            # Within tolerance. If only just, take one more (quadratic) step: the sum of
            # the buses' mismatches is the power-balance error, and one step takes it
            # from ~tol * n_bus to round-off.
            if not polish or worst < 1e-3 * tol or it >= max_iter:
                return CONVERGED, it, worst
            polish = False
        elif it >= max_iter:
            return MAX_ITER, it, worst
        if singular:
            return SINGULAR, it, worst
        if not _forward_pass(parent, vm, va, v, acc_f, dinv, up, xa, xm):
            return DIVERGED, it, worst
        _start_currents(parent, y_diag, y_cp, v, cur, acc_f, acc_d)
        it += 1


@njit(cache=True, nogil=True, inline="always")
def _start_currents(parent, y_diag, y_cp, v, cur, acc_f, acc_d):
    """cur_i = Y_ii V_i + Y_ip V_p (children add theirs in the reverse pass); clear accumulators."""
    cur[0] = y_diag[0] * v[0]
    for i in range(1, parent.shape[0]):
        cur[i] = y_diag[i] * v[i] + y_cp[i] * v[parent[i]]
    for i in range(parent.shape[0]):
        acc_f[i, 0] = 0.0
        acc_f[i, 1] = 0.0
        acc_d[i, 0] = 0.0
        acc_d[i, 1] = 0.0
        acc_d[i, 2] = 0.0
        acc_d[i, 3] = 0.0


@njit(cache=True, nogil=True, inline="always")
def _reverse_pass(parent, y_diag, y_cp, y_pc, s_spec, is_pv, vm, v, cur, acc_f, acc_d,
                  dinv, up):
    """Mismatch, Jacobian and elimination, leaves first. Returns (largest mismatch, singular).

    Block entries: [0] dP/dva, [1] dP/dvm, [2] dQ/dva, [3] dQ/dvm. A PV bus's reactive row
    is the equation d(vm) = 0 and its vm column drops out, so the pattern is the same.
    On exit ``acc_f`` holds the reduced right-hand side and ``dinv`` the inverted pivots.
    """
    worst = 0.0
    singular = False
    for i in range(parent.shape[0] - 1, 0, -1):
        p = parent[i]
        vi = v[i]
        ci = cur[i]
        cur[p] += y_pc[i] * vi
        si = vi * np.conj(ci)
        mis = si - s_spec[i]
        pv = is_pv[i]
        f0 = mis.real
        f1 = 0.0 if pv else mis.imag
        a = abs(f0)
        if a > worst or a != a:
            worst = a
        a = abs(f1)
        if a > worst or a != a:
            worst = a
        if singular:
            continue
        # own diagonal block: dS/dva = j (S - vm^2 conj(Y_ii)), dS/dvm = vm conj(Y_ii) + S / vm
        yc = np.conj(y_diag[i])
        dva = 1j * (si - vm[i] * vm[i] * yc)
        dvm = vm[i] * yc + si / vm[i]
        d0 = dva.real + acc_d[i, 0]
        if pv:
            d1 = 0.0
            d2 = 0.0
            d3 = 1.0
        else:
            d1 = dvm.real + acc_d[i, 1]
            d2 = dva.imag + acc_d[i, 2]
            d3 = dvm.imag + acc_d[i, 3]
        r0 = f0 + acc_f[i, 0]
        r1 = f1 + (0.0 if pv else acc_f[i, 1])
        det = d0 * d3 - d1 * d2
        scale = abs(d0) + abs(d1) + abs(d2) + abs(d3)
        if not (abs(det) > 1e-14 * scale * scale) or not np.isfinite(det):
            singular = True
            continue
        i0 = d3 / det
        i1 = -d1 / det
        i2 = -d2 / det
        i3 = d0 / det
        dinv[i, 0] = i0
        dinv[i, 1] = i1
        dinv[i, 2] = i2
        dinv[i, 3] = i3
        acc_f[i, 0] = r0
        acc_f[i, 1] = r1
        # block (row i, col p), X = V_i conj(Y_ip V_p): dS_i/dva_p = -j X, dS_i/dvm_p = X / vm_p
        x = vi * np.conj(y_cp[i] * v[p])
        pv_p = is_pv[p] or p == 0
        u0 = x.imag
        u1 = 0.0 if pv_p else x.real / vm[p]
        u2 = 0.0 if pv else -x.real
        u3 = 0.0 if (pv or pv_p) else x.imag / vm[p]
        up[i, 0] = u0
        up[i, 1] = u1
        up[i, 2] = u2
        up[i, 3] = u3
        if p == 0:
            continue  # the root's unknowns are fixed
        # block (row p, col i), Y = V_p conj(Y_pi V_i)
        y = v[p] * np.conj(y_pc[i] * vi)
        l0 = y.imag
        l1 = 0.0 if pv else y.real / vm[i]
        l2 = 0.0 if pv_p else -y.real
        l3 = 0.0 if (pv or pv_p) else y.imag / vm[i]
        # t = L inv(D); parent's block -= t U; parent's rhs -= t r
        t0 = l0 * i0 + l1 * i2
        t1 = l0 * i1 + l1 * i3
        t2 = l2 * i0 + l3 * i2
        t3 = l2 * i1 + l3 * i3
        acc_d[p, 0] -= t0 * u0 + t1 * u2
        acc_d[p, 1] -= t0 * u1 + t1 * u3
        acc_d[p, 2] -= t2 * u0 + t3 * u2
        acc_d[p, 3] -= t2 * u1 + t3 * u3
        acc_f[p, 0] -= t0 * r0 + t1 * r1
        acc_f[p, 1] -= t2 * r0 + t3 * r1
    return worst, singular


@njit(cache=True, nogil=True, inline="always")
def _forward_pass(parent, vm, va, v, acc_f, dinv, up, xa, xm) -> bool:
    """Back-substitution root first and the voltage update. False (and the iterate left
    as it was) if the step is not finite or takes a magnitude outside (0, 3) p.u."""
    n = parent.shape[0]
    xa[0] = 0.0
    xm[0] = 0.0
    for i in range(1, n):
        p = parent[i]
        r0 = acc_f[i, 0] - (up[i, 0] * xa[p] + up[i, 1] * xm[p])
        r1 = acc_f[i, 1] - (up[i, 2] * xa[p] + up[i, 3] * xm[p])
        dx_a = dinv[i, 0] * r0 + dinv[i, 1] * r1
        dx_m = dinv[i, 2] * r0 + dinv[i, 3] * r1
        new_m = vm[i] - dx_m
        if not (np.isfinite(dx_a) and 0.0 < new_m < 3.0):
            return False
        xa[i] = dx_a
        xm[i] = dx_m
    for i in range(1, n):
        va[i] -= xa[i]
        vm[i] -= xm[i]
        v[i] = vm[i] * complex(math.cos(va[i]), math.sin(va[i]))
    return True


@njit(cache=True, nogil=True, inline="always")
def assemble_row(b, slack, base_mva, gen_bus, p_load, q_load, gen_p, gen_q, gen_v, gen_on,
                 gen_vc, slack_vm, v_init, s_spec, is_pv, vm, va, vset, n_pv):
    """Operating point ``b`` as the solver sees it: specified injections (p.u.), which
    buses hold their voltage, and the initial voltages (flat or ``v_init``, with the
    slack and PV magnitudes at their setpoints)."""
    n = s_spec.shape[0]
    warm = v_init.shape[0] > 0
    for i in range(n):
        s_spec[i] = complex(-p_load[b, i], -q_load[b, i]) / base_mva
        n_pv[i] = 0.0
        vset[i] = 0.0
        if warm:
            vm[i] = abs(v_init[b, i])
            va[i] = math.atan2(v_init[b, i].imag, v_init[b, i].real)
        else:
            vm[i] = 1.0
            va[i] = 0.0
    for k in range(gen_bus.shape[0]):
        if gen_on[b, k]:
            i = gen_bus[k]
            if gen_vc[b, k]:
                s_spec[i] += gen_p[b, k] / base_mva
                n_pv[i] += 1.0
                vset[i] += gen_v[b, k]
            else:
                s_spec[i] += complex(gen_p[b, k], gen_q[b, k]) / base_mva
    for i in range(n):
        is_pv[i] = n_pv[i] > 0.0
        if is_pv[i]:
            vm[i] = vset[i] / n_pv[i]  # one setpoint per bus (the caller checks)
    vm[slack] = slack_vm[b]
    va[slack] = 0.0
    is_pv[slack] = True


@njit(cache=True, nogil=True)
def assemble_rows(slack, base_mva, gen_bus, p_load, q_load, gen_p, gen_q, gen_v, gen_on,
                  gen_vc, slack_vm, v_init, s_spec, is_pv, vm, va):
    """:func:`assemble_row` for every row, into (B, n) arrays (for the general Newton path)."""
    n = s_spec.shape[1]
    vset = np.empty(n)
    n_pv = np.empty(n)
    for b in range(s_spec.shape[0]):
        assemble_row(b, slack, base_mva, gen_bus, p_load, q_load, gen_p, gen_q, gen_v, gen_on,
                     gen_vc, slack_vm, v_init, s_spec[b], is_pv[b], vm[b], va[b], vset, n_pv)


@njit(cache=True, nogil=True)
def _solve_rows(lo_row, hi_row, order, parent, y_diag, y_cp, y_pc, slack, base_mva, gen_bus,
                p_load, q_load, gen_p, gen_q, gen_v, gen_on, gen_vc, slack_vm, v_init, tol,
                max_iter, v_out, status, iters, worst):
    """Assemble and solve rows lo_row..hi_row-1, with one workspace for all of them.

    ``order`` maps tree positions to buses; ``parent`` and the admittances are by position.
    """
    n = order.shape[0]
    s_bus = np.empty(n, dtype=np.complex128)
    pv_bus = np.empty(n, dtype=np.bool_)
    vm_bus = np.empty(n)
    va_bus = np.empty(n)
    vset = np.empty(n)
    n_pv = np.empty(n)
    s_spec = np.empty(n, dtype=np.complex128)
    is_pv = np.empty(n, dtype=np.bool_)
    vm = np.empty(n)
    va = np.empty(n)
    v = np.empty(n, dtype=np.complex128)
    cur = np.empty(n, dtype=np.complex128)
    acc_f = np.empty((n, 2))
    acc_d = np.empty((n, 4))
    dinv = np.empty((n, 4))
    up = np.empty((n, 4))
    xa = np.empty(n)
    xm = np.empty(n)
    for b in range(lo_row, hi_row):
        assemble_row(b, slack, base_mva, gen_bus, p_load, q_load, gen_p, gen_q, gen_v, gen_on,
                     gen_vc, slack_vm, v_init, s_bus, pv_bus, vm_bus, va_bus, vset, n_pv)
        for k in range(n):
            j = order[k]
            s_spec[k] = s_bus[j]
            is_pv[k] = pv_bus[j]
            vm[k] = vm_bus[j]
            va[k] = va_bus[j]
        st, it, w = solve_point(parent, y_diag, y_cp, y_pc, s_spec, is_pv, vm, va, tol,
                                max_iter, v, cur, acc_f, acc_d, dinv, up, xa, xm)
        for k in range(n):
            v_out[b, order[k]] = v[k]
        status[b] = st
        iters[b] = it
        worst[b] = w


@njit(cache=True, parallel=True, nogil=True)
def solve_rows_parallel(chunks, order, parent, y_diag, y_cp, y_pc, slack, base_mva, gen_bus,
                        p_load, q_load, gen_p, gen_q, gen_v, gen_on, gen_vc, slack_vm, v_init,
                        tol, max_iter, v_out, status, iters, worst):
    """:func:`_solve_rows` over the row ranges ``chunks[c]..chunks[c+1]``, one thread each."""
    for c in prange(chunks.shape[0] - 1):
        _solve_rows(chunks[c], chunks[c + 1], order, parent, y_diag, y_cp, y_pc, slack,
                    base_mva, gen_bus, p_load, q_load, gen_p, gen_q, gen_v, gen_on, gen_vc,
                    slack_vm, v_init, tol, max_iter, v_out, status, iters, worst)
