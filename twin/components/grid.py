"""The grid as a component: the batched AC power flow of the hour's operating point.

Inputs are the hour's loads and the generators' enforced setpoints; outputs
are the solved state and the constraint checks the reward needs (paper Eqs.
cons_load_voltage, cons_gen_reactive_power_*, cons_branch_flow; a power flow
that does not converge is the violation of Eqs. cons_active_power_balance and
cons_reactive_power_balance). Other components' injections (a battery's) come
in per bus through the optional ``bus_p_inj_mw`` / ``bus_q_inj_mvar`` inputs and
count as negative load, so ``balance_error_mw`` closes with them. A diverging
hour is a recorded result (``converged`` False, its last iterate), never an
exception.

Each scenario's power flow starts from its own last converged voltages (a warm
start, part of the saved state), from a flat start after a failure
(:func:`twin.plant.next_start`, the one rule); the start of the coming hour is
published (``v_start_re_pu``, ``v_start_im_pu``), so that the optimizers' hour
model starts its candidates' power flows where the grid will start.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from twin.arrays import columns
from twin.components.base import Component, Port
from twin.grid import Network
from twin.grid.powerflow import prepare_kernels as prepare_solve_kernels
from twin.grid._derived import prepare_kernels as prepare_result_kernels
from twin.plant import (GRID_RESULTS, POWER_FLOW_DEFAULTS, dispatch, flat_start, grid_outputs,
                        next_start, solve_hour, split_start)

_G = ("gen",)
_N = ("bus",)
_L = ("branch",)


class GridPowerFlow(Component):
    """AC power flow of ``net`` each hour, all scenarios in one batched call."""

    ports = (
        Port("p_load_mw", "MW", "input", _N, "active load per bus"),
        Port("q_load_mvar", "MVAr", "input", _N, "reactive load per bus"),
        Port("gen_p_mw", "MW", "input", _G, "active setpoint of every unit (renewables)"),
        Port("gen_vm_pu", "p.u.", "input", _G, "voltage setpoint of every unit"),
        Port("thermal_p_mw", "MW", "input", ("thermal",), "enforced thermal output"),
        Port("thermal_on", "1", "input", ("thermal",), "thermal commitment"),
        Port("gen_available", "1", "input", _G, "False: unit failed (a fault)"),
        Port("bus_p_inj_mw", "MW", "input", _N, "other injections per bus (storage; optional; "
             "several are added)", summed=True),
        Port("bus_q_inj_mvar", "MVAr", "input", _N, "their reactive injections (optional)",
             summed=True),
        Port("vm_pu", "p.u.", "output", _N), Port("va_rad", "rad", "output", _N),
        Port("converged", "1", "output"), Port("n_iter", "1", "output"),
        Port("p_loss_mw", "MW", "output"), Port("q_loss_mvar", "MVAr", "output"),
        Port("slack_p_mw", "MW", "output"), Port("slack_q_mvar", "MVAr", "output"),
        Port("balance_error_mw", "MW", "output", (), "slack + generation - load - losses"),
        Port("gen_p_mw", "MW", "output", _G, "active output of every unit (0 when off)"),
        Port("gen_q_mvar", "MVAr", "output", _G),
        Port("gen_in_service", "1", "output", _G),
        Port("gen_q_violation", "1", "output", _G, "unit beyond its reactive limits"),
        Port("vm_violation", "1", "output", _N, "load bus outside its voltage limits"),
        Port("branch_p_mw", "MW", "output", _L, "active flow at the from end"),
        Port("branch_q_mvar", "MVAr", "output", _L, "reactive flow at the from end"),
        Port("branch_loading_percent", "%", "output", _L),
        Port("branch_overload", "1", "output", _L),
        Port("v_start_re_pu", "p.u.", "output", _N, "real part of the voltage the next hour "
             "starts from"),
        Port("v_start_im_pu", "p.u.", "output", _N, "imaginary part of it"),
    )

    def __init__(self, name: str, net: Network, *, thermal_index: np.ndarray,
                 method: str = POWER_FLOW_DEFAULTS["method"],
                 tol_mva: float = POWER_FLOW_DEFAULTS["tol_mva"],
                 max_iter: int = POWER_FLOW_DEFAULTS["max_iter"],
                 enforce_q_limits: bool = POWER_FLOW_DEFAULTS["enforce_q_limits"],
                 warm_start: bool = True) -> None:
        super().__init__(name)
        self.net = net
        self.thermal_index = np.asarray(thermal_index, dtype=np.int64)
        self._thermal_cols = columns(self.thermal_index)
        self.options = dict(method=method, tol_mva=tol_mva, max_iter=max_iter,
                            enforce_q_limits=enforce_q_limits)
        self.warm_start = warm_start

    def prepare_kernels(self) -> None:
        """Load (or, once per machine, compile) the compiled parts of the grid's outputs
        (:meth:`~twin.grid.PowerFlowResult.derive`) and the check of its inputs before the
        first hour (:func:`twin.kernels.prepare`, at build)."""
        prepare_solve_kernels()
        prepare_result_kernels()

    def _setup(self) -> None:
        self._v = flat_start(self.n_scenarios, self.net)
        self._publish_flat()

    def _publish_flat(self) -> None:
        """Outputs before the first hour: flat voltages, no flows (what an observer sees at t = 0)."""
        b, net = self.n_scenarios, self.net
        zeros = np.zeros(b)
        self._out = {
            "vm_pu": np.abs(self._v), "va_rad": np.angle(self._v),
            "converged": np.ones(b, dtype=bool), "n_iter": np.zeros(b, dtype=np.int64),
            "p_loss_mw": zeros, "q_loss_mvar": zeros, "slack_p_mw": zeros,
            "slack_q_mvar": zeros, "balance_error_mw": zeros,
            "gen_p_mw": np.zeros((b, net.n_gen)), "gen_q_mvar": np.zeros((b, net.n_gen)),
            "gen_in_service": np.ones((b, net.n_gen), dtype=bool),
            "gen_q_violation": np.zeros((b, net.n_gen), dtype=bool),
            "vm_violation": np.zeros((b, net.n_bus), dtype=bool),
            "branch_p_mw": np.zeros((b, net.n_branch)),
            "branch_q_mvar": np.zeros((b, net.n_branch)),
            "branch_loading_percent": np.zeros((b, net.n_branch)),
            "branch_overload": np.zeros((b, net.n_branch), dtype=bool),
            **self._start_ports(),
        }

    def _start_ports(self) -> dict[str, np.ndarray]:
        re, im = split_start(self._v)
        return {"v_start_re_pu": re, "v_start_im_pu": im}

    def _step(self, t_h: float, dt_h: float) -> None:
        inp = self._in
        gen_p, on = dispatch(inp["gen_p_mw"], inp.get("thermal_p_mw"), inp.get("thermal_on"),
                             inp.get("gen_available", True), self._thermal_cols)
        # warm_start False: every hour from a flat start, the same the solver takes without one
        p_load, q_load = inp["p_load_mw"], inp["q_load_mvar"]
        if "bus_p_inj_mw" in inp:            # an injection is a negative load (a component's)
            p_load = p_load - inp["bus_p_inj_mw"]
        if "bus_q_inj_mvar" in inp:
            q_load = q_load - inp["bus_q_inj_mvar"]
        res = solve_hour(self.net, p_load_mw=p_load, q_load_mvar=q_load,
                         gen_p_mw=gen_p, gen_vm_pu=inp["gen_vm_pu"], gen_in_service=on,
                         v_start=self._v, options=self.options)
        out = grid_outputs(res, GRID_RESULTS)       # a new dict each hour: filled in place
        self._v = next_start(res, self.warm_start, out["converged"])
        out["gen_in_service"] = on
        out["v_start_re_pu"], out["v_start_im_pu"] = split_start(self._v)
        self._out = out

    def _get_state(self) -> dict:
        return {"v": self._v.copy()}

    def _set_state(self, state: Mapping) -> None:
        self._v = np.array(state["v"], dtype=complex)
