"""The limits a corrected (or a teacher's) action keeps, with margins, and the parameter checks
of the correction step and the ``qsens`` controller."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.sensitivity.lindistflow import Sensitivities, State


@dataclass(frozen=True)
class Limits:
    """The margins a corrected (or a teacher's) action keeps inside the plant's limits.

    Every margin is a tightening: a solution that meets these sits that far inside
    what the reward penalises (Eq. reward_func), so that an imitation's small
    errors do not cross the limits.
    """

    vm_margin_pu: float = 0.005
    """Load-bus voltages inside [v_min + margin, v_max - margin]."""
    rating_margin: float = 0.03
    """Branch apparent power at most rating x (1 - margin)."""
    q_margin: float = 0.05
    """Each unit's q inside its window shrunk by this share of its width at each end."""
    accept: float = 0.5
    """An action inside the limits by this share of each margin (in [0, 1)) is left as it is."""

    def check(self, where: str = "correct") -> None:
        check_params(where, [("vm_margin_pu", self.vm_margin_pu, 0.0, 0.05),
                             ("rating_margin", self.rating_margin, 0.0, 0.5),
                             ("q_margin", self.q_margin, 0.0, 0.5),
                             ("accept", self.accept, 0.0, 1.0)])



def inside(sens: Sensitivities, st: State, limits: Limits, share: float) -> np.ndarray:
    """(B,) rows whose voltages and flows are inside the limits by ``share`` of the margins."""
    m_v = share * limits.vm_margin_pu
    v_ok = np.all((st.vm_pu >= sens.vm_lo_pu + m_v) & (st.vm_pu <= sens.vm_hi_pu - m_v), axis=1)
    s = np.hypot(st.p_mw, st.q_mvar)
    b_ok = np.all(s <= sens.rate_mva * (1.0 - share * limits.rating_margin), axis=1)
    return st.converged & v_ok & b_ok



def check_params(where: str, rules) -> None:
    """One ``ValueError`` naming every bad parameter: ``rules`` are ``(name, value, lo, hi)``
    for a number in [lo, hi) (``hi=None``: >= lo; ``lo`` as ``(x,)``: > x) or
    ``(name, value, range)`` for an integer in the range."""
    bad = []
    for rule in rules:
        name, value = rule[:2]
        if len(rule) == 3:
            r = rule[2]
            ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)) \
                and value in r
            what = f"an integer in {r.start}..{r.stop - 1}"
        else:
            lo, hi = rule[2:]
            strict = isinstance(lo, tuple)
            lo = lo[0] if strict else lo
            ok = (isinstance(value, (int, float, np.integer, np.floating))
                  and not isinstance(value, (bool, np.bool_)) and bool(np.isfinite(value))
                  and (value > lo if strict else value >= lo) and (hi is None or value < hi))
            what = (f"a number {'>' if strict else '>='} {lo:g}" if hi is None
                    else f"a number in {'(' if strict else '['}{lo:g}, {hi:g})")
        if not ok:
            bad.append(f"{name} must be {what}, got {value!r}")
    if bad:
        raise ValueError(f"{where}: " + "; ".join(bad))
