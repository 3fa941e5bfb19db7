"""The ``nominal`` controller: what a grid does with no voltage optimisation at all.

- Wind and PV units inject all their available power (no curtailment).
- Thermal units follow the residual load (load minus available renewable
  power), shared in proportion to their ratings, inside their ramp windows.
  The largest units are kept committed, as many as it takes to cover the
  residual; the others are asked to shut down (the thermal units enforce the
  minimum up and down times and shut down only from their lower limit).
- Every voltage setpoint is 1.0 p.u.
- With ``storage: true``, storage devices (a battery) take the residual first
  (:func:`storage_first`): they charge from a renewable surplus and discharge into the
  residual before the thermal units; otherwise they follow their own rule.

The substation (slack) balances whatever is left, losses included. It is the
baseline every optimizing controller is compared against. It lives in twin, not
in the ``twin.controllers`` package (which re-exports it), because the twin runs it
itself: the learning environment's warm-up hours (:mod:`twin.env`).
"""

from __future__ import annotations

import numpy as np

from twin.arrays import columns, row_sum
from twin.control import Action, Controller, Observation


def residual_load(obs: Observation, renewable: np.ndarray | slice) -> np.ndarray:
    """(B,) load minus the available renewable power."""
    return row_sum(obs.p_load_mw) - row_sum(obs.p_avail_mw[:, renewable])


def commitment(obs: Observation, thermal: np.ndarray | slice, residual_mw: np.ndarray,
               reserve_margin: float = 0.1) -> np.ndarray:
    """(B, N_T) thermal commitment: the largest available units until their ratings cover
    ``residual_mw`` (1 + ``reserve_margin``); the others are asked to shut down.

    The rule every built-in controller uses (they optimise dispatch and voltages
    within it); all thermal units share the paper's cost curve, so the largest
    go first. The thermal units enforce minimum up and down times themselves.
    """
    p_max = np.asarray(obs.p_avail_mw)[:, thermal]        # p_max when up, 0 when failed
    rank = (-p_max).argsort(axis=1, kind="stable")
    rows = np.arange(rank.shape[0])[:, None]               # (what take_along_axis builds)
    cap = p_max[rows, rank]
    covered_before = np.cumsum(cap, axis=1) - cap
    up = np.asarray(obs.gen_available)[:, thermal][rows, rank]
    want_ranked = up & (covered_before < np.asarray(residual_mw)[:, None]
                        * (1.0 + reserve_margin))
    commit = np.empty_like(want_ranked)
    commit[rows, rank] = want_ranked
    return commit


class NominalController(Controller):
    """Renewables at their available power, thermal units on the residual load, all v = 1.0 p.u."""

    alias = "nominal"

    def __init__(self, net, *, vm_pu: float = 1.0, reserve_margin: float = 0.1,
                 storage: bool = False) -> None:
        super().__init__(net)
        if not 0.5 < vm_pu < 1.5:
            raise ValueError(f"nominal: vm_pu must be a p.u. voltage near 1, got {vm_pu}")
        if reserve_margin < 0:
            raise ValueError(f"nominal: reserve_margin must be >= 0, got {reserve_margin}")
        self.vm_pu = float(vm_pu)
        self.reserve_margin = float(reserve_margin)
        self.storage = bool(storage)
        gens = net.gens
        th = self.thermal
        self.p_max_th = gens.p_max_mw[th]
        self.renewable = np.flatnonzero(self.kind != "thermal")
        self._th_cols, self._ren_cols = columns(th), columns(self.renewable)

    def act(self, obs: Observation) -> Action:
        p = np.array(obs.p_hi_mw, dtype=float)            # renewables: all they have
        vm = np.full(p.shape, self.vm_pu)
        if not self.thermal.size:
            return Action(p_mw=p, vm_pu=vm)
        th = self._th_cols
        residual = residual_load(obs, self._ren_cols)
        commit = commitment(obs, th, residual, self.reserve_margin)
        # dispatch: the residual shared in proportion to the ratings of the committed units
        on = np.asarray(obs.thermal_on, bool) & commit
        devices = None
        if self.storage:
            floor = row_sum(np.where(on, obs.p_lo_mw[:, th], 0.0))
            devices, residual = storage_first(obs, residual, floor)
        share = np.where(on, self.p_max_th, 0.0)
        total = row_sum(share)[:, None]
        some = total > 0                        # else no unit is on: nothing to share
        part = np.divide(share, total, out=np.zeros_like(share), where=some)
        target = np.where(some, part * np.maximum(residual, 0.0)[:, None], 0.0)
        # np.clip's numbers, without its wrapper's cost
        p[:, th] = np.minimum(np.maximum(target, obs.p_lo_mw[:, th]), obs.p_hi_mw[:, th])
        return Action(p_mw=p, vm_pu=vm, commit=commit, devices=devices)


def storage_first(obs: Observation, residual_mw: np.ndarray, floor_mw: np.ndarray
                  ) -> tuple[dict, np.ndarray]:
    """Storage devices (those that show a window ``p_lo_mw``..``p_hi_mw``) take the residual
    above the committed thermal units' floor ``floor_mw`` (their lowest output): they charge
    what would be exported (residual below the floor: a renewable surplus or the units'
    minimum output) and discharge into the residual above it, each inside its window, in
    the plant's order. Returns their setpoints (``Action.devices``) and the residual left
    for the thermal units."""
    left = np.array(residual_mw, dtype=float)
    devices = {}
    for name, seen in obs.devices.items():
        if "p_lo_mw" not in seen or "p_hi_mw" not in seen:
            continue
        p = np.clip(left - floor_mw, seen["p_lo_mw"], seen["p_hi_mw"])
        devices[name] = {"p_set_mw": p}
        left = left - p
    return devices, left


def device_injection_mw(obs: Observation, devices: dict) -> np.ndarray:
    """(B, n_bus) the injections ``devices`` (``Action.devices``) ask for, at the buses their
    ``at_bus`` shows: what a controller's model of the hour adds to the load (as a negative)."""
    inj = np.zeros(np.shape(obs.p_load_mw))
    for name, setpoint in devices.items():
        inj = inj + np.asarray(setpoint["p_set_mw"])[:, None] * obs.devices[name]["at_bus"]
    return inj
