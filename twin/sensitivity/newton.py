"""The projected Newton iterations of the correction step: one pass's programme over the units'
q and renewable p, linear in them through the LinDistFlow sensitivities, solved row by row."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.arrays import row_sum
from twin.sensitivity.limits import Limits
from twin.sensitivity.lindistflow import Sensitivities, State, rowmat


@dataclass(frozen=True, eq=False)
class Problem:
    """One pass's programme over z = [q / q_scale (n_gen), p_ren / p_scale (n_ren)], per row.

    minimise  sum w_a (z - z_ref)^2 + sum w_c (z_ref - z) + w_v / N_L sum (V - 1)^2
              + rho sum (band excess / vm_margin)^2 + rho sum (rating excess / (margin rate))^2
    over the box [lo, hi]; V and the flows linear in z from the linearisation point ``z_lin``.
    """

    z_lin: np.ndarray
    z_ref: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    w_anchor: np.ndarray
    """(B, nz) weight of the squared distance to z_ref."""
    w_curtail: np.ndarray
    """(B, nz) cost per unit of z below z_ref (0 for the q block)."""
    w_vm: float
    rho: float


_MAX_STEP = 0.25
"""Largest move of one variable in one Newton step (units of its q width or p_max)."""


def _solve(sens: Sensitivities, st: State, prob: Problem, limits: Limits, maps, *,
           iterations: int, z0: np.ndarray) -> np.ndarray:
    """Projected Newton (Bertsekas) on the programme, Levenberg-Marquardt damped.

    Rows are independent, bit for bit: each row's products are its own (:func:`rowmat`,
    stacked matrix products over a fixed inner size), and a row that has converged is left
    out of the later iterations.
    """
    mv, mf, is_p = maps                   # (nz, N_L), (nz, K), (nz,) bool
    n_l = sens.vm_lo_pu.size
    vlo = sens.vm_lo_pu + limits.vm_margin_pu
    vhi = sens.vm_hi_pu - limits.vm_margin_pu
    s_cap = sens.rate_mva * (1.0 - limits.rating_margin)
    s_unit = np.maximum(limits.rating_margin, 0.01) * sens.rate_mva
    m_v = max(limits.vm_margin_pu, 1e-3)
    k_v, k_b = prob.rho / m_v ** 2, prob.rho / s_unit ** 2
    wa, wc, wv = prob.w_anchor, prob.w_curtail, prob.w_vm / max(n_l, 1)
    diag = (slice(None), np.arange(z0.shape[1]), np.arange(z0.shape[1]))
    is_p_f = is_p.astype(float)
    is_q_f = 1.0 - is_p_f
    mf_p, mf_q = np.ascontiguousarray((mf * is_p_f[:, None]).T), np.ascontiguousarray(
        (mf * is_q_f[:, None]).T)                                   # (K, nz) each
    mv_t = np.ascontiguousarray(mv.T)
    # the Hessian's part that no limit changes: the voltage objective (the anchor's is
    # each row's diagonal)
    h_fixed = 2.0 * wv * (mv @ mv_t)

    def model(z, r):
        dz = z - prob.z_lin[r]
        v = st.vm_pu[r] + rowmat(dz, mv)
        sign = st.sign[r]
        p = st.p_mw[r] + sign * rowmat(dz * is_p_f, mf)
        q = st.q_mvar[r] + sign * rowmat(dz * is_q_f, mf)
        s = np.hypot(p, q)
        over_v = np.maximum(v - vhi, 0.0) - np.maximum(vlo - v, 0.0)
        over_b = np.maximum(s - s_cap, 0.0)
        f = (row_sum(wa[r] * (z - prob.z_ref[r]) ** 2) + row_sum(wc[r] * (prob.z_ref[r] - z))
             + wv * row_sum((v - 1.0) ** 2) + k_v * row_sum(over_v ** 2)
             + row_sum(k_b * over_b ** 2))
        return [f, v, p, q, s, over_v, over_b]

    n_b, nz = z0.shape
    z = np.clip(z0, prob.lo, prob.hi)
    cur = model(z, np.arange(n_b))
    eye = np.eye(nz)
    mu = np.full(n_b, np.nan)            # each row's damping, from its first Hessian
    active = np.ones(n_b, dtype=bool)
    # limits violated at a rejected trial point: curvature for them in the next model
    seen_v = np.zeros(cur[1].shape, dtype=bool)
    seen_b = np.zeros(cur[4].shape, dtype=bool)
    for _ in range(iterations):
        r = np.flatnonzero(active)
        if not r.size:
            break
        f, v, p, q, s, over_v, over_b = (a[r] for a in cur)
        zr, sign = z[r], st.sign[r]
        # gradient
        r_v = 2.0 * wv * (v - 1.0) + 2.0 * k_v * over_v
        ds = np.where(over_b > 0, 2.0 * k_b * over_b / np.maximum(s, 1e-12), 0.0)
        g = (2.0 * wa[r] * (zr - prob.z_ref[r]) - wc[r] + rowmat(r_v, mv_t)
             + rowmat(ds * p * sign, mf_p) + rowmat(ds * q * sign, mf_q))
        # Gauss-Newton Hessian with the curvature of every limit active here or at the last
        # rejected trial: a Newton model that does not see an inactive limit walks through it
        hess = np.broadcast_to(h_fixed, (r.size, nz, nz)).copy()
        hess[diag] += 2.0 * wa[r]
        near_v = seen_v[r] | (over_v != 0)
        near_b = seen_b[r] | (over_b > 0)
        rv = np.flatnonzero(near_v.any(axis=1))
        if rv.size:
            hess[rv] += np.matmul(mv[None] * (2.0 * k_v * near_v[rv])[:, None, :], mv_t)
        rb = np.flatnonzero(near_b.any(axis=1))
        if rb.size:
            nb, sb = near_b[rb], sign[rb]
            cs = np.where(nb, sb * p[rb] / np.maximum(s[rb], 1e-12), 0.0)[:, :, None]
            sn = np.where(nb, sb * q[rb] / np.maximum(s[rb], 1e-12), 0.0)[:, :, None]
            jac = cs * mf_p + sn * mf_q                               # d|S_k|/dz (b, K, nz)
            # and |S|'s own curvature across the flow's direction where the hinge is active
            # (k_b is large: without it a step that turns the flow overshoots)
            perp = cs * mf_q - sn * mf_p
            w_j = 2.0 * k_b * nb
            w_p = 2.0 * k_b * over_b[rb] / np.maximum(s[rb], 1e-12)
            hess[rb] += (np.matmul((jac * w_j[:, :, None]).transpose(0, 2, 1), jac)
                         + np.matmul((perp * w_p[:, :, None]).transpose(0, 2, 1), perp))
        scale = row_sum(np.diagonal(hess, axis1=1, axis2=2)) / nz
        mu_r = np.where(np.isnan(mu[r]), 1e-6 * scale, mu[r])
        # the free variables (Bertsekas): not at a bound the gradient pushes against
        lo, hi = prob.lo[r], prob.hi[r]
        free = ~(((zr <= lo) & (g > 0)) | ((zr >= hi) & (g < 0)))
        ff = free.astype(float)
        # Levenberg-Marquardt damping: the reduced Hessian is near-singular where units
        # act alike, and an undamped step goes far out of the box, where its projection
        # no longer descends
        hess += (mu_r + 1e-12 * scale)[:, None, None] * eye
        hess *= ff[:, :, None] * ff[:, None, :]
        hess += eye * (1.0 - ff)[:, :, None]
        d = -np.linalg.solve(hess, (g * ff)[:, :, None])[:, :, 0]
        # a trust region in z: no variable moves by more than _MAX_STEP in one step
        d *= np.minimum(1.0, _MAX_STEP / np.maximum(np.max(np.abs(d), axis=1), 1e-300))[:, None]
        z_t = np.clip(zr + d, lo, hi)
        trial = model(z_t, r)
        ok = trial[0] < f - 1e-12 * (1.0 + np.abs(f))
        seen_v[r] = ~ok[:, None] & (trial[5] != 0)
        seen_b[r] = ~ok[:, None] & (trial[6] > 0)
        acc = r[ok]
        z[acc] = z_t[ok]
        for a, a_t in zip(cur, trial):
            a[acc] = a_t[ok]
        mu[r] = np.where(ok, mu_r / 10.0, mu_r * 10.0)
        active[r] = np.max(np.abs(z_t - zr), axis=1) > 1e-9
    return z

