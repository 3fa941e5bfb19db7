"""The steps of the simulated hour, each written once: the components step with them, and
:class:`twin.hour.HourModel` scores the optimizers' candidates with them.

In the order of an hour:

1. :func:`bound_setpoints`: the controller stage holds an action inside the hour's bounds;
2. :func:`thermal_request`: what the stage asks the thermal units for; the units' rules are
   :func:`twin.components.thermal.thermal_response`;
3. :func:`dispatch`: every unit's output and service flag as the power flow sees them;
4. :func:`solve_hour`: the batched AC power flow from the hour's start voltages, and
   :func:`next_start`, the one warm-start rule (the start of the next hour);
5. :func:`grid_outputs`: the grid's published results; the metrics component grades
   those named in :data:`GRADED_GRID_PORTS` (:meth:`twin.components.reward.HourlyMetrics.grade`).

A component and the hour model call the same function on the same values, so a candidate
scores what the run then records for it, bit for bit (``tests/test_plant.py``).
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping

import numpy as np

from twin.arrays import columns, shaped
from twin.grid import Network, PowerFlowResult, solve_batch

__all__ = ["POWER_FLOW_DEFAULTS", "GRADED_GRID_PORTS", "GRID_RESULTS", "bound_setpoints",
           "thermal_request", "dispatch", "solve_hour", "next_start", "flat_start",
           "split_start", "join_start", "grid_outputs"]

POWER_FLOW_DEFAULTS: dict[str, Any] = {"method": "auto", "tol_mva": 1e-8, "max_iter": 20,
                       "enforce_q_limits": False}
"""The power flow's options where a scenario gives none (``power_flow:``, Table parameters)."""

GRID_RESULTS = {
    "vm_pu": "vm_pu", "va_rad": "va_rad", "converged": "converged", "n_iter": "n_iter",
    "p_loss_mw": "p_loss_mw", "q_loss_mvar": "q_loss_mvar", "slack_p_mw": "slack_p_mw",
    "slack_q_mvar": "slack_q_mvar", "balance_error_mw": "balance_error_mw",
    "gen_p_mw": "gen_p_mw", "gen_q_mvar": "gen_q_mvar", "gen_q_violation": "gen_q_violation",
    "vm_violation": "vm_violation", "branch_p_mw": "p_from_mw", "branch_q_mvar": "q_from_mvar",
    "branch_loading_percent": "loading_percent", "branch_overload": "branch_overload",
}
"""Each solved output port of the grid and the :class:`~twin.grid.PowerFlowResult` attribute
it publishes."""

GRADED_GRID_PORTS = ("vm_pu", "converged", "vm_violation", "gen_q_violation", "branch_overload",
                     "gen_p_mw", "p_loss_mw", "slack_p_mw", "balance_error_mw")
"""The grid's outputs the metrics component reads (wired by :mod:`twin.build`)."""


def bound_setpoints(net: Network, p_lo_mw, p_hi_mw, p_mw, vm_pu) -> tuple[np.ndarray, np.ndarray]:
    """Setpoints held inside the hour's bounds: p in [p_lo, p_hi], v in each unit's voltage limits."""
    gens = net.gens
    p_c = np.minimum(np.maximum(p_mw, p_lo_mw), p_hi_mw)
    v_c = np.minimum(np.maximum(vm_pu, gens.vm_min_pu), gens.vm_max_pu)
    return p_c, v_c


def thermal_request(p_mw: np.ndarray, commit: np.ndarray, p_max_mw: np.ndarray) -> np.ndarray:
    """(B, N_T) the thermal units' setpoints asked for ``p_mw`` (their columns of the action)
    and ``commit``: a unit asked to shut down is asked for 0 MW (shutting down is asked by
    commit = False, not by a setpoint), every request inside [0, p_max]."""
    return np.clip(np.where(commit, np.asarray(p_mw, float), 0.0), 0.0, p_max_mw)


def dispatch(gen_p_mw, thermal_p_mw, thermal_on, gen_available,
             thermal_index: np.ndarray | slice) -> tuple[np.ndarray, np.ndarray]:
    """Every unit's active output and service flag (B, n_gen) as the power flow takes them.

    ``gen_p_mw`` are the bounded setpoints; the thermal units' columns are replaced by their
    actual output ``thermal_p_mw`` (B, N_T). A unit is in service if it is available (no
    fault) and, for a thermal unit, committed (``thermal_on``). ``thermal_index``: the
    thermal units' positions, or :func:`twin.arrays.columns` of them (a caller that
    dispatches every hour works that out once).
    """
    gen_p = np.array(gen_p_mw, dtype=float)
    on = shaped(gen_available, gen_p.shape, bool).copy()
    cols = thermal_index if isinstance(thermal_index, slice) else columns(thermal_index)
    if gen_p[:, cols].shape[1]:          # (no thermal units: nothing to replace)
        gen_p[:, cols] = thermal_p_mw
        on[:, cols] &= np.asarray(thermal_on, dtype=bool)
    return gen_p, on


def solve_hour(net: Network, *, p_load_mw, q_load_mvar, gen_p_mw, gen_vm_pu, gen_in_service,
               v_start: np.ndarray, options: Mapping) -> PowerFlowResult:
    """The hour's AC power flow of every row from ``v_start`` (B, n_bus) with the scenario's
    ``options`` (method, tol_mva, max_iter, enforce_q_limits)."""
    return solve_batch(net, p_load_mw=p_load_mw, q_load_mvar=q_load_mvar, gen_p_mw=gen_p_mw,
                       gen_vm_pu=gen_vm_pu, gen_in_service=gen_in_service, v_init=v_start,
                       **options)


def flat_start(n_rows: int, net: Network) -> np.ndarray:
    """(B, n_bus) 1 p.u. at angle 0 everywhere: the start of the first hour and the one after an
    hour that did not converge (the solver sets the slack and voltage-holding buses to their
    setpoints either way)."""
    return np.ones((n_rows, net.n_bus), dtype=complex)


def next_start(res: PowerFlowResult, warm: bool = True, converged=None) -> np.ndarray:
    """(B, n_bus) where the next hour's power flow starts: the one warm-start rule.

    Each row's solution where it converged, a flat start where it did not (and everywhere
    if not ``warm``). Why not the last iterate of a failed hour: it is no operating point,
    it may lie near voltage collapse or far off (a diverged sweep), and starting from it can
    carry the failure into the next hour, while a flat start reaches every hour the shipped
    systems can solve. It is also the rule the recorded results were computed with. The
    complex voltages themselves, not magnitudes and angles: rebuilding them from those
    changes the last bits, and with them the power flow's. ``converged``: ``res.converged``
    where the caller has it already (the grid's outputs).
    """
    v = np.asarray(res.v)
    if not warm:
        return np.ones_like(v)
    ok = res.converged if converged is None else converged
    return np.where(np.asarray(ok, bool)[:, None], v, 1.0 + 0j)


def split_start(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A start as two real arrays (the grid publishes ports of real numbers, as an FMU would);
    :func:`join_start` gives back the same complex numbers, bit for bit."""
    v = np.asarray(v, dtype=complex)
    return v.real.copy(), v.imag.copy()


def join_start(re_pu, im_pu) -> np.ndarray:
    """The complex start of :func:`split_start`'s parts (built part by part: no arithmetic
    that could round)."""
    re = np.asarray(re_pu, dtype=float)
    v = np.empty(re.shape, dtype=complex)
    v.real = re
    v.imag = np.asarray(im_pu, dtype=float)
    return v


def grid_outputs(res: PowerFlowResult, names: Iterable[str] = GRID_RESULTS) -> dict:
    """The grid's solved outputs ``names`` (ports of :data:`GRID_RESULTS`) of ``res``, a
    batched result; only those asked for are derived, in one pass
    (:meth:`~twin.grid.PowerFlowResult.derive`: what two share is computed once)."""
    if names is GRID_RESULTS:
        return res.derive(_ALL_ATTRS, _ALL_PORTS)
    ports = tuple(names)
    return res.derive([GRID_RESULTS[n] for n in ports], ports)


_ALL_PORTS = tuple(GRID_RESULTS)
_ALL_ATTRS = tuple(GRID_RESULTS.values())
