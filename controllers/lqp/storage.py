"""``storage: optimise``: the plant's storage devices as columns of the hour's programme.

Each storage device (one that shows a window ``p_lo_mw``..``p_hi_mw`` and where it injects,
``at_bus``: a battery) is a column ``sp`` of :class:`twin.controllers.lqp.programme.Programme`,
its injection (+ discharging) in its bus's balance as a unit's output is, bounded by the
window the device shows for the hour: its limits and its state of charge are the device's,
the programme only chooses inside them.

A programme of one hour sees nothing of the hours after, and the feeder's import costs nothing
in Eq. (optimization_obj): the stored energy's only worth to it is what a discharge does for the
voltages (and a charge for the renewables' accommodation) this hour. The stored energy is
therefore given a value, ``storage_value`` $/MWh, in the objective's fuel-cost currency and
weighted as the fuel costs are (``w_gen / N``): a MW discharged costs it, a MW charged earns it.
Efficiencies and self-discharge are the battery's: its window and its step account for them,
the programme values AC power.

The value decides what the battery is for. A year of ``battery_33`` (2 MWh, 0.5 MW at bus 18;
``python -m twin.run``, evaluation 100 x 100 h), against ``storage: rule``: import 5822 MWh,
peak import 2.516 MW, curtailment 12.2 MWh, SCORE 3292.84:

=====  ===========  ========  ===========  =======  ==========================================
value  import, MWh  peak, MW  curtailment  SCORE    the battery
=====  ===========  ========  ===========  =======  ==========================================
0      5884         2.516     3.9 MWh      3293.18  cycles, mean state of charge 0.19
0.05   5881         2.516     5.1 MWh      3293.16  cycles most (345 MWh charged), mean 0.26
0.2    5966         2.865     7.6 MWh      3292.20  kept full (mean 0.89); 9 violation hours
=====  ===========  ========  ===========  =======  ==========================================

The default is 0.05: a value (the stored energy is not free to spend) at which the battery
still cycles, and SCORE is that of no value within its score_std (0.38). From about
0.2 charging from the free import pays in every hour: the battery fills and stays full, and
the programme charges up to the feeder's limits, where its model error left gen_q and branch
rating violations in 9 hours of the year. The fuel cost's 1.75 fills it in the first
hours and holds it full (the first 200 hours: state of charge 0.74..0.9).
"""

from __future__ import annotations

import numpy as np

from twin.control import Observation

STORAGE_MODES = {False: None, True: "rule", "rule": "rule", "optimise": "optimise"}
"""``storage``: off (the devices follow their own rule), ``rule`` (or True: storage first,
:func:`twin.nominal.storage_first`), ``optimise`` (columns of the programme)."""


def storage_mode(value) -> str | None:
    """The mode a ``storage`` parameter names; a ValueError names the accepted ones."""
    if isinstance(value, (bool, np.bool_)) or value in ("rule", "optimise"):
        return STORAGE_MODES[bool(value) if isinstance(value, (bool, np.bool_)) else value]
    raise ValueError(f"lqp: storage must be false, true, 'rule' or 'optimise', got {value!r}")


def storage_devices(obs: Observation, slack: int) -> tuple[list[str], np.ndarray]:
    """The observation's storage devices (those that show ``p_lo_mw``, ``p_hi_mw`` and
    ``at_bus``), in the plant's order, and the bus each injects at (the first row's); one at
    the ``slack`` bus has no balance row in the programme, it is left to its own rule."""
    names = [n for n, seen in obs.devices.items()
             if {"p_lo_mw", "p_hi_mw", "at_bus"} <= set(seen)]
    buses = [int(np.argmax(np.asarray(obs.devices[n]["at_bus"])[0])) for n in names]
    keep = [k for k, bus in enumerate(buses) if bus != slack]
    return [names[k] for k in keep], np.array([buses[k] for k in keep], dtype=np.int64)


def window(obs: Observation, b: int, names: list[str], base: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """Scenario ``b``'s bounds of the ``sp`` columns, p.u.: each device's window."""
    lo = np.array([float(obs.devices[n]["p_lo_mw"][b]) for n in names])
    hi = np.array([float(obs.devices[n]["p_hi_mw"][b]) for n in names])
    return lo / base, hi / base


def setpoints(sp_pu: np.ndarray, obs: Observation, b: int, names: list[str], base: float
              ) -> np.ndarray:
    """The devices' setpoints (MW) of a solution's ``sp`` columns: inside each window, and a
    column at its bound in p.u. the bound in MW, to the bit (as the units' are)."""
    lo, hi = (w * base for w in window(obs, b, names, base))
    p = np.clip(np.asarray(sp_pu, float) * base, lo, hi)
    p = np.where(np.abs(p - lo) <= 1e-9 * (1.0 + np.abs(lo)), lo, p)
    return np.where(np.abs(p - hi) <= 1e-9 * (1.0 + np.abs(hi)), hi, p)
