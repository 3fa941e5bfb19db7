"""The ``lqp`` controller's options and constants, and the one place HiGHS is imported.

:class:`LQPConfig` is the controller's parameters, checked and frozen (the
controller's docstring says what each does and why its default is what it
is; ``docs/lqp.md`` has the measurements).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from dataclasses import dataclass

import numpy as np

from twin.control import ControllerUnavailable

INF = math.inf
TOL_ELASTIC = 1e-7
"""An elastic slack above this (p.u. of U, or fraction of a rating) is reported."""
V_BREAKS = (0.002, 0.005, 0.01, 0.02, 0.035)
"""Voltage deviations (p.u.) at which the J_vol surrogate's pieces break, each side of 1."""
THERMAL_PIECES = 4
"""Pieces of each dispatchable thermal unit's fuel cost over its hour's window."""
P_TINY = 1e-6
"""Available power (p.u.) below which a renewable unit is not a decision (fixed at it)."""
VOLTAGE_WEIGHT = 100.0
"""A load-bus voltage beyond its limits costs this many times ``elastic_penalty`` per unit.

The reward counts violated classes, not amounts, and the programme cannot count; what it can
do is give up the other limits first. Where no setpoint meets every limit (heavy load, lost
units) the units' reactive limits and the ratings give way before the voltages: a day of
the 118-bus system at 4 x load breaks the voltage limits in no hour, where equal weights
broke them in 18 (one penalty an hour less, and the voltages are what this controller is
for)."""


def import_highspy():
    """highspy, or ControllerUnavailable saying how to install it."""
    try:
        import highspy
    except ImportError:
        raise ControllerUnavailable("controller 'lqp' needs the HiGHS solver: pip install "
                                    "highspy") from None
    return highspy


@contextlib.contextmanager
def quiet_stdout():
    """Silence the C-level stdout: HiGHS prints a banner when its first instance is made,
    before any option can turn output off, into the tables a user pipes from a run."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):     # a captured stream: nothing to silence
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


def _number(x) -> bool:
    return (isinstance(x, (int, float, np.integer, np.floating))
            and not isinstance(x, (bool, np.bool_)) and math.isfinite(x))


def _whole(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


@dataclass(frozen=True)
class LQPConfig:
    """The ``lqp`` controller's parameters; a bad value raises ``ValueError`` naming it."""

    reserve_margin: float = 0.1
    """Thermal commitment reserve (:func:`twin.controllers.nominal.commitment`)."""
    loss_correction: bool = True
    """Hold the branch losses at last hour's (then the previous pass's) values."""
    passes: int = 3
    """Solves per hour and scenario (majorize-minimize steps of the J_vol surrogate)."""
    branch_sides: int = 12
    """Sides of the inner polygon of each branch-rating circle (a multiple of 4)."""
    capability_sides: int = 16
    """Sides of the inner polygon of each inverter capability circle (a multiple of 4)."""
    elastic_penalty: float = 1e4
    """Cost of one unit of an elastic slack (a voltage slack costs VOLTAGE_WEIGHT times more)."""
    voltage_margin_pu: float = 0.001
    """Tightening of every voltage limit, p.u."""
    q_margin: float = 0.01
    """Tightening of every unit's reactive limits, fraction of its range."""
    rating_margin: float = 0.01
    """Tightening of every branch rating, fraction of it."""
    j_vol_floor: float = 1e-3
    """Smallest J0 of the J_vol surrogate, p.u."""
    n_quantiles: int = 32
    """Forecast points the programme is built for."""
    time_limit_s: float = 1.0
    """HiGHS time limit per solve, s."""
    storage_value: float = 0.05
    """Value of a MWh of stored energy, $/MWh (``storage: optimise``,
    :mod:`twin.controllers.lqp.storage`)."""

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"lqp: {name} must be {what}, got {getattr(self, name)!r}")

        need(_number(self.reserve_margin) and self.reserve_margin >= 0, "reserve_margin",
             "a number >= 0")
        need(isinstance(self.loss_correction, (bool, np.bool_)), "loss_correction",
             "True or False")
        need(_whole(self.passes) and 1 <= self.passes <= 10, "passes", "an integer in 1..10")
        for name in ("branch_sides", "capability_sides"):
            k = getattr(self, name)
            need(_whole(k) and k >= 4 and k % 4 == 0, name, "a multiple of 4 (>= 4)")
        need(_number(self.elastic_penalty) and self.elastic_penalty > 0, "elastic_penalty",
             "a number > 0")
        need(_number(self.voltage_margin_pu) and 0 <= self.voltage_margin_pu < 0.05,
             "voltage_margin_pu", "a number in [0, 0.05)")
        need(_number(self.q_margin) and 0 <= self.q_margin < 0.5, "q_margin",
             "a number in [0, 0.5)")
        need(_number(self.rating_margin) and 0 <= self.rating_margin < 0.5, "rating_margin",
             "a number in [0, 0.5)")
        need(_number(self.j_vol_floor) and self.j_vol_floor > 0, "j_vol_floor",
             "a number > 0")
        need(_whole(self.n_quantiles) and self.n_quantiles >= 1, "n_quantiles",
             "an integer >= 1")
        need(_number(self.time_limit_s) and self.time_limit_s > 0, "time_limit_s",
             "a number > 0")
        need(_number(self.storage_value), "storage_value", "a finite number")
        for name, kind in (("reserve_margin", float), ("loss_correction", bool),
                           ("passes", int), ("branch_sides", int), ("capability_sides", int),
                           ("elastic_penalty", float), ("voltage_margin_pu", float),
                           ("q_margin", float), ("rating_margin", float),
                           ("j_vol_floor", float), ("n_quantiles", int),
                           ("time_limit_s", float), ("storage_value", float)):
            object.__setattr__(self, name, kind(getattr(self, name)))
