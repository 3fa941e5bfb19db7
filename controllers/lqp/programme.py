"""The ``lqp`` linear programme's layout: named column and row blocks, the matrix, fixed bounds.

:class:`Programme` writes LinDistFlow of a :class:`twin.controllers.lqp.feeder.Feeder`
as one LP: the balances of Eqs. (cons_active_power_balance) and
(cons_reactive_power_balance) and the voltage drops, row by row; the J_vol
surrogate of Eq. (voltage_flcutuation_editor_comment2) as pieces of U per bus;
the fuel cost of Eq. (thermal_gen_cost) and the mismatch costs of Eqs.
(wind_reserve_cost)-(solar-penalty-cost) as bounded piece columns; the branch
ratings of Eq. (cons_branch_flow) and the capability circles of Eqs.
(cons_gen_reactive_power_*) as inner polygons; elastic slacks on the voltage,
reactive and rating limits. Each hour changes only bounds and costs, which the
helpers here compute. ``docs/lqp.md`` derives every term.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import sparse

from twin.controllers.layout import Layout
from twin.controllers.lqp.config import INF, THERMAL_PIECES, V_BREAKS, VOLTAGE_WEIGHT, LQPConfig
from twin.controllers.lqp.feeder import Feeder


class Weights(NamedTuple):
    """The objective's weights per term, Eq. (optimization_obj): w / N of each."""

    k_vol: float
    k_rer: float
    k_gen: float
    n_load: int


class Programme:
    """Columns (``col``), rows (``row``) and the CSC matrix (``a_matrix``) of one feeder's LP.

    Columns, p.u.: ``u`` (U per bus), ``p``, ``q`` (flow into each child's
    branch), ``pg``, ``qg`` (units), ``d`` (mismatch-cost pieces, Q + 1 per
    renewable unit), ``t`` (fuel-cost pieces per thermal unit), ``v`` (J_vol
    pieces per child bus), ``xq`` (q beyond a unit's limits, above then
    below), ``s_lo``, ``s_hi`` (a load-bus U beyond its limits), ``e`` (a
    rated branch's flow beyond its rating: +P, -P, +Q, -Q); with ``storage_bus``
    (``storage: optimise``), ``sp``: each storage device's injection, + discharging,
    in its bus's balance as a unit's output is.

    Rows: ``pb``, ``qb`` (balances), ``drop`` (voltage drops), ``vdev`` (U =
    its pieces), ``th`` (thermal output = its pieces), ``share`` (q sharing at
    a bus), ``br`` (branch polygons), ``ren`` (renewable output = its pieces),
    ``cap`` (capability polygons). ``hour_cols`` and ``hour_rows`` are the
    columns and rows whose bounds change each hour.
    """

    def __init__(self, feeder: Feeder, thermal: np.ndarray, config: LQPConfig,
                 n_q: int, storage_bus: np.ndarray | None = None) -> None:
        self.feeder, self.thermal, self.config = feeder, thermal, config
        self.storage_bus = np.zeros(0, dtype=np.int64) if storage_bus is None else (
            np.asarray(storage_bus, dtype=np.int64))
        """Bus (position) of each storage column ``sp``; none without ``storage: optimise``."""
        fd = feeder
        n, m, g = fd.net.n_bus, fd.child.size, fd.n_gen
        ren, inv, th = fd.renewable, fd.inverter, thermal
        n_r, n_seg, n_t = ren.size, n_q + 1, th.size
        self.n_q = n_q
        self.k_v = k_v = 2 * len(V_BREAKS) + 2
        self.rated = rated = np.flatnonzero(np.isfinite(fd.rate_eq))
        self.kb, self.kc = config.branch_sides // 2, config.capability_sides // 2
        self.col = Layout(("u", n), ("p", m), ("q", m), ("pg", g), ("qg", g),
                          ("d", n_r * n_seg), ("t", n_t * THERMAL_PIECES), ("v", m * k_v),
                          ("xq", 2 * g), ("s_lo", m), ("s_hi", m), ("e", 4 * rated.size))
        if self.storage_bus.size:
            self.col = self.col.extend(("sp", self.storage_bus.size))
        self.row = Layout(("pb", m), ("qb", m), ("drop", m), ("vdev", m), ("th", n_t),
                          ("share", fd.share_pairs.shape[0]), ("br", self.kb * rated.size),
                          ("ren", n_r), ("cap", self.kc * inv.size))
        self.n_col, self.n_row = self.col.size, self.row.size
        self.a_matrix = self._matrix()
        self._fixed_bounds()
        span = self.col.span("pg", "s_hi")
        self.hour_cols = np.arange(span.start, span.stop, dtype=np.int32)
        span = self.row.span("pb", "br")
        self.hour_rows = np.arange(span.start, span.stop, dtype=np.int32)
        span = self.col.span("pg", "sp" if "sp" in self.col else "e")
        self.cost_cols = np.arange(span.start, span.stop, dtype=np.int32)
        """The columns whose costs are set each solve (those before cost nothing)."""

    def _matrix(self) -> sparse.csc_matrix:
        fd, col, row, th = self.feeder, self.col, self.row, self.thermal
        m, g, base = fd.child.size, fd.n_gen, fd.base
        ri, ci, vi = [], [], []

        def put(r, c, v):
            r, c, v = np.broadcast_arrays(np.asarray(r, dtype=np.int64),
                                          np.asarray(c, dtype=np.int64), np.asarray(v, float))
            ri.append(r.ravel())
            ci.append(c.ravel())
            vi.append(v.ravel())

        i = np.arange(m)
        c_bus = fd.child
        par = fd.parent[c_bus]
        # balances: in - out to the children + the units' injection - shunt consumption
        # = load + series losses of the bus's branch
        put(row.pb.at(i), col.p.at(i), 1.0)
        put(row.qb.at(i), col.q.at(i), 1.0)
        below = fd.pos[par] >= 0              # the parent is not the slack
        put(row.pb.at(fd.pos[par[below]]), col.p.at(i[below]), -1.0)
        put(row.qb.at(fd.pos[par[below]]), col.q.at(i[below]), -1.0)
        gen_row = fd.pos[fd.gen_bus]          # no unit sits on the slack bus (a case error)
        put(row.pb.at(gen_row), col.pg.at(np.arange(g)), 1.0)
        put(row.qb.at(gen_row), col.qg.at(np.arange(g)), 1.0)
        # elastic reactive power beyond a unit's limits (+ above, - below)
        put(row.qb.at(gen_row), col.xq.at(np.arange(g)), 1.0)
        put(row.qb.at(gen_row), col.xq.at(g + np.arange(g)), -1.0)
        pu, qu = fd.p_per_u[c_bus], fd.q_per_u[c_bus]
        put(row.pb.at(i[pu != 0]), col.u.at(c_bus[pu != 0]), -pu[pu != 0])
        put(row.qb.at(i[qu != 0]), col.u.at(c_bus[qu != 0]), qu[qu != 0])
        # voltage drop: a_c U_c - a_u U_u + 2 (r P + x Q) = D
        put(row.drop.at(i), col.u.at(c_bus), fd.a_c)
        put(row.drop.at(i), col.u.at(par), -fd.a_u)
        put(row.drop.at(i), col.p.at(i), 2.0 * fd.r_eq)
        put(row.drop.at(i), col.q.at(i), 2.0 * fd.x_eq)
        # voltage pieces and elastic slacks: U - sum v_k - s_hi + s_lo = (lowest breakpoint)^2
        put(row.vdev.at(i), col.u.at(c_bus), 1.0)
        put(np.repeat(row.vdev.at(i), self.k_v), col.v.at(np.arange(col.v.size)), -1.0)
        put(row.vdev.at(i), col.s_hi.at(i), -1.0)
        put(row.vdev.at(i), col.s_lo.at(i), 1.0)
        # thermal output = window's lower end + its cost pieces
        n_t = th.size
        put(row.th.at(np.arange(n_t)), col.pg.at(th), 1.0)
        put(np.repeat(row.th.at(np.arange(n_t)), THERMAL_PIECES),
            col.t.at(np.arange(col.t.size)), -1.0)
        # q sharing: w_a (q_a - q0_a) = w_b (q_b - q0_b), q in p.u.
        for j, (a, b) in enumerate(fd.share_pairs):
            put(row.share.at(j), col.qg.at(a), fd.share_w[a] * base)
            put(row.share.at(j), col.qg.at(b), -fd.share_w[b] * base)
        # renewable output = sum of its mismatch-cost pieces
        n_r = fd.renewable.size
        put(row.ren.at(np.arange(n_r)), col.pg.at(fd.renewable), 1.0)
        put(np.repeat(row.ren.at(np.arange(n_r)), self.n_q + 1),
            col.d.at(np.arange(col.d.size)), -1.0)
        # branch polygons on (P - rate e_P, Q - rate e_Q), e = e+ - e-: normals (2k+1) pi / K
        kb, kc = self.kb, self.kc
        phi = (2 * np.arange(kb) + 1) * math.pi / self.config.branch_sides
        cs, sn = _clean(np.cos(phi)), _clean(np.sin(phi))
        self.br_normal = np.stack([cs, sn], axis=1)          # (kb, 2)
        for j, e in enumerate(self.rated):
            r0 = row.br.at(j * kb + np.arange(kb))
            e0, rate = col.e.at(4 * j), fd.rate_eq[e]
            put(r0, col.p.at(e), cs)
            put(r0, col.q.at(e), sn)
            for k, coef in enumerate((-cs, cs, -sn, sn)):
                put(r0, e0 + k, rate * coef)
        # inverter capability: inner polygon with vertices at -90 + 360 k / K deg (p >= 0 half)
        n_cap = self.config.capability_sides
        alpha = -0.5 * math.pi + (2 * np.arange(kc) + 1) * math.pi / n_cap
        ca, sa = _clean(np.cos(alpha)), _clean(np.sin(alpha))
        for j, gi in enumerate(fd.inverter):
            r0 = row.cap.at(j * kc + np.arange(kc))
            put(r0, col.pg.at(gi), ca)
            put(r0, col.qg.at(gi), sa)
        if "sp" in col:                       # storage injects into its bus's balance
            put(row.pb.at(fd.pos[self.storage_bus]), col.sp.at(np.arange(col.sp.size)), 1.0)
        rr, cc, vv = (np.concatenate(x) for x in (ri, ci, vi))
        keep = vv != 0.0
        a_mat = sparse.csc_matrix((vv[keep], (rr[keep], cc[keep])), shape=(self.n_row,
                                                                            self.n_col))
        a_mat.sum_duplicates()
        a_mat.sort_indices()
        return a_mat

    def _fixed_bounds(self) -> None:
        """What does not change from hour to hour: bounds of U and the slacks, the polygons."""
        fd, col, row, cfg = self.feeder, self.col, self.row, self.config
        net = fd.net
        lo, hi = np.full(self.n_col, -INF), np.full(self.n_col, INF)
        lo[col.u.slice], hi[col.u.slice] = 0.25, 2.25
        vs2 = float(net.slack_vm_pu) ** 2
        lo[col.u.at(net.slack)] = hi[col.u.at(net.slack)] = vs2
        lo[col.span("d", "e")] = 0.0           # pieces and slacks
        self.col_lo, self.col_hi = lo, hi
        rlo, rhi = np.zeros(self.n_row), np.zeros(self.n_row)
        # the polygons' half-widths; each hour shifts them for the flows at the two ends
        self.br_ring = (fd.rate_eq[self.rated] * (1.0 - cfg.rating_margin)
                        * math.cos(math.pi / cfg.branch_sides))
        s_in = np.repeat(net.gens.s_max_mva[fd.inverter] / fd.base * (1.0 - cfg.q_margin)
                         * math.cos(math.pi / cfg.capability_sides), self.kc)
        rlo[row.cap.slice] = -INF
        rhi[row.cap.slice] = s_in
        self.row_lo, self.row_hi = rlo, rhi

    def costs(self, model) -> tuple[np.ndarray, Weights]:
        """The columns' costs that do not change from hour to hour, and the objective's
        weights, from the hour model."""
        col, cfg = self.col, self.config
        n_r, n_t = self.feeder.renewable.size, self.thermal.size
        w = Weights(k_vol=model.w_vol / max(model.n_load, 1), k_rer=model.w_rer / max(n_r, 1),
                    k_gen=model.w_gen / max(n_t + n_r, 1), n_load=model.n_load)
        cost = np.zeros(self.n_col)
        cost[col.xq.slice] = cfg.elastic_penalty
        cost[col.span("s_lo", "s_hi")] = cfg.elastic_penalty * VOLTAGE_WEIGHT
        cost[col.e.slice] = cfg.elastic_penalty
        seg = np.arange(self.n_q + 1)
        slope = (model.c_reserve * seg - model.c_penalty * (self.n_q - seg)) / self.n_q
        cost[col.d.slice] = np.tile(w.k_gen * slope * self.feeder.base, n_r)
        if "sp" in col:                       # a MW discharged costs the stored energy's value
            cost[col.sp.slice] = w.k_gen * cfg.storage_value * self.feeder.base
        return cost, w

    # -- what each hour changes -----------------------------------------------------------
    def voltage_pieces(self, pv: np.ndarray):
        """Per non-slack bus: whether a unit holds its voltage, the U breakpoints of its
        pieces (the limits, tightened by the margin, and the deviations of ``V_BREAKS``
        between them), their widths and the slopes of ``(1 - sqrt(U))^2`` on them."""
        fd = self.feeder
        net, c = fd.net, fd.child
        has_pv = np.zeros(net.n_bus, dtype=bool)
        has_pv[fd.gen_bus[pv]] = True
        hp = has_pv[c]
        vmin = np.asarray(net.vm_min_pu, float)[c]
        vmax = np.asarray(net.vm_max_pu, float)[c]
        vmin = np.where(hp, np.maximum(vmin, fd.bus_vm_lo[c]), vmin)
        vmax = np.where(hp, np.minimum(vmax, fd.bus_vm_hi[c]), vmax)
        marg = self.config.voltage_margin_pu
        # the pieces always contain 1 (a bus whose limits exclude 1 gets them widened to it)
        v_lo = np.minimum(np.maximum(vmin + marg, 0.5), 1.0)
        v_hi = np.maximum(np.minimum(vmax - marg, 1.5), 1.0)
        dev = np.concatenate([-np.array(V_BREAKS[::-1]), [0.0], V_BREAKS]) + 1.0
        vb = np.concatenate([v_lo[:, None], np.clip(dev[None, :], v_lo[:, None], v_hi[:, None]),
                             v_hi[:, None]], axis=1)
        ub = vb ** 2
        u_w = np.diff(ub, axis=1)
        g_u = (1.0 - vb) ** 2
        u_slope = np.where(u_w > 0, np.diff(g_u, axis=1) / np.where(u_w > 0, u_w, 1.0), 0.0)
        return hp, ub, u_w, u_slope

    def share_rows(self, pv: np.ndarray) -> np.ndarray:
        """Right-hand sides of the q-sharing rows: consecutive in-service voltage-holding units
        of a bus are tied; the other rows are free, NaN here (a unit out of service takes no
        share)."""
        fd = self.feeder
        rhs = np.full(fd.share_pairs.shape[0], np.nan)
        w, q0 = fd.share_w, fd.share_q0
        for units in fd.units_at_shared_bus:
            on = units[pv[units]]
            for a, k in zip(on[:-1], on[1:]):
                rhs[fd.share_row_of[(int(a), int(k))]] = w[a] * q0[a] - w[k] * q0[k]
        return rhs

    def rating_rows(self, lp: np.ndarray, lq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the branch polygons' rows ``n . (P, Q)``: both ends within the rating.

        The series flow (P, Q) leaves the parent end as (P, Q - charging there) and reaches the
        child end as (P - L^P, Q - L^Q + charging there); the twin rates the larger end. Each
        end is a constant shift s of (P, Q), so ``|n . ((P, Q) - s)| <= ring`` for both is one
        two-sided row per normal n.
        """
        fd, e = self.feeder, self.rated
        s_par = np.stack([np.zeros(e.size), fd.bch_u[e]], axis=1)
        s_chi = np.stack([lp[e], lq[e] - fd.bch_c[e]], axis=1)
        a1 = s_par @ self.br_normal.T                      # (n_rated, kb)
        a2 = s_chi @ self.br_normal.T
        ring = self.br_ring[:, None]
        lo, hi = -ring + np.maximum(a1, a2), ring + np.minimum(a1, a2)
        mid = 0.5 * (lo + hi)                              # losses beyond the rating itself
        return np.minimum(lo, mid).ravel(), np.maximum(hi, mid).ravel()


def _clean(a: np.ndarray) -> np.ndarray:
    """cos/sin values without the rounding noise of exact zeros (cos(pi/2) = 6e-17)."""
    a = np.asarray(a, dtype=float)
    return np.where(np.abs(a) < 1e-12, 0.0, a)
