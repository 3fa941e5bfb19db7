"""The rewards the DDPG agent learns from: Eq. reward_func, optionally shaped by the hour's
alpha_vol (Eq. SCORE) or with dense hinges in place of its -10 step penalties. Every logged
reward and SCORE stay Eq. reward_func."""

from __future__ import annotations

from typing import Mapping

import numpy as np


def learning_reward(reward, j_vol, n_load: int, vol_shaping: float):
    """The reward the agent learns from: Eq. reward_func less ``vol_shaping`` per percent of the
    hour's alpha_vol, ``100 J_vol / N_L`` (Eq. SCORE's voltage fluctuation rate of one hour).

    Why a shaping term at all: Eq. reward_func's voltage term,
    w_vol sqrt(sum_n exp(-(1 - |V_n|)^2)), is flat where the twin's grids operate. Load
    voltages within about 1e-3 p.u. of 1.0 move it by about 1e-9 per hour, against rewards of
    20-100 per hour and penalties of 10, so a learner is paid nothing for holding voltages
    tight, and ``nominal``'s all-1.0 setpoints are hard to beat on alpha_vol (measured:
    docs/ddpg.md, "Voltage shaping"). The term is J_vol, the quantity alpha_vol averages and Eq. optimization_obj minimises, in the units alpha_vol is reported
    in. Hours whose power flow did not converge (J_vol NaN) are not shaped: they end the
    episode with the reward's own penalty. The environment's reward, the SCORE and every
    logged reward stay Eq. reward_func.
    """
    if not vol_shaping:
        return reward
    alpha = 100.0 * np.nan_to_num(np.asarray(j_vol, dtype=float), nan=0.0) / n_load
    return reward - vol_shaping * alpha


HINGE_LOADING = 0.97
"""The branch-loading hinge starts at this share of the rating."""
HINGE_VM_PU = 0.045
"""The voltage hinge starts at this deviation from 1 p.u. (the band is +-0.05)."""


def hinge_reward(reward: float, info: Mapping[str, float], weight: float) -> float:
    """The reward with the step penalties of the load-voltage and branch-rating classes replaced
    by dense hinges, for learning only: ``weight`` x (max(0, L_max / 100 - 0.97) / 0.03 +
    max(0, dV_max - 0.045) / 0.005), L_max the largest branch loading in percent and dV_max
    the largest load-bus deviation from 1 p.u. of the hour.

    Why: a -10 step says only that a limit was crossed, the same for 0.1 % over as for 20 %,
    and nothing before it is crossed; a hinge that starts inside the limit gives the critic a
    slope towards the margin. Every logged reward and SCORE stay Eq. reward_func.
    """
    if not weight or not np.isfinite(info.get("branch_loading_max_percent", np.nan)):
        return reward
    n = float(info.get("n_violated", 0.0))
    per_class = float(info.get("penalty", 0.0)) / n if n else 0.0      # -10 each (Eq. reward_func)
    steps = per_class * (float(info.get("load_voltage", 0.0)) + float(info.get("branch_rating", 0.0)))
    over_l = max(0.0, info["branch_loading_max_percent"] / 100.0 - HINGE_LOADING) / (1 - HINGE_LOADING)
    over_v = max(0.0, info["vm_dev_max_pu"] - HINGE_VM_PU) / (0.05 - HINGE_VM_PU)
    return reward - steps - weight * (over_l + over_v)
