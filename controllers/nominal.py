"""The ``nominal`` controller: what a grid does with no voltage optimisation at all.

- Wind and PV units inject all their available power (no curtailment).
- Thermal units follow the residual load (load minus available renewable
  power), shared in proportion to their ratings, inside their ramp windows.
  The largest units are kept committed, as many as it takes to cover the
  residual; the others are asked to shut down (the thermal units enforce the
  minimum up and down times and shut down only from their lower limit).
- Every voltage setpoint is 1.0 p.u.

The substation (slack) balances whatever is left, losses included. It is the
baseline every optimizing controller is compared against.
"""

from __future__ import annotations

import numpy as np

from twin.arrays import row_sum
from twin.control import Action, Controller, Observation


class NominalController(Controller):
    """Renewables at their available power, thermal units on the residual load, all v = 1.0 p.u."""

    alias = "nominal"

    def __init__(self, net, *, vm_pu: float = 1.0, reserve_margin: float = 0.1) -> None:
        super().__init__(net)
        if not 0.5 < vm_pu < 1.5:
            raise ValueError(f"nominal: vm_pu must be a p.u. voltage near 1, got {vm_pu}")
        if reserve_margin < 0:
            raise ValueError(f"nominal: reserve_margin must be >= 0, got {reserve_margin}")
        self.vm_pu = float(vm_pu)
        self.reserve_margin = float(reserve_margin)
        gens = net.gens
        th = self.thermal
        self.p_max_th = gens.p_max_mw[th]
        self.renewable = np.flatnonzero(self.kind != "thermal")
        # largest units first (all thermal units share the paper's cost curve)
        self.rank = np.argsort(-self.p_max_th, kind="stable")

    def act(self, obs: Observation) -> Action:
        p = np.array(obs.p_hi_mw, dtype=float)            # renewables: all they have
        vm = np.full(p.shape, self.vm_pu)
        th = self.thermal
        if not th.size:
            return Action(p_mw=p, vm_pu=vm)
        residual = row_sum(obs.p_load_mw) - row_sum(obs.p_avail_mw[:, self.renewable])
        up = obs.gen_available[:, th]
        # commitment: the largest available units until their ratings cover the residual
        cap = np.where(up, self.p_max_th, 0.0)[:, self.rank]
        covered_before = np.cumsum(cap, axis=1) - cap
        want_ranked = up[:, self.rank] & (covered_before < residual[:, None]
                                          * (1.0 + self.reserve_margin))
        commit = np.empty_like(want_ranked)
        commit[:, self.rank] = want_ranked
        # dispatch: the residual shared in proportion to the ratings of the committed units
        on = np.asarray(obs.thermal_on, bool) & commit
        share = np.where(on, self.p_max_th, 0.0)
        total = row_sum(share)
        with np.errstate(invalid="ignore", divide="ignore"):
            target = np.where(total[:, None] > 0,
                              share / total[:, None] * np.maximum(residual, 0.0)[:, None], 0.0)
        p[:, th] = np.clip(target, obs.p_lo_mw[:, th], obs.p_hi_mw[:, th])
        return Action(p_mw=p, vm_pu=vm, commit=commit)
