"""The hour's metrics as a component: reward, objective terms, violations, energy.

It reads the solved grid, the renewables' availability and forecast
distributions, and the thermal units' output, and computes with
:func:`twin.metrics.hourly_metrics` (paper Eq. reward_func and its penalty
paragraph). The four penalised constraint classes are ``load_voltage``
(Eq. cons_load_voltage), ``gen_q`` (Eqs. cons_gen_reactive_power_*),
``branch_rating`` (Eq. cons_branch_flow) and ``power_balance`` (a power flow
that did not converge, Eqs. cons_active/reactive_power_balance).

An hour whose power flow did not converge has no operating point: it scores
the power-balance penalty, its renewable and cost terms (which do not depend
on the power flow), no voltage term (r_vol = 0) and no other violation; its
``j_vol``, ``vm_min_pu`` and ``vm_max_pu`` are NaN (the buses table keeps the
last iterate, for diagnosis), and alpha_vol leaves the hour out.
Load buses are all buses but the slack (the feeder's load nodes, N_L).
"""

from __future__ import annotations

import numpy as np

from twin import metrics
from twin.arrays import columns, row_sum
from twin.components.base import Component, Port
from twin.grid import Network

OUTPUTS = ("reward", "r_vol", "r_rer", "r_gen", "penalty", "n_violated", "j_vol", "j_rer",
           "j_gen", "objective", "load_voltage", "gen_q", "branch_rating", "power_balance",
           "n_vm_violations", "n_gen_q_violations", "n_branch_overloads", "p_load_mw",
           "p_renewable_avail_mw", "p_renewable_mw", "p_curtailed_mw", "p_thermal_mw",
           "p_slack_mw", "p_loss_mw", "balance_error_mw", "thermal_cost", "renewable_cost",
           "vm_min_pu", "vm_max_pu")


class HourlyMetrics(Component):
    """Per-hour reward and diagnostics of every scenario (each output is (B,))."""

    ports = (
        Port("vm_pu", "p.u.", "input", ("bus",)), Port("converged", "1", "input"),
        Port("vm_violation", "1", "input", ("bus",)),
        Port("gen_q_violation", "1", "input", ("gen",)),
        Port("branch_overload", "1", "input", ("branch",)),
        Port("gen_p_mw", "MW", "input", ("gen",), "actual output of every unit"),
        Port("p_avail_mw", "MW", "input", ("gen",), "available power of every unit"),
        Port("wind_p_quantiles_mw", "MW", "input", ("wind", "quantile")),
        Port("solar_p_quantiles_mw", "MW", "input", ("pv", "quantile")),
        Port("thermal_cost_per_h", "$/h", "input", ("thermal",), "Eq. thermal_gen_cost"),
        Port("p_load_mw", "MW", "input", ("bus",)), Port("p_loss_mw", "MW", "input"),
        Port("slack_p_mw", "MW", "input"), Port("balance_error_mw", "MW", "input"),
    ) + tuple(Port(n, "", "output") for n in OUTPUTS)

    def __init__(self, name: str, net: Network, *, w_vol: float = 1.0, w_rer: float = 1.0,
                 w_gen: float = 0.01, penalty: float = -10.0, c_reserve: float = 1.5,
                 c_penalty: float = 3.0) -> None:
        super().__init__(name)
        self.net = net
        kind = np.array(net.gens.kind)
        self.thermal = np.flatnonzero(kind == "thermal")
        self.wind = np.flatnonzero(kind == "wind")
        self.pv = np.flatnonzero(kind == "pv")
        self.renewable = np.concatenate([self.wind, self.pv])
        self.load_bus = np.setdiff1d(np.arange(net.n_bus), [net.slack])
        # the same columns as slices where they are runs (views, not copies, each hour)
        self._cols = {"renewable": columns(self.renewable), "thermal": columns(self.thermal),
                      "load_bus": columns(self.load_bus)}
        self.weights = dict(w_vol=w_vol, w_rer=w_rer, w_gen=w_gen, penalty=penalty)
        self.c_mismatch = (c_reserve, c_penalty)
        # load (or, once per machine, compile) the costs' kernel at build, not in the first hour
        metrics.mismatch_costs(np.zeros((1, 1)), np.zeros((1, 1, 1)))

    @property
    def n_load(self) -> int:
        return int(self.load_bus.size)

    @property
    def n_renewable(self) -> int:
        return int(self.renewable.size)

    def _setup(self) -> None:
        b = self.n_scenarios
        self._out = {k: np.zeros(b) for k in OUTPUTS}

    def _step(self, t_h: float, dt_h: float) -> None:
        self._out = self.grade(self._in)

    def terms(self, ok, p_ren, a_ren, quant, c_th, vm_bad, q_bad, br_bad, vm_load):
        """The hour's reward terms (:func:`twin.metrics.hourly_metrics`, the reward of an
        unconverged hour without its voltage term), its violation classes and the renewables'
        reserve and penalty costs, from the graded arrays: converged ``ok`` (B,); the
        renewables' dispatched and available power and quantile points; the thermal units'
        cost; the load buses', units' and branches' violation flags; the load buses' voltages.
        ``quant`` (B, N_R, Q), or a tuple of its parts along the units (wind's, then PV's:
        the costs of each part's rows are those of the whole). What :meth:`grade` and the
        metaheuristics' screen (``controllers/screen.py``) share."""
        if isinstance(quant, tuple):            # the rows of each part: the same numbers
            parts = []
            at = 0
            for q in quant:
                parts.append(metrics.mismatch_costs(p_ren[:, at:at + q.shape[1]], q,
                                                    *self.c_mismatch))
                at += q.shape[1]
            reserve = np.concatenate([r for r, _ in parts], axis=1)
            pen = np.concatenate([c for _, c in parts], axis=1)
        else:
            reserve, pen = metrics.mismatch_costs(p_ren, quant, *self.c_mismatch)
        any_row = np.logical_or.reduce
        violations = {"load_voltage": ok & any_row(vm_bad, axis=1),
                      "gen_q": ok & any_row(q_bad, axis=1),
                      "branch_rating": ok & any_row(br_bad, axis=1), "power_balance": ~ok}
        m = metrics.hourly_metrics(vm_load_pu=vm_load, p_act_ren_mw=np.minimum(p_ren, a_ren),
                                   p_avail_ren_mw=a_ren, thermal_cost=c_th,
                                   ren_cost=reserve + pen, violations=violations,
                                   **self.weights)
        m["reward"] = np.where(ok, m["reward"], m["reward"] - m["r_vol"])
        return m, violations, reserve, pen

    def grade(self, inp) -> dict[str, np.ndarray]:
        """The outputs for inputs ``inp`` (a mapping of this component's input ports).

        The step's whole computation, also called by :class:`twin.hour.HourModel`
        to score candidate setpoints with exactly the reward the run records.
        """
        ok = np.asarray(inp["converged"], dtype=bool)
        cols = self._cols
        gen_p = inp["gen_p_mw"]
        p_ren = gen_p[:, cols["renewable"]]
        a_ren = inp["p_avail_mw"][:, cols["renewable"]]
        c_th = inp["thermal_cost_per_h"]
        quant = (inp["wind_p_quantiles_mw"], inp["solar_p_quantiles_mw"])   # renewable's order
        vm_bad = np.asarray(inp["vm_violation"], bool)[:, cols["load_bus"]]
        q_bad = np.asarray(inp["gen_q_violation"], bool)
        br_bad = np.asarray(inp["branch_overload"], bool)
        vm_load = inp["vm_pu"][:, cols["load_bus"]]
        m, violations, reserve, pen = self.terms(ok, p_ren, a_ren, quant, c_th, vm_bad, q_bad,
                                                 br_bad, vm_load)
        m["r_vol"] = np.where(ok, m["r_vol"], 0.0)
        bad_ok = ok[:, None]
        count = np.add.reduce                   # what .sum runs: int64 counts of bools
        return {
            "reward": m["reward"], "r_vol": m["r_vol"], "r_rer": m["r_rer"], "r_gen": m["r_gen"],
            "penalty": m["penalty"], "n_violated": m["n_violated"],
            "j_vol": np.where(ok, m["j_vol"], np.nan),
            "j_rer": m["j_rer"], "j_gen": m["j_gen"], "objective": m["objective"],
            **violations,
            "n_vm_violations": count(vm_bad & bad_ok, axis=1),
            "n_gen_q_violations": count(q_bad & bad_ok, axis=1),
            "n_branch_overloads": count(br_bad & bad_ok, axis=1),
            "p_load_mw": row_sum(inp["p_load_mw"]),
            "p_renewable_avail_mw": row_sum(a_ren),
            "p_renewable_mw": row_sum(p_ren),
            "p_curtailed_mw": row_sum(np.maximum(a_ren - p_ren, 0.0)),
            "p_thermal_mw": row_sum(gen_p[:, cols["thermal"]]),
            "p_slack_mw": np.asarray(inp["slack_p_mw"], float),
            "p_loss_mw": np.asarray(inp["p_loss_mw"], float),
            "balance_error_mw": np.asarray(inp["balance_error_mw"], float),
            "thermal_cost": row_sum(c_th),
            "renewable_cost": row_sum(reserve + pen),
            "vm_min_pu": np.where(ok, np.minimum.reduce(vm_load, axis=1), np.nan),
            "vm_max_pu": np.where(ok, np.maximum.reduce(vm_load, axis=1), np.nan),
        }
