"""One hour and scenario of the ``ip`` problem: bounds, coefficients and the epigraph lines.

:class:`HourData` turns an observation into the numbers IPOPT needs for the
hour: the units' active-power bounds from the unit rules (Eqs.
cons_gen_active_power_thermal, cons_ramp_rate_thermal,
cons_gen_active_power_wind and _solar), the twin's reactive split
``q_u = alpha_u + beta_u Q_b`` and its bus ranges (Eqs.
cons_gen_reactive_power_*), the voltage bounds (Eqs. cons_load_voltage,
cons_gen_voltage_*), the objective's coefficients (Eqs. renewable_accommdation,
thermal_gen_cost) and the lines ``t_j >= line_m(p_j)`` of the mismatch costs
(Eqs. wind_reserve_cost to solar-penalty-cost) that can be active. The
lines' rows come last (block ``lines``), so every other row keeps its place.
See ``docs/ip.md``, *Formulation*.
"""

from __future__ import annotations

import numpy as np

from twin.controllers.ip.config import INF, Q_MARGIN, S_MARGIN, SOFT_CLASSES, VM_MARGIN, VM_WIDE
from twin.controllers.ip.structure import Structure
from twin.control import Observation


class HourData:
    """Scenario ``b``'s hour with thermal ``commit`` (N_T,), on the network's :class:`Structure`.

    ``soft``: the limit classes an elastic problem softens, of ``voltage``
    (load voltages), ``branch`` (ratings) and ``q`` (unit reactive limits:
    the capability circles and the bus ranges); the others keep their elastic
    slacks at 0, i.e. hard.

    What it holds: ``con``, the row layout with this hour's ``lines``;
    ``jac`` and ``jac_rows``, ``jac_cols``, ``jac_vals``, the Jacobian's
    nonzeros with the lines' (blocks ``lines_t``, ``lines_p``); ``lb``,
    ``ub``, ``cl``, ``cu`` and ``bounds_ok`` (no lower bound above its upper
    one); the coefficients the callbacks read.
    """

    def __init__(self, s: Structure, model, obs: Observation, b: int, commit: np.ndarray,
                 soft: tuple[str, ...] = SOFT_CLASSES) -> None:
        self.p_load = np.asarray(obs.p_load_mw[b], dtype=float)
        self.q_load = np.asarray(obs.q_load_mvar[b], dtype=float)
        p_lo, p_hi = self._active_power(s, model, obs, b, commit)
        pv = self._reactive_split(s, obs)
        held, g_lo, g_hi = self._voltage_limits(s, pv)
        self._objective(s, model, obs, b, p_lo, p_hi)
        self._jacobian(s)
        self._bounds(s, p_lo, p_hi, held, g_lo, g_hi, soft)

    def _active_power(self, s: Structure, model, obs: Observation, b: int, commit):
        """p bounds: the unit rules fix every thermal unit but those on and staying on."""
        g, th, ren = s.n_gen, s.th, s.ren
        in_service = np.array(obs.gen_available[b], dtype=bool)
        p_lo, p_hi = np.zeros(g), np.zeros(g)
        on_th = np.zeros(th.size, dtype=bool)
        self.dispatchable = np.zeros(g, dtype=bool)
        if th.size:
            commit = np.asarray(commit, bool)
            request = np.asarray(obs.p_lo_mw[b, th], dtype=float)[None]
            p_fix, on1 = model.thermal_output(obs, b, request, commit[None])
            p_fix, on_th = p_fix[0], on1[0]
            disp = np.asarray(obs.thermal_on[b], bool) & commit & on_th
            p_lo[th] = np.where(disp, obs.p_lo_mw[b, th], p_fix)
            p_hi[th] = np.where(disp, obs.p_hi_mw[b, th], p_fix)
            in_service[th] &= on_th
            self.dispatchable[th] = disp
        p_hi[ren] = np.where(in_service[ren], np.maximum(obs.p_hi_mw[b, ren], 0.0), 0.0)
        self.on_th, self.in_service = on_th, in_service
        # the action's p lies in the observation's bounds (an off unit's [0, 0] even when it
        # starts up: the unit rules then put it at p_min, which is what the problem has)
        self.act_lo = np.asarray(obs.p_lo_mw[b], dtype=float)
        self.act_hi = np.asarray(obs.p_hi_mw[b], dtype=float)
        return p_lo, p_hi

    def _reactive_split(self, s: Structure, obs: Observation) -> np.ndarray:
        """The twin's reactive split (twin.grid.results): q_u = alpha_u + beta_u Q_bus."""
        gens, n_gb, gb_of = s.net.gens, s.gbus.size, s.gb_of
        in_service = self.in_service
        vctl = np.asarray(gens.voltage_control, bool)
        pv = in_service & vctl
        span = gens.q_max_mvar - gens.q_min_mvar
        finite = bool(np.all(np.isfinite(span)))
        q_min0 = np.where(pv, gens.q_min_mvar if finite else 0.0, 0.0)
        w = pv * (np.maximum(span, 1e-9) if finite else 1.0)
        w_bus = np.bincount(gb_of, w, n_gb)
        with np.errstate(divide="ignore", invalid="ignore"):
            share = np.where(pv, w / w_bus[gb_of], 0.0)
        qmin_bus = np.bincount(gb_of, q_min0, n_gb)
        q_set = np.where(in_service & ~vctl, gens.q_set_mvar, 0.0)
        self.alpha = np.where(pv, q_min0 - share * qmin_bus[gb_of], q_set)
        self.beta = share
        self.q_fix = np.bincount(gens.bus, q_set, s.net.n_bus)
        # each holding unit's fixed range is an interval of Q_bus; a bus holds their intersection
        q_lo_b, q_hi_b = np.full(n_gb, -INF), np.full(n_gb, INF)
        hold = np.flatnonzero(pv & (share > 0))
        with np.errstate(invalid="ignore"):
            lo_u = (gens.q_min_mvar[hold] + Q_MARGIN - self.alpha[hold]) / share[hold]
            hi_u = (gens.q_max_mvar[hold] - Q_MARGIN - self.alpha[hold]) / share[hold]
        np.maximum.at(q_lo_b, gb_of[hold], np.where(np.isfinite(lo_u), lo_u, -INF))
        np.minimum.at(q_hi_b, gb_of[hold], np.where(np.isfinite(hi_u), hi_u, INF))
        self.pv_bus = pv_bus = np.bincount(gb_of, pv, n_gb) > 0
        self.q_lo_b = np.where(pv_bus, q_lo_b, 0.0)
        self.q_hi_b = np.where(pv_bus, q_hi_b, 0.0)
        self.q_scale = np.maximum(np.bincount(gb_of, np.where(
            np.isfinite(span), span, 1.0), n_gb), 1e-6)
        return pv

    def _voltage_limits(self, s: Structure, pv: np.ndarray):
        """Load limits (tightened where the twin's power flow solves the voltage), and the
        holding units' limits where a unit holds it."""
        net, gens, ns, n = s.net, s.net.gens, s.ns, s.net.n_bus
        held = np.zeros(n, dtype=bool)
        held[gens.bus[pv]] = True
        g_lo, g_hi = np.full(n, -INF), np.full(n, INF)
        np.maximum.at(g_lo, gens.bus[pv], gens.vm_min_pu[pv])
        np.minimum.at(g_hi, gens.bus[pv], gens.vm_max_pu[pv])
        margin = np.where(held, 0.0, VM_MARGIN)
        self.load_lo = (np.asarray(net.vm_min_pu, float) + margin)[ns]
        self.load_hi = (np.asarray(net.vm_max_pu, float) - margin)[ns]
        return held, g_lo, g_hi

    def _objective(self, s: Structure, model, obs: Observation, b: int, p_lo, p_hi) -> None:
        """Renewable accommodation, fuel cost, and the mismatch lines that can be active."""
        th, ren = s.th, s.ren
        avail = np.asarray(obs.p_avail_mw[b, ren], dtype=float)
        has = avail > 0.0
        self.rer_coef = np.divide(1.0, avail, out=np.zeros_like(avail), where=has)
        pts = np.sort(np.asarray(obs.p_quantiles_mw[b, ren], dtype=float), axis=1)
        nq = pts.shape[1]
        if nq != s.q_n:
            raise ValueError(f"{nq} quantile points; the problem was built for {s.q_n}")
        c_r, c_p = model.c_reserve, model.c_penalty
        mm = np.arange(nq + 1)
        self.slopes = (c_r * mm - c_p * (nq - mm)) / nq
        cum = np.concatenate([np.zeros((ren.size, 1)), np.cumsum(pts, axis=1)], axis=1)
        self.icpt = (-c_r * cum + c_p * (cum[:, -1:] - cum)) / nq
        # line m is the maximum on [W_(m-1), W_m]: keep the lines whose piece has a length
        # and meets the unit's p range (the others never bind)
        a_m = np.concatenate([np.full((ren.size, 1), -np.inf), pts], axis=1)
        b_m = np.concatenate([pts, np.full((ren.size, 1), np.inf)], axis=1)
        lo_r, hi_r = p_lo[ren][:, None], p_hi[ren][:, None]
        self.lines = ((b_m - a_m > 1e-12) & (a_m <= hi_r + 1e-9) & (b_m >= lo_r - 1e-9))
        self.line_unit, self.line_m = np.nonzero(self.lines)
        self.con = s.con.extend(("lines", self.line_unit.size))
        on_th = self.on_th
        self.const = -s.c_rer * float(np.sum(~has))
        self.cost_a = np.where(on_th, model.cost_a, 0.0) if th.size else np.zeros(0)
        self.cost_b = np.where(on_th, model.cost_b, 0.0) if th.size else np.zeros(0)
        if th.size:
            self.const += s.c_gen * float(np.sum(np.where(on_th, model.cost_c, 0.0)))

    def _jacobian(self, s: Structure) -> None:
        """The Jacobian's nonzeros: the fixed rows, then the lines (t_j, p_j), fixed this hour."""
        n_e = self.line_unit.size
        rows = self.con.lines.at(np.arange(n_e))
        self.jac = s.jac.extend(("lines_t", n_e), ("lines_p", n_e))
        self.jac_rows = np.concatenate([s.jac_rows, rows, rows])
        self.jac_cols = np.concatenate([s.jac_cols, s.var.t.at(self.line_unit),
                                        s.var.p.at(s.ren[self.line_unit])])
        self.jac_vals = np.concatenate([s.jac_fixed, np.ones(n_e), -self.slopes[self.line_m]])
        if s.elastic:
            self.jac_vals[self.jac.q_hi_eq.slice] = -self.q_scale
            self.jac_vals[self.jac.q_lo_eq.slice] = self.q_scale

    def _bounds(self, s: Structure, p_lo, p_hi, held, g_lo, g_hi, soft) -> None:
        """Variable bounds ``lb``, ``ub`` and row bounds ``cl``, ``cu``."""
        var, con, ns = s.var, self.con, s.ns
        lb, ub = np.full(var.size, -INF), np.full(var.size, INF)
        if s.elastic:
            # the units' limits stay hard (they bound the setpoints); the load limits are rows
            vlo = np.where(held[ns], np.maximum(g_lo[ns], VM_WIDE[0]), VM_WIDE[0])
            vhi = np.where(held[ns], np.minimum(g_hi[ns], VM_WIDE[1]), VM_WIDE[1])
            bad = vlo > vhi
            vlo[bad] = vhi[bad] = 0.5 * (vlo[bad] + vhi[bad])
            qlo = np.where(self.pv_bus, -INF, 0.0)
            qhi = np.where(self.pv_bus, INF, 0.0)
        else:
            vlo = np.maximum(self.load_lo, g_lo[ns])
            vhi = np.minimum(self.load_hi, g_hi[ns])
            qlo, qhi = self.q_lo_b, self.q_hi_b
        lb[var.vm.slice], ub[var.vm.slice] = vlo, vhi
        lb[var.p.slice], ub[var.p.slice] = p_lo, p_hi
        lb[var.q.slice], ub[var.q.slice] = qlo, qhi
        lb[var.z.start] = 0.0
        if s.elastic:
            lb[var.span("ev", "eq")] = 0.0
            unknown = set(soft) - set(SOFT_CLASSES)
            if unknown:
                raise ValueError(f"soft: unknown limit classes {sorted(unknown)}")
            for name, part in (("voltage", var.ev.slice), ("branch", var.eb.slice),
                               ("q", var.span("ec", "eq"))):
                if name not in soft:
                    ub[part] = 0.0
            self.soft = tuple(soft)
        cl, cu = np.zeros(con.size), np.zeros(con.size)
        cl[con.vol.start] = -INF
        cl[con.span("br_from", "circle")] = -INF
        cu[con.span("br_from", "circle")] = 1.0 - S_MARGIN
        if s.elastic:
            cl[con.v_hi.slice], cu[con.v_hi.slice] = -INF, self.load_hi
            cl[con.v_lo.slice], cu[con.v_lo.slice] = self.load_lo, INF
            cl[con.q_hi.slice] = -INF
            cu[con.q_hi.slice] = np.where(self.pv_bus, self.q_hi_b, INF)
            cl[con.q_lo.slice] = np.where(self.pv_bus, self.q_lo_b, -INF)
            cu[con.q_lo.slice] = INF
        cl[con.lines.slice] = self.icpt[self.line_unit, self.line_m]
        cu[con.lines.slice] = INF
        self.lb, self.ub, self.cl, self.cu = lb, ub, cl, cu
        self.bounds_ok = bool(np.all(lb <= ub) and np.all(cl <= cu))
