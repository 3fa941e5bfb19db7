"""The response time of the grid to a fault (paper Sec. IV-B-4, Figs. different-response and specific-response).

The paper counts "how many time steps the DN takes to recover voltage back to its normal
level". twin states the rule exactly:

- The hour's **deviation** is the worst load-bus voltage's distance from 1.0 p.u.:
  ``max(1 - vm_min_pu, vm_max_pu - 1)`` over the load buses (the metrics table's
  ``vm_min_pu``, ``vm_max_pu``). An hour without an operating point (the power flow did not
  converge: NaN) is outside every band.
- The **band** is a deviation of at most ``band_pu``.
- The **response time** is the least k >= 0 such that the hours ``fault_h + k`` to
  ``fault_h + k + hold_h - 1`` are all inside the band: the voltages are back and stay back for
  ``hold_h`` hours. A grid that never leaves the band responds in 0 h.
- Where no such k exists among the hours recorded, the run **never recovered**: the answer is
  None, counted as a share of the draws, never averaged as a number.
"""

from __future__ import annotations

import numpy as np

__all__ = ["deviation_pu", "response_time_h"]


def deviation_pu(vm_min_pu: np.ndarray, vm_max_pu: np.ndarray) -> np.ndarray:
    """The hour's worst load-voltage deviation from 1.0 p.u.; NaN where the hour has no voltages."""
    lo = 1.0 - np.asarray(vm_min_pu, dtype=float)
    hi = np.asarray(vm_max_pu, dtype=float) - 1.0
    return np.maximum(lo, hi)                 # NaN stays NaN: no voltages, outside every band


def response_time_h(dev_pu: np.ndarray, fault_h: int, band_pu: float, hold_h: int) -> int | None:
    """Hours from ``fault_h`` until ``dev_pu`` is inside the band for ``hold_h`` hours in a row.

    ``dev_pu`` is the deviation hour by hour from the start of the run (:func:`deviation_pu`);
    None where it never recovers within the hours given.
    """
    if hold_h < 1:
        raise ValueError(f"hold_h must be >= 1, got {hold_h}")
    if not 0 <= fault_h < len(dev_pu):
        raise ValueError(f"fault_h = {fault_h} is not an hour of the {len(dev_pu)} given")
    inside = np.asarray(dev_pu, dtype=float)[fault_h:] <= band_pu     # NaN: False
    run = 0                                    # hours inside in a row, ending at hour i
    for i, ok in enumerate(inside):
        run = run + 1 if ok else 0
        if run == hold_h:
            return i - hold_h + 1
    return None
