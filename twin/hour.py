"""One hour of the twin for candidate setpoints: what the optimizing controllers search with.

:class:`HourModel` answers "what would this hour score if the units were given
these setpoints?" for a whole population of candidates at once. It runs the
pieces the scheduler steps, in the same order and with the same options:

1. the controller stage's bounds (:func:`twin.control.bound_setpoints`);
2. the thermal unit rules (:func:`twin.components.thermal.thermal_response`),
   from the window and flags the units published last hour;
3. the batched AC power flow with the scenario's ``power_flow`` options,
   warm-started from last hour's voltages;
4. the metrics component's grading (:meth:`twin.components.reward.HourlyMetrics.grade`):
   the reward of Eq. (reward_func) with its -10 penalties and the hour's term
   of Eq. (optimization_obj).

So a candidate scores exactly what the run then records for it (the tests
check this), and no controller carries a second copy of the physics or of the
reward. The model also carries the objective's weights and cost
coefficients, for the controllers that build their own optimization problem
(``ip``, ``lqp``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from twin import metrics
from twin.components.reward import HourlyMetrics
from twin.components.thermal import thermal_response
from twin.control import Observation, bound_setpoints
from twin.grid import Network, solve_batch

if TYPE_CHECKING:
    from twin.scenario import Scenario

__all__ = ["HourModel"]


class HourModel:
    """The hour's physics and reward of ``net`` for candidate setpoints (defaults: Table parameters).

    Attributes the optimizing controllers read: ``w_vol``, ``w_rer``, ``w_gen``,
    ``penalty`` (reward and objective weights), ``c_reserve``, ``c_penalty``
    (renewable mismatch costs), ``cost_a``/``cost_b``/``cost_c`` (thermal
    fuel cost per thermal unit), ``index`` (generator positions by kind),
    ``load_bus`` (the N_L load buses), ``pf_options`` (the power flow's).
    """

    def __init__(self, net: Network, *, w_vol: float = 1.0, w_rer: float = 1.0,
                 w_gen: float = 0.01, penalty: float = -10.0, c_reserve: float = 1.5,
                 c_penalty: float = 3.0, cost_a: float = 0.0175, cost_b: float = 1.75,
                 cost_c: float = 0.0, pf_options: dict | None = None) -> None:
        self.net = net
        self.metrics = HourlyMetrics("metrics", net, w_vol=w_vol, w_rer=w_rer, w_gen=w_gen,
                                     penalty=penalty, c_reserve=c_reserve, c_penalty=c_penalty)
        self.w_vol, self.w_rer, self.w_gen, self.penalty = w_vol, w_rer, w_gen, penalty
        self.c_reserve, self.c_penalty = c_reserve, c_penalty
        kind = np.array(net.gens.kind)
        self.index = {k: np.flatnonzero(kind == k) for k in ("thermal", "wind", "pv")}
        self.index["renewable"] = np.concatenate([self.index["wind"], self.index["pv"]])
        n_t = self.index["thermal"].size
        self.cost_a = np.broadcast_to(np.asarray(cost_a, float), (n_t,)).copy()
        self.cost_b = np.broadcast_to(np.asarray(cost_b, float), (n_t,)).copy()
        self.cost_c = np.broadcast_to(np.asarray(cost_c, float), (n_t,)).copy()
        self.load_bus = self.metrics.load_bus
        self.pf_options = {"method": "auto", "tol_mva": 1e-8, "max_iter": 20,
                           "enforce_q_limits": False, **(pf_options or {})}
        self.n_evaluations = 0
        """Candidates evaluated so far (each is one AC power flow)."""
        self._cache = None

    @classmethod
    def from_scenario(cls, scenario: "Scenario", net: Network) -> "HourModel":
        """The model of ``scenario``'s reward, costs and power-flow options."""
        rw, co, th, pf = scenario.reward, scenario.costs, scenario.thermal, scenario.power_flow
        return cls(net, w_vol=rw.w_vol, w_rer=rw.w_rer, w_gen=rw.w_gen, penalty=rw.penalty,
                   c_reserve=co.reserve, c_penalty=co.penalty, cost_a=th.cost_a,
                   cost_b=th.cost_b, cost_c=th.cost_c,
                   pf_options=dict(method=pf.method, tol_mva=pf.tol_mva, max_iter=pf.max_iter,
                                   enforce_q_limits=pf.enforce_q_limits))

    @property
    def n_load(self) -> int:
        return int(self.load_bus.size)

    def thermal_output(self, obs: Observation, scenario, p_request_mw: np.ndarray,
                       commit: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """What the thermal units do this hour with these requests: ``(p_mw, on)``, each (P, N_T)."""
        th = self.index["thermal"]
        s = np.broadcast_to(np.asarray(scenario), (np.shape(p_request_mw)[0],))
        on = np.asarray(obs.thermal_on, bool)[s]
        commit = on if commit is None else np.broadcast_to(np.asarray(commit, bool), on.shape)
        lo, hi = obs.p_lo_mw[s][:, th], obs.p_hi_mw[s][:, th]
        return thermal_response(np.asarray(p_request_mw, float), commit,
                                obs.gen_available[s][:, th], on=on, p_lo_mw=lo, p_hi_mw=hi,
                                p_min_mw=self.net.gens.p_min_mw[th],
                                may_shut_down=np.asarray(obs.can_shut_down, bool)[s],
                                may_start_up=np.asarray(obs.can_start_up, bool)[s])

    def evaluate(self, obs: Observation, p_mw: np.ndarray, vm_pu: np.ndarray,
                 commit: np.ndarray | None = None, *, scenario: int | np.ndarray = 0,
                 max_iter: int | None = None) -> dict[str, np.ndarray]:
        """Score P candidate setpoints (``p_mw``, ``vm_pu``: (P, n_gen)) of this hour.

        ``scenario`` is the observation row each candidate belongs to (one int
        for all, or (P,)); ``commit`` the thermal commitment request ((N_T,)
        or (P, N_T); None keeps the current one). Returns the metrics
        component's outputs for each candidate ((P,) arrays: ``reward``,
        ``objective``, ``j_vol``, ``n_violated``, the violation classes, ...)
        plus ``converged``, ``vm_pu`` (P, n_bus), ``gen_p_mw`` (the units'
        actual output) and ``gen_q_mvar`` (P, n_gen).

        ``max_iter`` caps the power flow's iterations below the scenario's, for
        screening many candidates: one that converges within it scores what the run
        would record (the iterates are the same); one that needs more counts as not
        converged, a conservative verdict on a point close to voltage collapse.
        """
        net = self.net
        p_mw = np.atleast_2d(np.asarray(p_mw, dtype=float))
        vm_pu = np.atleast_2d(np.asarray(vm_pu, dtype=float))
        n_p = p_mw.shape[0]
        if p_mw.shape != (n_p, net.n_gen) or vm_pu.shape != p_mw.shape:
            raise ValueError(f"candidates: p {p_mw.shape} and v {vm_pu.shape}; expected "
                             f"(P, {net.n_gen}) each")
        if np.ndim(scenario) == 0:
            # one scenario for all: broadcast views of its row, no copies
            b = int(scenario)
            s = np.full(n_p, b)

            def row(a):
                a = np.asarray(a)
                return np.broadcast_to(a[b:b + 1], (n_p,) + a.shape[1:])
        else:
            s = np.asarray(scenario, dtype=np.int64)
            if s.shape != (n_p,):
                raise ValueError(f"scenario: expected one int or {n_p} of them, got {s.shape}")

            def row(a):
                return np.asarray(a)[s]
        p, v = bound_setpoints(net, row(obs.p_lo_mw), row(obs.p_hi_mw), p_mw, vm_pu)
        p, in_service, c_th = self._units(obs, s, p, row(obs.gen_available), commit)
        fixed = self._fixed_rows(obs, scenario if np.ndim(scenario) == 0 else s)
        v0 = fixed["v0"]
        if v0.shape[0] != n_p:
            v0 = np.broadcast_to(v0, (n_p, net.n_bus))
        res = solve_batch(net, p_load_mw=row(obs.p_load_mw), q_load_mvar=row(obs.q_load_mvar),
                          gen_p_mw=p, gen_vm_pu=v, gen_in_service=in_service, v_init=v0,
                          **(self.pf_options if max_iter is None
                             else {**self.pf_options,
                                   "max_iter": min(max_iter, self.pf_options["max_iter"])}))
        self.n_evaluations += n_p
        q_w, q_s = fixed["quant_wind"], fixed["quant_pv"]
        if q_w.shape[0] != n_p:
            q_w = np.broadcast_to(q_w, (n_p,) + q_w.shape[1:])
            q_s = np.broadcast_to(q_s, (n_p,) + q_s.shape[1:])
        graded = self.metrics.grade({
            "vm_pu": res.vm_pu, "converged": res.converged, "vm_violation": res.vm_violation,
            "gen_q_violation": res.gen_q_violation, "branch_overload": res.branch_overload,
            "gen_p_mw": res.gen_p_mw, "p_avail_mw": row(obs.p_avail_mw),
            "wind_p_quantiles_mw": q_w, "solar_p_quantiles_mw": q_s, "thermal_cost_per_h": c_th,
            "p_load_mw": row(obs.p_load_mw), "p_loss_mw": res.p_loss_mw,
            "slack_p_mw": res.slack_p_mw, "balance_error_mw": res.balance_error_mw})
        graded.update(converged=res.converged, vm_pu=res.vm_pu, gen_p_mw=res.gen_p_mw,
                      gen_q_mvar=res.gen_q_mvar)
        return graded

    def unit_output(self, obs: Observation, p_mw: np.ndarray, commit: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """What the units of every observation row put out this hour for requests ``p_mw``
        (B, n_gen): ``(p_mw, in_service)``, the stage's bounds and the thermal rules applied
        exactly as :meth:`evaluate` applies them."""
        rows = np.arange(np.shape(obs.p_lo_mw)[0])
        p, _ = bound_setpoints(self.net, obs.p_lo_mw, obs.p_hi_mw, np.asarray(p_mw, float),
                               np.ones_like(np.asarray(p_mw, float)))
        p, in_service, _ = self._units(obs, rows, p, obs.gen_available, commit)
        return p, in_service

    def warm_start(self, obs: Observation) -> np.ndarray:
        """(B, n_bus) the power flow's start for every observation row (see :meth:`_fixed_rows`)."""
        return self._fixed_rows(obs, np.arange(np.shape(obs.vm_pu)[0]))["v0"]

    def _units(self, obs, s, p, available, commit):
        """Bounded requests ``p`` to output: the thermal rules, in-service flags and fuel cost."""
        th = self.index["thermal"]
        in_service = np.array(available, dtype=bool)
        c_th = np.zeros((p.shape[0], th.size))
        if th.size:
            p_th, on_th = self.thermal_output(obs, s, p[:, th], commit)
            p[:, th] = p_th
            in_service[:, th] &= on_th
            c_th = metrics.thermal_cost(p_th, self.cost_a, self.cost_b, self.cost_c, on=on_th)
        return p, in_service, c_th

    def _fixed_rows(self, obs: Observation, rows) -> dict[str, np.ndarray]:
        """What every candidate of these observation rows shares: the power flow's warm start
        (last hour's voltages; flat where they are not a usable start) and the renewables'
        forecast points. Derived once per observation and scenario: an optimizer asks for
        the same hour a hundred times."""
        key = rows if np.ndim(rows) == 0 else None
        hit = self._cache
        if key is not None and hit is not None and hit[0] is obs and hit[1] == key:
            return hit[2]
        sel = slice(int(rows), int(rows) + 1) if key is not None else np.asarray(rows)
        vm0 = np.asarray(obs.vm_pu)[sel]
        v0 = vm0 * np.exp(1j * np.asarray(obs.va_rad)[sel])
        good = np.all(np.isfinite(v0), axis=1) & np.all((vm0 > 0.5) & (vm0 < 1.5), axis=1)
        quant = np.asarray(obs.p_quantiles_mw)[sel]
        out = {"v0": np.where(good[:, None], v0, 1.0 + 0j),
               "quant_wind": quant[:, self.index["wind"]],
               "quant_pv": quant[:, self.index["pv"]]}
        if key is not None:
            self._cache = (obs, key, out)
        return out
