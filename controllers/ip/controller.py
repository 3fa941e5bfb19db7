"""The ``ip`` controller: each hour, the AC optimal power flow of every scenario, solved by IPOPT.

Each hour and scenario it commits the thermal units by the rule every built-in
controller uses (:func:`twin.controllers.nominal.commitment`), solves the hour's
term of Eq. (optimization_obj) subject to Eqs. (cons_active_power_balance) to
(cons_branch_flow) as one smooth nonlinear program
(:class:`twin.controllers.ip.problem.HourNLP`), and returns each unit's solved
``p`` and the solved voltage at its bus as its ``v`` setpoint (Eq. action).
Where IPOPT fails or the hour has no feasible point it never raises: it scores
the candidates (IPOPT's last iterate, the previous action, the nominal action,
then elastic problems softening the fewest limit classes) with the twin's own
hour and returns the best, saying so in :attr:`messages`. ``docs/ip.md`` has
the formulation, the starting points and the fallback, with their measurements.
"""

from __future__ import annotations

import math
import time
from typing import Any, Mapping

import numpy as np

from twin.controllers.ip.config import (ACCEPTABLE, ELASTIC_VARIANTS, NO_ROOM, SOFT_CLASSES,
                                   SUCCESS, IPConfig, import_cyipopt)
from twin.controllers.ip.problem import HourNLP
from twin.controllers.nominal import NominalController, commitment, residual_load
from twin.control import Action, Controller, Observation
from twin.grid import Network


class InteriorPointController(Controller):
    """Hourly AC optimal power flow with IPOPT (see the module docstring and ``docs/ip.md``).

    Parameters
    ----------
    net : Network
        The network controlled.
    hessian : {"exact", "limited-memory"}
        Exact second derivatives (default) or IPOPT's quasi-Newton approximation.
    tol : float
        IPOPT's convergence tolerance (``tol``), default 1e-6.
    max_iter : int
        IPOPT iterations per solve at most, default 100.
    reserve_margin : float
        Commitment reserve over the residual load (:func:`twin.controllers.nominal.commitment`).
    print_level : int
        IPOPT's output level, 0 (silent) to 12.
    linear_solver : str
        IPOPT's linear solver, default ``mumps``.
    mu_strategy : {"adaptive", "monotone"}
        IPOPT's barrier parameter update.
    warm_start : {"observation", "primal", "primal-dual"}
        Where each hour starts: the observation (last hour's voltages as the twin
        solved them, renewables at their available power, thermal units at last
        hour's output; the default, measured the fastest and the most robust), the
        scenario's previous solution, or that and its multipliers
        (``warm_start_init_point``). The previous solution is kept either way.
    elastic_penalty : float
        Weight of the softened limits of the fallback problem.
    """

    alias = "ip"

    def __init__(self, net: Network, *, hessian: str = IPConfig.hessian,
                 tol: float = IPConfig.tol, max_iter: int = IPConfig.max_iter,
                 reserve_margin: float = IPConfig.reserve_margin,
                 print_level: int = IPConfig.print_level,
                 linear_solver: str = IPConfig.linear_solver,
                 mu_strategy: str = IPConfig.mu_strategy,
                 warm_start: str = IPConfig.warm_start,
                 elastic_penalty: float = IPConfig.elastic_penalty,
                 ipopt_options: Mapping[str, Any] | None = None) -> None:
        super().__init__(net)
        self.config = IPConfig(hessian=hessian, tol=tol, max_iter=max_iter,
                               reserve_margin=reserve_margin, print_level=print_level,
                               linear_solver=linear_solver, mu_strategy=mu_strategy,
                               warm_start=warm_start, elastic_penalty=elastic_penalty,
                               ipopt_options=ipopt_options or {})
        self.cyipopt = import_cyipopt()
        self.renewable = np.flatnonzero(self.kind != "thermal")
        self.nominal = NominalController(net, reserve_margin=self.config.reserve_margin)
        self._nlps: dict[tuple[int, bool], HourNLP] = {}
        self._warm: list[dict | None] = [None]
        self._prev: list[dict | None] = [None]
        self.last_solve: list[dict] = []
        """Per scenario, what the last :meth:`act` did: IPOPT status, iterations, objective,
        seconds, and which candidate was used."""

    # -- protocol -------------------------------------------------------------------------
    def reset(self, *, seeds) -> None:
        super().reset(seeds=seeds)
        self._warm = [None] * len(seeds)
        self._prev = [None] * len(seeds)
        self.last_solve = []

    def get_state(self) -> dict:
        def plain(d):
            return None if d is None else {k: np.array(v) for k, v in d.items()}
        return {**super().get_state(), "warm": [plain(w) for w in self._warm],
                "prev": [plain(p) for p in self._prev]}

    def set_state(self, state: Mapping) -> None:
        super().set_state(state)

        def arrays(d):
            return None if d is None else {k: np.array(v, dtype=float) for k, v in d.items()}
        self._warm = [arrays(w) for w in state["warm"]]
        self._prev = [arrays(p) for p in state["prev"]]

    def nlp(self, obs: Observation, scenario: int = 0, *, elastic: bool = False,
            commit: np.ndarray | None = None,
            soft: tuple[str, ...] = SOFT_CLASSES) -> HourNLP:
        """The hour's problem for ``scenario`` (built once per network, loaded with the hour).

        ``commit``: the thermal commitment (default: the controller's rule);
        ``elastic`` and ``soft``: the fallback problem and the limits it softens.
        """
        n_q = int(obs.p_quantiles_mw.shape[-1])
        key = (n_q, elastic)
        prob = self._nlps.get(key)
        if prob is None:
            prob = HourNLP(self.net, self.model, n_q, elastic=elastic,
                           elastic_penalty=self.config.elastic_penalty)
            self._nlps[key] = prob
        if commit is None:
            commit = self._commit(obs)[scenario]
        prob.set_hour(obs, scenario, commit, soft)
        return prob

    def _commit(self, obs: Observation) -> np.ndarray:
        th = self.thermal
        if not th.size:
            return np.zeros((obs.p_hi_mw.shape[0], 0), dtype=bool)
        return commitment(obs, th, residual_load(obs, self.renewable),
                          self.config.reserve_margin)

    def act(self, obs: Observation) -> Action:
        n_b, g = obs.p_hi_mw.shape
        if len(self._warm) != n_b:
            self._warm = [None] * n_b
            self._prev = [None] * n_b
        commit = self._commit(obs)
        p_out = np.zeros((n_b, g))
        v_out = np.ones((n_b, g))
        self.last_solve = []
        nominal: list[Action] = []
        for b in range(n_b):
            p, v, info = self._solve_scenario(obs, b, commit[b], nominal)
            p_out[b], v_out[b] = p, v
            self._prev[b] = {"p": p.copy(), "v": v.copy()}
            self.last_solve.append(info)
        return Action(p_mw=p_out, vm_pu=v_out, commit=commit)

    # -- one scenario -------------------------------------------------------------------
    def _ipopt(self, prob: HourNLP, x0: np.ndarray, duals: tuple | None) -> dict:
        """One IPOPT solve; never raises (an exception inside is a failed solve)."""
        t0 = time.perf_counter()
        prob.iterations = 0
        try:
            h = prob.hour
            nlp = self.cyipopt.Problem(n=prob.n_x, m=prob.n_g, problem_obj=prob, lb=h.lb,
                                       ub=h.ub, cl=h.cl, cu=h.cu)
            for k, val in self.config.ipopt(duals is not None).items():
                nlp.add_option(k, val)
            if duals is not None:
                x, info = nlp.solve(x0, lagrange=duals[0], zl=duals[1], zu=duals[2])
            else:
                x, info = nlp.solve(x0)
            msg = info["status_msg"]
            msg = msg.decode() if isinstance(msg, bytes) else str(msg)
            out: dict[str, Any] = {
                "x": np.asarray(x, float), "status": int(info["status"]), "msg": msg,
                "obj": float(info["obj_val"]), "mult_g": np.asarray(info["mult_g"], float),
                "zl": np.asarray(info["mult_x_L"], float),
                "zu": np.asarray(info["mult_x_U"], float)}
        except Exception as exc:  # a failed solve: the fallback takes over
            out = {"x": np.array(x0, float), "status": -199, "obj": math.nan,
                   "msg": f"{type(exc).__name__}: {exc}"}
        out["iterations"] = prob.iterations
        out["seconds"] = time.perf_counter() - t0
        if not np.all(np.isfinite(out["x"])):
            out["x"] = np.array(x0, float)
        return out

    def _solve_scenario(self, obs: Observation, b: int, commit: np.ndarray,
                        nominal: list[Action]) -> tuple[np.ndarray, np.ndarray, dict]:
        prob = self.nlp(obs, b, commit=commit)
        warm = self._warm[b] if self.config.warm_start != "observation" else None
        if warm is not None and warm["x"].size != prob.n_x:
            warm = None
        x0 = prob.start(obs, b, None if warm is None else warm["x"])
        duals = None
        if warm is not None and self.config.warm_start == "primal-dual":
            duals = prob.duals_in(warm)
        if prob.hour.bounds_ok:
            res = self._ipopt(prob, x0, duals)
        else:
            res = {"x": x0, "status": NO_ROOM, "obj": math.nan, "iterations": 0,
                   "seconds": 0.0, "msg": "no IPOPT solve: the hour's limits leave no room (a "
                   "lower limit above its upper limit)"}
        info = {"status": res["status"], "status_msg": res["msg"],
                "iterations": res["iterations"], "objective": res["obj"],
                "seconds": res["seconds"], "used": "ipopt"}
        p, v = prob.action(res["x"])
        ok = res["status"] == SUCCESS
        if res["status"] == ACCEPTABLE:
            # acceptable tolerances are looser: keep the point only if the twin finds it clean
            ok = int(self.model.evaluate(obs, p[None], v[None], commit,
                                         scenario=b)["n_violated"][0]) == 0
        if ok:
            self._warm[b] = {"x": res["x"], **prob.duals_out(res["mult_g"], res["zl"],
                                                             res["zu"])}
            return p, v, info
        self._warm[b] = None   # the next hour starts from the twin's voltages
        return self._fallback(obs, b, commit, prob, res, (p, v), nominal, info)

    def _fallback(self, obs, b, commit, prob, res, projected, nominal, info):
        """The least-violating of the candidates, scored by the twin's own hour (highest reward).

        Candidates: IPOPT's last iterate projected into its bounds, the previous
        hour's action, the nominal action, then the elastic problems of
        :data:`ELASTIC_VARIANTS` until one's point has no violated class.
        """
        names, cands = ["IPOPT's last iterate"], [projected]
        if self._prev[b] is not None:
            names.append("the previous hour's action")
            cands.append((self._prev[b]["p"], self._prev[b]["v"]))
        if not nominal:
            nominal.append(self.nominal.act(obs))
        names.append("the nominal action")
        cands.append((nominal[0].p_mw[b], nominal[0].vm_pu[b]))
        t0 = time.perf_counter()
        scored = self.model.evaluate(obs, np.array([c[0] for c in cands]),
                                     np.array([c[1] for c in cands]), commit, scenario=b)
        reward = list(scored["reward"])
        n_bad = list(scored["n_violated"])
        info["seconds"] += time.perf_counter() - t0
        voltage_room = bool(np.all(prob.hour.load_lo <= prob.hour.load_hi))
        variants = [(k, soft) for k, group in enumerate(ELASTIC_VARIANTS, start=1)
                    for soft in group]
        for size, soft in variants:
            if min(n_bad) < size:
                break          # softening more classes cannot violate fewer
            if "voltage" not in soft and not voltage_room:
                continue       # some bus's voltage limits leave no room: never hard
            el = self.nlp(obs, b, elastic=True, commit=commit, soft=soft)
            if not el.hour.bounds_ok:
                continue
            res_el = self._ipopt(el, el.start(obs, b, res["x"]), None)
            info["iterations"] += res_el["iterations"]
            info["seconds"] += res_el["seconds"]
            p, v = el.action(res_el["x"])
            t0 = time.perf_counter()
            one = self.model.evaluate(obs, p[None], v[None], commit, scenario=b)
            info["seconds"] += time.perf_counter() - t0
            names.append(f"the elastic solution ({', '.join(soft)} soft; IPOPT status "
                         f"{res_el['status']})")
            cands.append((p, v))
            reward.append(float(one["reward"][0]))
            n_bad.append(int(one["n_violated"][0]))
        score = np.where(np.isfinite(reward), reward, -np.inf)
        k = int(np.argmax(score))
        info["used"] = names[k]
        info["candidates"] = {nm: float(r) for nm, r in zip(names, reward)}
        why = (f"IPOPT status {res['status']} ({res['msg']})" if res["status"] != NO_ROOM
               else res["msg"])
        self.messages.append(
            f"scenario {b}: {why} at hour {obs.t_h:g}; "
            f"used the least-violating of {', '.join(names)}: {names[k]} (reward "
            f"{reward[k]:.4g}, {int(n_bad[k])} violated classes)")
        return np.array(cands[k][0], float), np.array(cands[k][1], float), info
