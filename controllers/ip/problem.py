"""The ``ip`` hour problem as IPOPT sees it: objective, constraints and exact sparse derivatives.

:class:`HourNLP` is the problem object cyipopt calls: the hour's term of
Eq. (optimization_obj), ``w_vol/N_L z - w_RER/N_R sum_j p_j / p_avail_j +
w_gen/(N_T + N_R) (sum_on (a p^2 + b p + c) + sum_j t_j)`` (Eqs.
voltage_flcutuation_editor_comment2, renewable_accommdation, gen_cost,
thermal_gen_cost), subject to the balances through Ybus in polar form, Eqs.
(cons_active_power_balance) and (cons_reactive_power_balance) (``S = V
conj(Ybus V)`` holds the losses, Eqs. active/reactive_power_loss), the branch
ratings of Eq. (cons_branch_flow), the capability circles of Eqs.
(cons_gen_reactive_power_*), the mismatch-cost lines of Eqs.
(wind_reserve_cost)-(solar-penalty-cost) and ``z^2 >= sum_L (1 - vm)^2 +
eps``. Every vector is read and written through the named blocks of
:class:`twin.controllers.ip.structure.Structure` (variables, rows, nonzeros) and
of the hour's :class:`twin.controllers.ip.hour.HourData`. The derivatives'
complex matrix forms are derived in ``docs/ip.md``, *Derivatives*.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from twin.controllers.ip.config import EPS_VOL, SOFT_CLASSES
from twin.controllers.ip.hour import HourData
from twin.controllers.ip.structure import Structure
from twin.controllers.layout import Layout
from twin.control import Observation
from twin.grid import Network


class HourNLP:
    """The nonlinear program of one hour and scenario, with IPOPT's callbacks.

    Built once per network (:attr:`structure`: index maps, layouts, sparsity);
    :meth:`set_hour` loads an hour's data, bounds and the epigraph lines that
    can be active (:attr:`hour`). ``elastic`` adds the softened limits of the
    fallback problem, with weight ``elastic_penalty`` per unit of slack.
    """

    def __init__(self, net: Network, model, n_quantiles: int, *, elastic: bool = False,
                 elastic_penalty: float = 1e3) -> None:
        self.net, self.model = net, model
        self.elastic = elastic
        self.rho = float(elastic_penalty)
        self.structure = Structure(net, model, n_quantiles, elastic=elastic)
        self.var: Layout = self.structure.var
        """The decision vector's blocks (:class:`twin.controllers.ip.structure.Structure`)."""
        self._hour: HourData | None = None
        self._key: np.ndarray | None = None
        self._cache: tuple[np.ndarray, ...]           # _state's, for x == _key
        self.iterations = 0

    def set_hour(self, obs: Observation, b: int, commit: np.ndarray,
                 soft: tuple[str, ...] = SOFT_CLASSES) -> None:
        """Load scenario ``b``'s hour with thermal ``commit`` (N_T,) (see :class:`HourData`)."""
        self._key = None
        self._hour = HourData(self.structure, self.model, obs, b, commit, soft)

    @property
    def hour(self) -> HourData:
        """The hour loaded by :meth:`set_hour` (every callback needs one)."""
        if self._hour is None:
            raise RuntimeError("HourNLP: no hour loaded (call set_hour first)")
        return self._hour

    @property
    def n_x(self) -> int:
        return self.var.size

    @property
    def n_g(self) -> int:
        return self.hour.con.size

    @property
    def con(self) -> Layout:
        """This hour's row blocks: the structure's and then ``lines``."""
        return self.hour.con

    # -- evaluation -----------------------------------------------------------------------
    def _state(self, x: np.ndarray):
        """Voltages, injections and branch flows at ``x`` (cached: IPOPT asks several times)."""
        if self._key is not None and np.array_equal(self._key, x):
            return self._cache
        s, var, ns = self.structure, self.var, self.structure.ns
        va = x[var.va.slice]
        vm = x[var.vm.slice]
        u = np.ones(self.net.n_bus, dtype=complex)
        u[ns] = np.exp(1j * va)
        v = u * self.net.slack_vm_pu
        v[ns] = vm * u[ns]
        cur = s.ybus @ v
        sv = v * np.conj(cur)
        vf, vt = v[s.f], v[s.t]
        i_f = s.yff * vf + s.yft * vt
        i_t = s.ytf * vf + s.ytt * vt
        sf, st = vf * np.conj(i_f), vt * np.conj(i_t)
        self._key = np.array(x, copy=True)
        self._cache = (v, u, cur, sv, vf, vt, i_f, i_t, sf, st)
        return self._cache

    def objective(self, x: np.ndarray) -> float:
        s, h, var = self.structure, self.hour, self.var
        p = x[var.p.slice]
        pt = p[s.th]
        f = (s.c_vol * x[var.z.start]
             - s.c_rer * float(h.rer_coef @ p[s.ren])
             + s.c_gen * (float(((h.cost_a * pt + h.cost_b) * pt).sum())
                          + float(x[var.t.slice].sum()))
             + h.const)
        if self.elastic:
            f += self.rho * float(x[var.span("ev", "eq")].sum())
        return f

    def gradient(self, x: np.ndarray) -> np.ndarray:
        s, h, var = self.structure, self.hour, self.var
        grad = np.zeros(var.size)
        grad[var.z.start] = s.c_vol
        p = x[var.p.slice]
        grad[var.p.at(s.th)] += s.c_gen * (2.0 * h.cost_a * p[s.th] + h.cost_b)
        grad[var.p.at(s.ren)] -= s.c_rer * h.rer_coef
        grad[var.t.slice] = s.c_gen
        if self.elastic:
            grad[var.span("ev", "eq")] = self.rho
        return grad

    def constraints(self, x: np.ndarray) -> np.ndarray:
        v, u, cur, sv, vf, vt, i_f, i_t, sf, st = self._state(x)
        s, h, var, con = self.structure, self.hour, self.var, self.hour.con
        ns, base, gens, n = s.ns, s.base, self.net.gens, self.net.n_bus
        p = x[var.p.slice]
        q = x[var.q.slice]
        out = np.empty(con.size)
        pg = np.bincount(gens.bus, p, n)
        qg = np.bincount(s.gbus, q, n) + h.q_fix
        out[con.p_bal.slice] = (base * sv.real - pg + h.p_load)[ns]
        out[con.q_bal.slice] = (base * sv.imag - qg + h.q_load)[ns]
        d = x[s.load_var] - 1.0
        out[con.vol.start] = float(d @ d) + s.vol_const + EPS_VOL - x[var.z.start] ** 2
        out[con.br_from.slice] = s.k_br * (sf.real ** 2 + sf.imag ** 2)
        out[con.br_to.slice] = s.k_br * (st.real ** 2 + st.imag ** 2)
        inv = s.inv
        qu = h.alpha[inv] + h.beta[inv] * q[s.gb_of[inv]]
        out[con.circle.slice] = (p[inv] ** 2 + qu ** 2) / gens.s_max_mva[inv] ** 2
        if self.elastic:
            eb = x[var.eb.slice]
            out[con.br_from.slice] -= eb
            out[con.br_to.slice] -= eb
            out[con.circle.slice] -= x[var.ec.slice]
            vm = x[var.vm.slice]
            ev = x[var.ev.slice]
            out[con.v_hi.slice] = vm - ev
            out[con.v_lo.slice] = vm + ev
            eq = x[var.eq.slice] * h.q_scale
            out[con.q_hi.slice] = q - eq
            out[con.q_lo.slice] = q + eq
        out[con.lines.slice] = (x[var.t.at(h.line_unit)]
                                - h.slopes[h.line_m] * p[s.ren[h.line_unit]])
        return out

    def jacobianstructure(self):
        return self.hour.jac_rows, self.hour.jac_cols

    def _dbranch(self, x):
        """dS_f and dS_t with respect to (va_f, va_t, vm_f, vm_t): (n_br, 4) complex each."""
        v, u, cur, sv, vf, vt, i_f, i_t, sf, st = self._state(x)
        s = self.structure
        uf, ut = u[s.f], u[s.t]
        dsf = np.stack([1j * vf * (np.conj(i_f) - np.conj(s.yff * vf)),
                        -1j * vf * np.conj(s.yft * vt),
                        uf * np.conj(i_f) + vf * np.conj(s.yff * uf),
                        vf * np.conj(s.yft * ut)], axis=1)
        dst = np.stack([-1j * vt * np.conj(s.ytf * vf),
                        1j * vt * (np.conj(i_t) - np.conj(s.ytt * vt)),
                        vt * np.conj(s.ytf * uf),
                        ut * np.conj(i_t) + vt * np.conj(s.ytt * ut)], axis=1)
        return dsf, dst, sf, st

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """The nonzeros of ``jacobianstructure``, block by block (``HourData.jac``)."""
        v, u, cur, sv, vf, vt, i_f, i_t, sf, st = self._state(x)
        s, h, var = self.structure, self.hour, self.var
        jv, jac = h.jac_vals, h.jac
        k = s.j_sel
        r, c, y = s.pr[k], s.pc[k], s.py[k]
        dg = s.pdiag[k]
        ci = np.conj(cur[r])
        # dS/dva = j diag(V) conj(diag(I) - Y diag(V)); dS/dvm = diag(V) conj(Y diag(u))
        # + conj(diag(I)) diag(u), on Ybus' pattern
        d_va = 1j * v[r] * (dg * ci - np.conj(y) * np.conj(v[c]))
        d_vm = v[r] * np.conj(y) * np.conj(u[c]) + dg * ci * u[r]
        jv[jac.p_va.slice] = s.base * d_va.real
        jv[jac.p_vm.slice] = s.base * d_vm.real
        jv[jac.q_va.slice] = s.base * d_va.imag
        jv[jac.q_vm.slice] = s.base * d_vm.imag
        jv[jac.vol_vm.slice] = 2.0 * (x[s.load_var] - 1.0)
        jv[jac.vol_z.start] = -2.0 * x[var.z.start]
        dsf, dst, sf, st = self._dbranch(x)
        kb = s.k_br[:, None]
        jv[jac.br_from.slice] = (2.0 * kb * (np.conj(sf)[:, None] * dsf).real)[s.b4_ok]
        jv[jac.br_to.slice] = (2.0 * kb * (np.conj(st)[:, None] * dst).real)[s.b4_ok]
        inv = s.inv
        p = x[var.p.slice]
        q = x[var.q.slice]
        s2 = self.net.gens.s_max_mva[inv] ** 2
        qu = h.alpha[inv] + h.beta[inv] * q[s.gb_of[inv]]
        jv[jac.circle_p.slice] = 2.0 * p[inv] / s2
        jv[jac.circle_q.slice] = 2.0 * h.beta[inv] * qu / s2
        return jv.copy()

    def hessianstructure(self):
        return self.structure.hess_rows, self.structure.hess_cols

    def hessian(self, x: np.ndarray, lam: np.ndarray, obj_factor: float) -> np.ndarray:
        """The Lagrangian's Hessian, lower triangle: every network term is ``Re(V^H N V)``."""
        v, u, cur, sv, vf, vt, i_f, i_t, sf, st = self._state(x)
        s, h, con = self.structure, self.hour, self.hour.con
        n = self.net.n_bus
        # N of the quadratic form Re(V^H N V), on the pairs of Ybus' pattern
        mu = np.zeros(n, dtype=complex)
        mu[s.ns] = s.base * (lam[con.p_bal.slice] + 1j * lam[con.q_bal.slice])
        nv = mu[s.pr] * s.py
        lf = lam[con.br_from.slice] * s.k_br
        lt = lam[con.br_to.slice] * s.k_br
        muf, mut = 2.0 * lf * sf, 2.0 * lt * st
        idx = np.concatenate([s.kff, s.kft, s.ktf, s.ktt])
        val = np.concatenate([muf * s.yff, muf * s.yft, mut * s.ytf, mut * s.ytt])
        nv = nv + (np.bincount(idx, val.real, s.n_pair)
                   + 1j * np.bincount(idx, val.imag, s.n_pair))
        cm = nv + np.conj(nv[s.ptr])                     # C = N + N^H
        pr, pc, dg = s.pr, s.pc, s.pdiag
        cv_pair = cm * v[pc]
        cv = np.bincount(pr, cv_pair.real, n) + 1j * np.bincount(pr, cv_pair.imag, n)
        vbar, ubar = np.conj(v[pr]), np.conj(u[pr])
        hess = s.hess
        vals = np.empty(hess.size)
        vals[hess.va_va.slice] = ((vbar * cv_pair).real - dg * (vbar * cv[pr]).real)[s.h_low]
        vals[hess.vm_va.slice] = (-(ubar * cv_pair).imag + dg * (ubar * cv[pr]).imag)[s.h_all]
        vals[hess.vm_vm.slice] = ((ubar * cm * u[pc]).real)[s.h_low]
        # branch rows, Gauss-Newton part: 2 l k Re(conj(dS) dS^T)
        dsf, dst, _, _ = self._dbranch(x)
        gn = (2.0 * lf[:, None, None] * (np.conj(dsf)[:, :, None] * dsf[:, None, :]).real
              + 2.0 * lt[:, None, None] * (np.conj(dst)[:, :, None] * dst[:, None, :]).real)
        vals[hess.branch_gn.slice] = gn[s.gn_mask]
        # the J_vol row (2 l on vm, -2 l on z), fuel cost, capability circles
        vals[hess.vol_vm.slice] = 2.0 * lam[con.vol.start]
        vals[hess.vol_z.start] = -2.0 * lam[con.vol.start]
        vals[hess.fuel.slice] = obj_factor * s.c_gen * 2.0 * h.cost_a
        inv = s.inv
        lc = lam[con.circle.slice] * 2.0 / self.net.gens.s_max_mva[inv] ** 2
        vals[hess.circle_p.slice] = lc
        vals[hess.circle_q.slice] = lc * h.beta[inv] ** 2
        return np.bincount(s.h_inv, vals, s.n_hess)

    def intermediate(self, alg_mod, iter_count, *args) -> bool:
        self.iterations = int(iter_count)
        return True

    # -- helpers for the controller -----------------------------------------------------
    def start(self, obs: Observation, b: int, x_prev: np.ndarray | None) -> np.ndarray:
        """A starting point inside the bounds: ``x_prev`` (a solution), else the observation."""
        s, h, var = self.structure, self.hour, self.var
        x = np.zeros(var.size)
        base = var.span("va", "z")                       # what an elastic problem adds to
        if x_prev is not None and x_prev.size >= base.stop:
            x[base] = x_prev[base]
        else:
            vm = np.asarray(obs.vm_pu[b], float)
            va = np.asarray(obs.va_rad[b], float)
            ok = bool(np.all(np.isfinite(vm)) and np.all(np.isfinite(va))
                      and np.all((vm > 0.5) & (vm < 1.5)))
            x[var.vm.slice] = vm[s.ns] if ok else 1.0
            x[var.va.slice] = va[s.ns] if ok else 0.0
            p = np.asarray(obs.p_hi_mw[b], float).copy()
            if s.th.size:
                p[s.th] = obs.thermal_p_mw[b]
            x[var.p.slice] = p
        x = np.clip(x, h.lb, h.ub)
        p = x[var.p.slice]
        x[var.t.slice] = np.max(h.icpt + h.slopes * p[s.ren][:, None], axis=1)
        d = x[s.load_var] - 1.0
        x[var.z.start] = math.sqrt(float(d @ d) + s.vol_const + EPS_VOL)
        if self.elastic:
            # elastic slacks at the violation of the start, so that it is feasible
            g, con = self.constraints(x), h.con
            vm = x[var.vm.slice]
            x[var.ev.slice] = np.maximum.reduce([h.load_lo - vm, vm - h.load_hi,
                                                 np.zeros(vm.size)])
            x[var.eb.slice] = np.maximum(
                np.maximum(g[con.br_from.slice], g[con.br_to.slice]) - 1.0, 0.0)
            x[var.ec.slice] = np.maximum(g[con.circle.slice] - 1.0, 0.0)
            q = x[var.q.slice]
            x[var.eq.slice] = np.maximum(np.maximum(h.q_lo_b - q, q - h.q_hi_b),
                                         0.0) * h.pv_bus / h.q_scale
            slack = var.span("ev", "eq")
            x[slack] = np.minimum(x[slack], h.ub[slack])
        return x

    def action(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each unit's p (inside its bounds) and the voltage of its bus (inside its limits)."""
        gens, h, var = self.net.gens, self.hour, self.var
        x = np.clip(x, h.lb, h.ub)
        p = np.clip(x[var.p.slice], h.act_lo, h.act_hi)
        vm = np.full(self.net.n_bus, float(self.net.slack_vm_pu))
        vm[self.structure.ns] = x[var.vm.slice]
        return p, np.clip(vm[gens.bus], gens.vm_min_pu, gens.vm_max_pu)

    # -- duals, kept across hours: the lines' multipliers by (unit, line) ---------------
    def duals_out(self, mult_g: np.ndarray, zl: np.ndarray, zu: np.ndarray) -> dict:
        h, n_fixed = self.hour, self.structure.con.size
        lines = np.zeros(h.lines.shape)
        lines[h.line_unit, h.line_m] = mult_g[h.con.lines.slice]
        return {"mult_fixed": mult_g[:n_fixed].copy(), "mult_lines": lines,
                "zl": zl.copy(), "zu": zu.copy()}

    def duals_in(self, warm: Mapping) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        h, n_fixed = self.hour, self.structure.con.size
        if (warm.get("mult_fixed") is None or warm["mult_fixed"].size != n_fixed
                or warm["mult_lines"].shape != h.lines.shape or warm["zl"].size != self.n_x):
            return None
        lam = np.concatenate([warm["mult_fixed"],
                              warm["mult_lines"][h.line_unit, h.line_m]])
        return lam, warm["zl"], warm["zu"]
