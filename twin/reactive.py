"""Reactive-power actions: each unit's q inside its capability, held as the v setpoint that gives it.

The plant's action is the paper's ``[p, v]`` (Eq. action): every unit holds its
bus voltage and the power flow finds the reactive power that takes. On these
stiff feeders the band of v setpoints that keeps a unit's q inside its limits
is 1e-4 to 5e-3 p.u. wide and moves from hour to hour, so a controller (or a
learner) that chooses v directly breaks q limits at the slightest error. A
controller that chooses q instead picks a point of a range that is fixed and
wide: the thermal unit's box [q_min, q_max], an inverter's circle
|q| <= sqrt(S^2 - p^2).

:func:`v_setpoints` turns chosen q into the plant's action: one batched power
flow with the units injecting that q (PQ) gives the bus voltages they then
hold. As PV setpoints in the run's power flow these voltages reproduce the same
operating point, so each unit puts out the q that was chosen (to the power
flow's tolerance). The plant, its recorded results and every controller that
acts on v stay as they are; only a controller that decides q pays for the one
extra power flow per hour.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from twin.control import Observation
from twin.grid import Network
from twin.grid.powerflow import prepared_rows

if TYPE_CHECKING:
    from twin.hour import HourModel

__all__ = ["q_window", "v_setpoints", "QSetpoints"]


def q_window(net: Network, p_mw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each unit's reactive range (q_min, q_max) in MVAr at active output ``p_mw`` (B, n_gen)."""
    return net.gens.q_limits_mvar(p_mw)


class QSetpoints:
    """The outcome of :func:`v_setpoints`: the v setpoints and the power flow that gave them."""

    def __init__(self, vm_pu, p_mw, q_mvar, in_service, result) -> None:
        self.vm_pu = vm_pu
        """(B, n_gen) voltage setpoints that make each unit put out ``q_mvar``."""
        self.p_mw = p_mw
        """(B, n_gen) the units' actual active output (bounds and thermal rules applied)."""
        self.q_mvar = q_mvar
        """(B, n_gen) the reactive output injected (0 for units out of service)."""
        self.in_service = in_service
        self.result = result
        """The PQ power flow (:class:`twin.grid.PowerFlowResult`): bus voltages, flows, losses."""

    @property
    def converged(self) -> np.ndarray:
        return self.result.converged


def v_setpoints(model: "HourModel", obs: Observation, p_mw: np.ndarray, q_mvar: np.ndarray,
                commit: np.ndarray | None = None, *,
                units: tuple[np.ndarray, np.ndarray] | None = None,
                window: tuple[np.ndarray, np.ndarray] | None = None) -> QSetpoints:
    """The v setpoints (B, n_gen) under which every unit puts out ``q_mvar`` this hour.

    ``p_mw`` are the active requests (held inside the hour's bounds, thermal rules
    applied, as the run does); ``q_mvar`` is held inside each unit's :func:`q_window`
    at the output it then has. Rows whose power flow does not converge get 1.0 p.u.
    (the flat start) at every unit; a unit out of service gets 1.0 too (it holds nothing).
    ``units``: ``model.unit_output(obs, p_mw, commit)`` where the caller has it already;
    ``window``: ``q_window(net, units[0])`` likewise.
    """
    net = model.net
    p, on = model.unit_output(obs, p_mw, commit) if units is None else units
    lo, hi = q_window(net, p) if window is None or units is None else window
    q = np.where(on, np.clip(np.asarray(q_mvar, float), lo, hi), 0.0)
    opts = model.pf_options
    # solve_batch with every unit's q held (voltage_control all False), through the network's
    # rows prepared for it: the same bits, without laying out the network's own arguments again
    flow = prepared_rows(net, p.shape[0], method=opts["method"], tol_mva=opts["tol_mva"],
                         max_iter=opts["max_iter"])
    res = flow.solve_pq(p_load_mw=obs.p_load_mw, q_load_mvar=obs.q_load_mvar, gen_p_mw=p,
                        gen_q_mvar=q, gen_in_service=on, v_init=model.warm_start(obs))
    vm = np.asarray(res.vm_pu)[:, net.gens.bus]
    ok = np.asarray(res.converged, bool)[:, None] & on
    return QSetpoints(np.where(ok, vm, 1.0), p, q, on, res)
