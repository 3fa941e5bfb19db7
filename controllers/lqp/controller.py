"""The ``lqp`` controller: each hour, the LinDistFlow programme of every scenario, solved by HiGHS.

Each hour and scenario it commits the thermal units by the rule every built-in
controller uses (:func:`twin.controllers.nominal.commitment`), loads the hour's
bounds and costs into the programme (:class:`twin.controllers.lqp.programme.Programme`),
solves it ``passes`` times (each pass re-touches the J_vol surrogate at the
previous pass's voltages and takes the losses from its flows), and sends the
optimum's active powers and the voltages at the units' buses as the setpoints
``[p, v]`` (paper Eq. action). What the twin records is their true reward and
objective under its AC power flow, not the model's. ``docs/lqp.md`` has the
model, the objective term by term, the constraints, the solver and the
measurements behind the defaults.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import numpy as np

from twin.controllers.lqp.config import (INF, P_TINY, THERMAL_PIECES, TOL_ELASTIC, LQPConfig,
                                    import_highspy, quiet_stdout)
from twin.controllers.lqp.feeder import Feeder
from twin.controllers.lqp.programme import Programme
from twin.controllers.lqp.storage import setpoints, storage_devices, storage_mode, window
from twin.controllers.nominal import NominalController, commitment, residual_load
from twin.nominal import device_injection_mw, storage_first
from twin import metrics
from twin.control import Action, Controller, Observation

class LinDistFlowController(Controller):
    """LinDistFlow of the radial feeder as an LP per hour and scenario, solved by HiGHS.

    Parameters
    ----------
    net : Network
        A radial network (LinDistFlow is a tree model).
    reserve_margin : float
        Thermal commitment reserve, as :func:`twin.controllers.nominal.commitment`
        (default 0.1, the nominal controller's).
    loss_correction : bool
        Hold the branch losses at last hour's (then the previous pass's)
        values instead of dropping them (default True).
    passes : int
        Solves per hour and scenario (default 3): a pass after the first
        re-touches the J_vol surrogate at the previous pass's voltages (a
        majorize-minimize step) and takes the losses from its flows, which
        cuts the model error about tenfold a pass; warm-started, it costs a
        fraction of the first. With 2, a unit at its reactive limit ended
        0.02-0.05 MVAr beyond it in 8 of 500 hours of the 118-bus system
        (the margin is 0.018 MVAr); with 3 in none.
    branch_sides, capability_sides : int
        Sides of the inner polygons of the branch-rating circle (default 12:
        between its vertices the polygon reaches cos(15 deg) = 96.6 % of the
        rating) and of the inverter capability circle (default 16: 98.1 %);
        multiples of 4, so that the axes' points are vertices.
    elastic_penalty : float
        Cost of one unit of an elastic slack, p.u. of q or fraction of a
        rating (default 1e4; a voltage slack, p.u. of U, costs 100 times
        more): 1 MVAr beyond a unit's limits costs 100 and a voltage 0.001
        p.u. beyond its limits 2000, where all the objective's terms together
        are of order 1 an hour.
    voltage_margin_pu : float
        Tightening of every voltage limit, a margin for the model error
        (default 0.001 p.u.; the error is about 1e-6 p.u. in ordinary hours
        and reached 7e-4 where a fault drove the flows to twice the ratings):
        a solution sits on its limits, and the twin counts a voltage 1e-9 p.u.
        beyond them as a violation.
    q_margin : float
        Tightening of every unit's reactive limits, a fraction of its range
        (default 0.01): a voltage-holding unit's q is what the AC power flow
        makes of the setpoints, and a unit the programme puts on its limit
        would otherwise end up 1e-4 MVAr beyond it (the twin's tolerance is
        1e-6 MVAr).
    rating_margin : float
        Tightening of every branch rating, a fraction of it (default 0.01): the
        polygons' vertices lie on the tightened circle.
    j_vol_floor : float
        Smallest J0 of the J_vol surrogate (default 1e-3 p.u.): a tangent at
        J0 -> 0 would weight the voltage term without bound.
    n_quantiles : int
        Forecast points the programme is built for (default 32, the weather
        models'); an observation with another number rebuilds it once.
    time_limit_s : float
        HiGHS time limit per solve (default 1.0 s); a solve that does not end
        optimal falls back to the nominal setpoints, with a message.
    storage : bool or str
        Set the plant's storage devices (default False: they follow their own
        rule). True or ``"rule"``: storage first inside each device's window for
        the hour (:func:`twin.nominal.storage_first`), its injection then a
        negative load at its bus in the programme; a rule, not an optimum.
        ``"optimise"``: each device's injection is a column of the programme,
        inside its window, its stored energy worth ``storage_value``
        (:mod:`twin.controllers.lqp.storage`); a device at the slack bus, and a
        scenario whose solve falls back to the nominal setpoints, follow the
        device's own rule.
    storage_value : float
        Value of a MWh of stored energy under ``storage: optimise``, $/MWh,
        weighted as the fuel costs are (default 0.05: a discharge pays it, a
        charge earns it; :mod:`twin.controllers.lqp.storage` has the measurements).
    """

    alias = "lqp"
    programme: Programme
    """The LinDistFlow programme, built by :meth:`_build` (the constructor calls it)."""

    def __init__(self, net, *, reserve_margin: float = LQPConfig.reserve_margin,
                 loss_correction: bool = LQPConfig.loss_correction,
                 passes: int = LQPConfig.passes, branch_sides: int = LQPConfig.branch_sides,
                 capability_sides: int = LQPConfig.capability_sides,
                 elastic_penalty: float = LQPConfig.elastic_penalty,
                 voltage_margin_pu: float = LQPConfig.voltage_margin_pu,
                 q_margin: float = LQPConfig.q_margin,
                 rating_margin: float = LQPConfig.rating_margin,
                 j_vol_floor: float = LQPConfig.j_vol_floor,
                 n_quantiles: int = LQPConfig.n_quantiles,
                 time_limit_s: float = LQPConfig.time_limit_s, storage: bool | str = False,
                 storage_value: float = LQPConfig.storage_value) -> None:
        super().__init__(net)
        self.storage = storage_mode(storage)
        self.config = LQPConfig(
            reserve_margin=reserve_margin, loss_correction=loss_correction, passes=passes,
            branch_sides=branch_sides, capability_sides=capability_sides,
            elastic_penalty=elastic_penalty, voltage_margin_pu=voltage_margin_pu,
            q_margin=q_margin, rating_margin=rating_margin, j_vol_floor=j_vol_floor,
            n_quantiles=n_quantiles, time_limit_s=time_limit_s, storage_value=storage_value)
        if not net.topology.is_radial:
            raise ValueError(f"lqp: LinDistFlow needs a radial feeder; {net.name} has "
                             f"{len(net.topology.loops)} loop(s) of in-service branches "
                             "(open a branch of each loop, or use another controller)")
        self._hs = import_highspy()
        self._nominal = NominalController(net, reserve_margin=self.config.reserve_margin)
        self.feeder = Feeder(net)
        self._storage_names: list[str] = []
        """The storage devices the programme has columns for (``storage: optimise``)."""
        self._sp = np.zeros((0, 0))
        self._build(self.config.n_quantiles)
        self._j0 = np.zeros(0)
        self._basis: list = []
        self.last_solution: list[dict] = []
        """Per scenario, the last hour's model solution (its final pass): ``vm_pu`` = sqrt(U)
        and ``u`` (n_bus,); ``p_mw``, ``q_mvar``, the flow into each bus's branch from its
        parent (n_bus, 0 at the slack); ``gen_p_mw``, ``gen_q_mvar``; the loss constants
        ``loss_p_mw``, ``loss_q_mvar``, ``loss_dv2`` (p.u. of U) per bus; ``slack_p_mw``;
        ``objective``, Eq. (optimization_obj) at the model's voltages and outputs;
        ``s_lo``/``s_hi``, ``e`` the elastic slacks; ``x`` the programme's column values."""
        self.stats = {"solves": 0, "iterations": 0}
        """Solves and simplex iterations so far."""

    @property
    def a_matrix(self):
        """The programme's constraint matrix (scipy.sparse CSC, rows x columns)."""
        return self.programme.a_matrix

    # -- the programme, once per forecast size ---------------------------------------------
    def _build(self, n_q: int, storage_bus: np.ndarray | None = None) -> None:
        """The programme for ``n_q`` forecast points (and storage at ``storage_bus``: the
        last programme's by default), passed to a fresh HiGHS once."""
        if storage_bus is None and hasattr(self, "programme"):
            storage_bus = self.programme.storage_bus
        self.programme = prog = Programme(self.feeder, self.thermal, self.config, n_q,
                                          storage_bus)
        self.cost, self.weights = prog.costs(self.model)
        hs, a_mat = self._hs, prog.a_matrix
        with quiet_stdout():
            h = hs.Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("presolve", "off")    # presolve would discard the warm start
        h.setOptionValue("solver", "simplex")
        h.setOptionValue("threads", 1)
        st = h.passModel(prog.n_col, prog.n_row, int(a_mat.nnz), int(hs.MatrixFormat.kColwise),
                         int(hs.ObjSense.kMinimize), 0.0, self.cost, prog.col_lo, prog.col_hi,
                         prog.row_lo, prog.row_hi, a_mat.indptr.astype(np.int32),
                         a_mat.indices.astype(np.int32), a_mat.data,
                         np.zeros(prog.n_col, dtype=np.int32))
        if st != hs.HighsStatus.kOk:
            raise RuntimeError(f"lqp: HiGHS refused the programme ({st})")
        self._highs = h

    # -- protocol ---------------------------------------------------------------------------
    def bind(self, model) -> None:
        super().bind(model)
        self._nominal.bind(model)
        self.cost, self.weights = self.programme.costs(self.model)

    def prepare_kernels(self) -> None:
        """The reward's mismatch costs (:meth:`_model_objective`) readied at build."""
        metrics.mismatch_costs(np.zeros((1, 1)), np.zeros((1, 1, 2)))

    def reset(self, *, seeds: Sequence[int]) -> None:
        super().reset(seeds=seeds)
        b = len(seeds)
        self._j0 = np.full(b, np.nan)          # no J_vol seen yet
        self._basis = [None] * b
        self.last_solution = [{} for _ in range(b)]

    def get_state(self) -> dict:
        state = super().get_state()
        state["j0"] = np.array(self._j0, dtype=float)
        # the bases as HighsBasisStatus codes, so that a resumed run starts each scenario's
        # next solve from the basis the uninterrupted run would
        state["basis"] = [None if bs is None else {
            "col": np.array([int(v) for v in bs.col_status], dtype=np.int8),
            "row": np.array([int(v) for v in bs.row_status], dtype=np.int8)}
            for bs in self._basis]
        return state

    def set_state(self, state: Mapping) -> None:
        super().set_state(state)
        self._j0 = np.array(state["j0"], dtype=float)
        self._basis = [None if bs is None else self._make_basis(bs["col"], bs["row"])
                       for bs in state["basis"]]

    def act(self, obs: Observation) -> Action:
        n_b = obs.p_load_mw.shape[0]
        if len(self._basis) != n_b:               # act without reset (a test, a notebook)
            self.reset(seeds=[0] * n_b)
        if obs.p_quantiles_mw.shape[-1] != self.programme.n_q:
            self._build(int(obs.p_quantiles_mw.shape[-1]))
            self._basis = [None] * n_b
        if self.storage == "optimise":
            self._storage_columns(obs, n_b)
        th = self.thermal
        commit = commitment(obs, th, residual_load(obs, self.feeder.renewable_all),
                            self.config.reserve_margin)
        p_th, on_th = self.model.thermal_output(obs, np.arange(n_b), obs.p_lo_mw[:, th],
                                                commit)
        devices = None
        if self.storage == "rule" and obs.devices:
            # storage first, inside each device's window for the hour; the programme then
            # sees its injection as negative load at its bus
            floor = np.where(on_th, obs.p_lo_mw[:, th], 0.0).sum(axis=1)
            devices, _ = storage_first(obs, residual_load(obs, self.feeder.renewable_all),
                                       floor)
            obs = dataclasses.replace(obs, p_load_mw=np.asarray(obs.p_load_mw)
                                      - device_injection_mw(obs, devices))
        p = np.array(obs.p_hi_mw, dtype=float)
        vm = np.ones_like(p)
        for b in range(n_b):
            p[b], vm[b] = self._solve(obs, b, commit[b], p_th[b], on_th[b])
        if self.storage == "optimise":
            devices = {n: {"p_set_mw": self._sp[:, k].copy()}
                       for k, n in enumerate(self._storage_names)}
        return Action(p_mw=p, vm_pu=vm, commit=commit, devices=devices)

    def _storage_columns(self, obs: Observation, n_b: int) -> None:
        """``storage: optimise``: the programme with a column for each storage device the
        observation shows (rebuilt when they change; a basis of another programme is
        dropped), and this hour's setpoints NaN (their own rule) until a solve sets them."""
        names, buses = storage_devices(obs, self.net.slack)
        prog = self.programme
        if names != self._storage_names or not np.array_equal(buses, prog.storage_bus):
            self._storage_names = names
            self._build(prog.n_q, buses)
            prog = self.programme
            self._basis = [bs if bs is not None and len(bs.col_status) == prog.n_col
                           and len(bs.row_status) == prog.n_row else None
                           for bs in self._basis]
        self._sp = np.full((n_b, len(names)), np.nan)

    # -- one scenario's hour ---------------------------------------------------------------
    def _hour_columns(self, obs: Observation, b: int, dispatch, in_service, p_th):
        """This hour's column bounds (set in HiGHS) and costs (returned, with what the passes
        need: the thermal windows' lower ends, the voltage pieces and the q-sharing rows)."""
        fd, prog, gens = self.feeder, self.programme, self.net.gens
        col, base, th, ren = prog.col, fd.base, self.thermal, fd.renewable
        # units: p (MW here, p.u. in the programme), q
        glo = np.where(in_service, obs.p_lo_mw[b], 0.0)
        ghi = np.where(in_service, obs.p_hi_mw[b], 0.0)
        fixed = ~dispatch[th]
        glo[th[fixed]] = ghi[th[fixed]] = p_th[fixed]
        tiny = ren[ghi[ren] <= P_TINY * base]
        glo[tiny] = ghi[tiny]
        pv = in_service & np.asarray(gens.voltage_control, bool)
        s_max = gens.s_max_mva
        qlo = np.maximum(gens.q_min_mvar, -s_max)
        qhi = np.minimum(gens.q_max_mvar, s_max)
        q_in = self.config.q_margin * (qhi - qlo)
        qlo = np.where(pv, qlo + q_in, 0.0)
        qhi = np.where(pv, qhi - q_in, 0.0)
        pq = in_service & ~pv
        qlo[pq] = qhi[pq] = gens.q_set_mvar[pq]
        # mismatch-cost pieces: widths between the sorted forecast points, the last unbounded
        w = np.sort(np.maximum(np.asarray(obs.p_quantiles_mw[b][ren], float), 0.0), axis=1)
        d_hi = np.diff(np.concatenate([np.zeros((ren.size, 1)), w,
                                       np.full((ren.size, 1), INF)], axis=1), axis=1)
        # thermal pieces over the window of each dispatchable unit
        t_lo = glo[th]
        t_w = np.where(dispatch[th], (ghi[th] - glo[th]) / THERMAL_PIECES, 0.0)
        x_k = t_lo[:, None] + t_w[:, None] * np.arange(THERMAL_PIECES + 1)
        a, bb = self.model.cost_a, self.model.cost_b
        t_cost = self.weights.k_gen * base * (a[:, None] * (x_k[:, :-1] + x_k[:, 1:])
                                              + bb[:, None])
        hp, ub, u_w, u_slope = prog.voltage_pieces(pv)
        # elastic: q beyond the limits of an in-service voltage-holding unit; voltages beyond
        # the limits of a load bus, but not of a bus whose voltage a unit holds: its setpoint
        # is bounded by the unit's limits, there the unit's q gives instead (as in the twin)
        xq_hi = np.tile(np.where(pv, INF, 0.0), 2)
        s_room = np.where(hp, 0.0, INF)
        zero = {name: np.zeros(col[name].size)
                for name in ("d", "t", "v", "xq", "s_lo", "s_hi")}
        var_lo = col.pack(pg=glo / base, qg=qlo / base, **zero)
        var_hi = col.pack(pg=ghi / base, qg=qhi / base, d=d_hi / base,
                          t=np.repeat(t_w / base, THERMAL_PIECES), v=u_w, xq=xq_hi,
                          s_lo=s_room, s_hi=s_room)
        self._highs.changeColsBounds(prog.hour_cols.size, prog.hour_cols, var_lo, var_hi)
        if "sp" in col:                        # storage: inside each device's window
            s_lo, s_hi = window(obs, b, self._storage_names, base)
            sp = np.arange(col.sp.start, col.sp.stop, dtype=np.int32)
            self._highs.changeColsBounds(sp.size, sp, s_lo, s_hi)
        cost = self.cost.copy()
        # accommodation, -w_RER/N_R p/p_avail; a unit with next to nothing available (night
        # PV: 1e-55 MW) is fixed at it instead, its cost coefficient would be 1e55
        pa = np.asarray(obs.p_avail_mw[b], float)[ren]
        cost[col.pg.at(ren)] = np.where(pa > P_TINY * base, -self.weights.k_rer * base
                                        / np.maximum(pa, P_TINY * base), 0.0)
        cost[col.t.slice] = t_cost.ravel()
        return cost, t_lo, (hp, ub, u_w, u_slope), prog.share_rows(pv)

    def _solve(self, obs: Observation, b: int, commit: np.ndarray, p_th: np.ndarray,
               on_th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        prog, hs, h, cfg = self.programme, self._hs, self._highs, self.config
        col, row, base = prog.col, prog.row, self.feeder.base
        th = self.thermal
        in_service = np.array(obs.gen_available[b], dtype=bool)
        in_service[th] &= on_th
        dispatch = np.zeros(self.feeder.n_gen, dtype=bool)
        dispatch[th] = np.asarray(obs.thermal_on[b], bool) & commit & on_th
        cost, t_lo, (hp, ub, u_w, u_slope), share = self._hour_columns(
            obs, b, dispatch, in_service, p_th)
        load_p = np.asarray(obs.p_load_mw[b], float)[self.feeder.child] / base
        load_q = np.asarray(obs.q_load_mvar[b], float)[self.feeder.child] / base
        # every scenario starts from its own basis (none: HiGHS's slack basis), whatever the
        # object solved last, so that a scenario gives the same whether alone, in a batch,
        # or resumed from a checkpoint
        h.clearSolver()
        if self._basis[b] is not None:
            h.setBasis(self._basis[b])
        j0 = self._j0[b]
        v_obs = np.asarray(obs.vm_pu[b], float)
        if _good(v_obs):
            j0 = float(np.sqrt(np.sum((1.0 - v_obs[self.model.load_bus]) ** 2)))
        elif not np.isfinite(j0):
            j0 = 0.01 * math.sqrt(self.weights.n_load)          # no voltages yet: 1 % RMS
        losses = self._losses_from_voltages(obs, b)
        share_lo = np.where(np.isnan(share), -INF, share)
        share_hi = np.where(np.isnan(share), INF, share)
        x: np.ndarray | None = None
        status = None
        for k in range(cfg.passes):
            if k > 0 and cfg.loss_correction:
                assert x is not None                          # an optimal pass came before
                losses = self.feeder.losses_at_flows(x[col.p.slice], x[col.q.slice],
                                                     x[col.u.slice])
            lp, lq, dv2 = losses
            fixed_rows = dict(pb=load_p + lp, qb=load_q + lq, drop=dv2, vdev=ub[:, 0],
                              th=t_lo / base)
            br_lo, br_hi = prog.rating_rows(lp, lq)
            r_lo = row.pack(**fixed_rows, share=share_lo, br=br_lo)
            r_hi = row.pack(**fixed_rows, share=share_hi, br=br_hi)
            h.changeRowsBounds(prog.hour_rows.size, prog.hour_rows, r_lo, r_hi)
            cost[col.v.slice] = (self.weights.k_vol / (2.0 * max(j0, cfg.j_vol_floor))
                                 * u_slope).ravel()
            h.changeColsCost(prog.cost_cols.size, prog.cost_cols, cost[col.pg.start:])
            # HiGHS's time limit is on the object's accumulated run time
            h.setOptionValue("time_limit", h.getRunTime() + cfg.time_limit_s)
            h.run()
            status = h.getModelStatus()
            self.stats["solves"] += 1
            self.stats["iterations"] += int(h.getInfo().simplex_iteration_count)
            if status != hs.HighsModelStatus.kOptimal:
                break
            x = np.asarray(h.getSolution().col_value)
            u_load = x[col.u.at(self.model.load_bus)]
            j0 = float(np.sqrt(np.sum((1.0 - np.sqrt(np.maximum(u_load, 0.0))) ** 2)))
        if status != hs.HighsModelStatus.kOptimal:
            self._basis[b] = None
            self.messages.append(f"scenario {b}: LinDistFlow solve ended "
                                 f"{h.modelStatusToString(status)} at hour {obs.t_h:g}; "
                                 "used the nominal setpoints")
            return self._fallback(obs, b)
        self._basis[b] = h.getBasis()
        self._j0[b] = j0
        return self._action(obs, b, x, dispatch, in_service, p_th, losses, ub)

    def _losses_from_voltages(self, obs: Observation, b: int):
        """Series losses of every branch at last hour's AC voltages (zeros without them), p.u."""
        m = self.feeder.child.size
        if not self.config.loss_correction:
            return np.zeros(m), np.zeros(m), np.zeros(m)
        vm, va = np.asarray(obs.vm_pu[b], float), np.asarray(obs.va_rad[b], float)
        if not _good(vm) or not np.all(np.isfinite(va)):
            return np.zeros(m), np.zeros(m), np.zeros(m)
        return self.feeder.losses_at_voltages(vm * np.exp(1j * va))

    def _make_basis(self, col_status, row_status):
        hs = self._hs
        bs = hs.HighsBasis()
        status = hs.HighsBasisStatus
        bs.col_status = [status(int(v)) for v in col_status]
        bs.row_status = [status(int(v)) for v in row_status]
        bs.valid = True
        bs.alien = bs.was_alien = False    # as getBasis gives it: no crash and repair on setBasis
        return bs

    def _action(self, obs, b, x, dispatch, in_service, p_th, losses, ub):
        """The setpoints of a solution, its record in :attr:`last_solution`, and the messages."""
        net, gens, fd, col = self.net, self.net.gens, self.feeder, self.programme.col
        base, n, g = fd.base, net.n_bus, fd.n_gen
        th = self.thermal
        u = x[col.u.slice].copy()
        p_gen = x[col.pg.slice] * base
        xq = x[col.xq.slice].reshape(2, g) * base
        q_gen = x[col.qg.slice] * base + xq[0] - xq[1]
        # within the hour's bounds; a thermal unit the rules fix gets a request they honour
        lo, hi = obs.p_lo_mw[b], obs.p_hi_mw[b]
        p = np.clip(p_gen, lo, hi)
        # a column at its bound in p.u. is the bound in MW, to the bit (no 1e-17 curtailment);
        # where the bounds are that close (night PV: 1e-55 MW) the upper one, all accommodated
        p = np.where(np.abs(p - lo) <= 1e-9 * (1.0 + np.abs(lo)), lo, p)
        p = np.where(np.abs(p - hi) <= 1e-9 * (1.0 + np.abs(hi)), hi, p)
        fixed = th[~dispatch[th]]
        p[fixed] = np.clip(p_th[~dispatch[th]], obs.p_lo_mw[b][fixed], obs.p_hi_mw[b][fixed])
        vbus = np.sqrt(np.maximum(u, 0.0))
        v_lo = np.maximum(gens.vm_min_pu, fd.bus_vm_lo[fd.gen_bus])
        v_hi = np.minimum(gens.vm_max_pu, fd.bus_vm_hi[fd.gen_bus])
        vm = np.clip(np.clip(vbus[fd.gen_bus], v_lo, v_hi), gens.vm_min_pu, gens.vm_max_pu)
        s_lo = x[col.s_lo.slice].copy()
        s_hi = x[col.s_hi.slice].copy()
        e = x[col.e.slice].reshape(-1, 4).copy()
        flow = np.zeros((2, n))
        flow[0, fd.child] = x[col.p.slice] * base
        flow[1, fd.child] = x[col.q.slice] * base
        per_bus = np.zeros((3, n))
        per_bus[:, fd.child] = losses
        per_bus[:2] *= base
        root = fd.child[fd.parent[fd.child] == net.slack]
        slack_p = float(flow[0, root].sum() + obs.p_load_mw[b][net.slack]
                        + fd.p_per_u[net.slack] * base * u[net.slack])
        self.last_solution[b] = {
            "vm_pu": vbus, "u": u, "p_mw": flow[0], "q_mvar": flow[1], "gen_p_mw": p_gen,
            "gen_q_mvar": q_gen, "loss_p_mw": per_bus[0], "loss_q_mvar": per_bus[1],
            "loss_dv2": per_bus[2], "slack_p_mw": slack_p,
            "objective": self._model_objective(obs, b, vbus, p_gen, in_service),
            "s_lo": s_lo, "s_hi": s_hi, "e": e, "q_excess_mvar": xq[0] + xq[1], "x": x}
        self._report_elastic(obs, b, vbus, ub, xq[0] + xq[1], e, flow)
        if "sp" in col:
            self._sp[b] = setpoints(x[col.sp.slice], obs, b, self._storage_names, base)
        return p, vm

    def _report_elastic(self, obs, b, vbus, ub, excess, e, flow) -> None:
        """A message for each class of limits the solution could only meet with its slacks."""
        net, gens, fd = self.net, self.net.gens, self.feeder
        sol = self.last_solution[b]
        if np.any(sol["s_lo"] > TOL_ELASTIC) or np.any(sol["s_hi"] > TOL_ELASTIC):
            v = vbus[fd.child]
            short = np.maximum(np.sqrt(ub[:, 0]) - v, v - np.sqrt(ub[:, -1]))
            k = int(np.argmax(short))
            self.messages.append(
                f"scenario {b}: LinDistFlow cannot meet the load-bus voltage limits at hour "
                f"{obs.t_h:g} (max shortfall {short[k]:.4f} p.u., bus "
                f"{int(net.bus_id[fd.child[k]])}); used the least-violating setpoints")
        if np.any(excess > TOL_ELASTIC * fd.base):
            k = int(np.argmax(excess))
            self.messages.append(
                f"scenario {b}: LinDistFlow cannot keep the units within their reactive limits "
                f"at hour {obs.t_h:g} (max excess {excess[k]:.3f} MVAr, unit "
                f"{gens.name[k]}); used the least-violating setpoints")
        over = np.abs(e[:, 0] - e[:, 1]) + np.abs(e[:, 2] - e[:, 3])   # fraction of rating
        if np.any(over > TOL_ELASTIC):
            k = int(np.argmax(over))
            rated = self.programme.rated
            c = int(fd.child[rated[k]])
            load = np.hypot(flow[0, c], flow[1, c]) / (fd.rate_eq[rated[k]] * fd.base)
            self.messages.append(
                f"scenario {b}: LinDistFlow cannot meet the branch ratings at hour {obs.t_h:g} "
                f"(flow {100 * load:.0f} % of the rating into bus {int(net.bus_id[c])}); used "
                "the least-violating setpoints")

    def _model_objective(self, obs, b, vbus, p_gen, in_service) -> float:
        """The hour's objective, Eq. (optimization_obj), at the model's voltages and outputs."""
        model, th, ren, w = self.model, self.thermal, self.feeder.renewable, self.weights
        j_vol = float(np.sqrt(np.sum((1.0 - vbus[model.load_bus]) ** 2)))
        pa = np.asarray(obs.p_avail_mw[b], float)[ren]
        ratio = np.divide(p_gen[ren], pa, out=np.ones(ren.size), where=pa > 0)
        c_th = metrics.thermal_cost(p_gen[th], model.cost_a, model.cost_b, model.cost_c,
                                    on=in_service[th])
        res, pen = metrics.mismatch_costs(p_gen[ren][None], obs.p_quantiles_mw[b][ren][None],
                                          model.c_reserve, model.c_penalty)
        return float(w.k_vol * j_vol - w.k_rer * ratio.sum()
                     + w.k_gen * (c_th.sum() + res.sum() + pen.sum()))

    def _fallback(self, obs: Observation, b: int) -> tuple[np.ndarray, np.ndarray]:
        """The nominal controller's setpoints for scenario b."""
        rows: dict[str, Any] = {f: (v[b:b + 1] if isinstance(v, np.ndarray) and v.ndim else v)
                                for f, v in vars(obs).items()}
        one = Observation(**rows)
        act = self._nominal.act(one)
        return act.p_mw[0], act.vm_pu[0]


def _good(vm: np.ndarray) -> bool:
    """Voltages of a solved power flow (not the flat start, not a diverged iterate)."""
    return bool(np.all(np.isfinite(vm)) and np.all((vm > 0.5) & (vm < 1.5))
                and np.any(np.abs(vm - 1.0) > 1e-12))
