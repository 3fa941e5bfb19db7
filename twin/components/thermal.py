"""Thermal (thermoelectric) units: output limits, ramp rates, minimum up and down times.

All thermal units of a grid are one :class:`ThermalUnits` component, stepped
hourly and vectorised over (scenario B, unit n). The rules follow Sec. II-C of
the paper: limits Eq. (cons_gen_active_power_thermal), ramp Eq.
(cons_ramp_rate_thermal) at 25 % of rated power per hour by default, shut-down
and start-up only at the lower limit, no restart within 4 h of a shut-down and
no shut-down within 4 h of a start-up. Cost is Eq. (thermal_gen_cost).

:func:`check_schedule` verifies a recorded trajectory against the same rules,
written independently of the stepping code so that each checks the other.
"""

from __future__ import annotations

from typing import Mapping

import numba
import numpy as np

from twin.arrays import shaped
from twin.components.base import Component, Port

AT_MIN_TOL_MW = 1e-9
"""A unit within this of p_min counts as being at its lower limit (may shut down)."""


def _per_unit(value, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    try:
        return np.broadcast_to(arr, (n,)).copy()
    except ValueError:
        raise ValueError(f"{name}: shape {arr.shape} does not fit {n} units") from None


def _hours(value, n: int, name: str) -> np.ndarray:
    arr = _per_unit(value, n, name)
    if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)) or np.any(arr < 1):
        raise ValueError(f"{name}: must be whole hours >= 1, got {arr.tolist()}")
    return arr.astype(np.int64)


def thermal_response(p_request_mw, commit, available, *, on, p_lo_mw, p_hi_mw, p_min_mw,
                     may_shut_down, may_start_up) -> tuple[np.ndarray, np.ndarray]:
    """This hour's output and commitment of units asked for ``p_request_mw`` and ``commit``.

    The one statement of the unit rules, used by :class:`ThermalUnits` to step
    and by controllers to predict what a request will do (with the window
    ``p_lo_mw``/``p_hi_mw`` and the ``can_shut_down``/``can_start_up`` flags the
    component published last hour). An outage (``available`` False) overrides
    the minimum up time; a decommitted unit that may not shut down yet ramps
    toward p_min; a start-up lands on p_min. Returns ``(p_mw, on)``.
    """
    shut = on & ~commit & may_shut_down
    start = ~on & commit & may_start_up & available
    on1 = ((on & ~shut) | start) & available
    # np.clip's numbers (max, then min), without its wrapper's cost on the hour's path
    p1 = np.where(commit, np.minimum(np.maximum(p_request_mw, p_lo_mw), p_hi_mw), p_lo_mw)
    p1 = np.where(start, p_min_mw, p1)
    return np.where(on1, p1, 0.0), on1


class ThermalUnits(Component):
    """All thermal units of a grid; each hour enforces the paper's unit constraints.

    Per hour, from the previous hour's state (``p``, ``on``, ``hours_in_state``):

    * outage (``available`` False): off at 0 MW at once, whatever the min up time;
    * on, commit: ``p = clip(p_request, max(p_min, p - ramp), min(p_max, p + ramp))``;
    * on, decommit: off if at p_min and on for >= min_up_h, else ramp toward p_min;
    * off, commit: on at p_min if off for >= min_down_h and available, else off;
    * otherwise the state is kept; ``hours_in_state`` counts this hour (1 after a change).

    An outage that trips an on unit starts its off spell (down time counts from
    the trip); an outage of a unit already off changes nothing but its
    availability, so its down time keeps counting from its shut-down.

    The outputs ``p_lo_mw``/``p_hi_mw`` give the window of the next hour's output
    if the unit keeps its commitment ([0, 0] for an off unit: starting up is
    signalled by ``can_start_up`` and always lands on p_min); ``can_shut_down``
    and ``can_start_up`` say whether a change of commitment next hour would be
    honoured (``can_start_up``: if the unit is available then; a unit out of
    service past its minimum down time starts up the hour it is repaired).
    """

    ports = (
        Port("p_min_mw", "MW", "parameter", ("unit",), "lower output limit when on"),
        Port("p_max_mw", "MW", "parameter", ("unit",), "rated (upper) output limit"),
        Port("ramp_mw_per_h", "MW/h", "parameter", ("unit",), "ramp up and down limit"),
        Port("min_up_h", "h", "parameter", ("unit",), "hours on before a shut-down"),
        Port("min_down_h", "h", "parameter", ("unit",), "hours off before a start-up"),
        Port("p_request_mw", "MW", "input", ("unit",),
             "controller's setpoint (default: hold the previous output)"),
        Port("commit_request", "1", "input", ("unit",),
             "True = be on (default: keep the current state)"),
        Port("available", "1", "input", ("unit",), "False = forced outage (default True)"),
        Port("p_mw", "MW", "output", ("unit",), "enforced output this hour"),
        Port("on", "1", "output", ("unit",), "unit committed this hour"),
        Port("hours_in_state", "h", "output", ("unit",),
             "hours since the last on/off change, counting this hour"),
        Port("cost_per_h", "$/h", "output", ("unit",), "a p^2 + b p + c when on, else 0"),
        Port("p_lo_mw", "MW", "output", ("unit",), "lowest output next hour if commitment kept"),
        Port("p_hi_mw", "MW", "output", ("unit",), "highest output next hour if commitment kept"),
        Port("can_shut_down", "1", "output", ("unit",), "a decommit next hour goes off"),
        Port("can_start_up", "1", "output", ("unit",),
             "a commit next hour starts up (if available)"),
    )

    def __init__(self, name: str, p_min_mw, p_max_mw, *, ramp_mw_per_h=None,
                 min_up_h=4, min_down_h=4, initial_on=True, initial_p_mw=None,
                 initial_hours_in_state=None, cost_a=0.0175, cost_b=1.75,
                 cost_c=0.0) -> None:
        super().__init__(name)
        p_max = np.asarray(p_max_mw, dtype=float).reshape(-1)
        n = p_max.size
        self.n_unit = n
        self.p_max_mw = p_max
        self.p_min_mw = _per_unit(p_min_mw, n, "p_min_mw")
        if not np.all(np.isfinite(p_max)) or np.any(p_max <= 0):
            raise ValueError(f"p_max_mw: must be finite and > 0, got {p_max.tolist()}")
        if np.any(self.p_min_mw < 0) or np.any(self.p_min_mw > p_max):
            raise ValueError(f"p_min_mw: must satisfy 0 <= p_min_mw <= p_max_mw, got "
                             f"{self.p_min_mw.tolist()} with p_max_mw {p_max.tolist()}")
        ramp = 0.25 * p_max if ramp_mw_per_h is None else _per_unit(ramp_mw_per_h, n,
                                                                    "ramp_mw_per_h")
        if not np.all(np.isfinite(ramp)) or np.any(ramp <= 0):
            raise ValueError(f"ramp_mw_per_h: must be finite and > 0, got {ramp.tolist()}")
        self.ramp_mw_per_h = ramp
        self.min_up_h = _hours(min_up_h, n, "min_up_h")
        self.min_down_h = _hours(min_down_h, n, "min_down_h")
        self.initial_on = np.broadcast_to(np.asarray(initial_on, dtype=bool), (n,)).copy()
        # An off unit starts at 0 MW whatever initial_p_mw says for it.
        p0 = self.p_min_mw if initial_p_mw is None else _per_unit(initial_p_mw, n,
                                                                  "initial_p_mw")
        bad = self.initial_on & ~((p0 >= self.p_min_mw) & (p0 <= p_max))
        if np.any(bad):
            raise ValueError(f"initial_p_mw: on units {np.flatnonzero(bad).tolist()} are "
                             f"outside [p_min_mw, p_max_mw]")
        self.initial_p_mw = np.where(self.initial_on, p0, 0.0)
        h0 = (np.maximum(self.min_up_h, self.min_down_h) if initial_hours_in_state is None
              else initial_hours_in_state)
        self.initial_hours_in_state = _hours(h0, n, "initial_hours_in_state")
        self.cost_a = _per_unit(cost_a, n, "cost_a")
        self.cost_b = _per_unit(cost_b, n, "cost_b")
        self.cost_c = _per_unit(cost_c, n, "cost_c")
        self._window_now = (np.zeros((0, n)), np.zeros((0, n)))
        """The ramp window of the state last published (what the next step starts from)."""

    # -- protocol -------------------------------------------------------------------------
    def _setup(self) -> None:
        shape = (self.n_scenarios, self.n_unit)
        self._p = np.broadcast_to(self.initial_p_mw, shape).copy()
        self._on = np.broadcast_to(self.initial_on, shape).copy()
        self._hours_in_state = np.broadcast_to(self.initial_hours_in_state, shape).copy()
        self._available = np.ones(shape, dtype=bool)
        self._publish()

    def _step(self, t_h: float, dt_h: float) -> None:
        if dt_h != 1.0:
            raise ValueError(f"dt_h must be 1.0 (the unit rules are hourly), got {dt_h!r}")
        shape = (self.n_scenarios, self.n_unit)
        p0, on0, h0 = self._p, self._on, self._hours_in_state
        request = shaped(self._in.get("p_request_mw", p0), shape, float)
        commit = shaped(self._in.get("commit_request", on0), shape, bool)
        available = shaped(self._in.get("available", True), shape, bool)

        # the window and the flags of the state this step starts from: what the last publish
        # computed from it
        lo, hi = self._window_now
        out = self._out
        p1, on1 = thermal_response(request, commit, available, on=on0, p_lo_mw=lo, p_hi_mw=hi,
                                   p_min_mw=self.p_min_mw, may_shut_down=out["can_shut_down"],
                                   may_start_up=out["can_start_up"])
        # the request checked, the hours in state counted and the new state's outputs, in
        # one pass; nothing is kept before the check
        c = np.ascontiguousarray
        finite, h1, *published = _stepped(c(request), c(p1), c(on1), c(on0), c(h0),
                                          self._limits, self._cost)
        if not finite:
            raise ValueError("p_request_mw contains NaN or inf")
        self._p = p1
        self._on = on1
        self._hours_in_state = h1
        self._available = available.copy()
        self._put_out(*published)

    def _get_state(self) -> dict:
        return {"p_mw": self._p.copy(), "on": self._on.copy(),
                "hours_in_state": self._hours_in_state.copy(),
                "available": self._available.copy()}

    def _set_state(self, state: Mapping) -> None:
        self._p = np.array(state["p_mw"], dtype=float)
        self._on = np.array(state["on"], dtype=bool)
        self._hours_in_state = np.array(state["hours_in_state"], dtype=np.int64)
        self._available = np.array(state["available"], dtype=bool)
        self._publish()

    def prepare_kernels(self) -> None:
        """Load (or, once per machine, compile) the publishing pass on arguments of the hours'
        types (:func:`twin.kernels.prepare`, at build)."""
        n = self.p_max_mw.size
        f, b, i = np.zeros((1, n)), np.zeros((1, n), bool), np.zeros((1, n), np.int64)
        _published(f, b, i, self._limits, self._cost)
        _stepped(f, f, b, b, i, self._limits, self._cost)

    # -- helpers --------------------------------------------------------------------------
    def _publish(self) -> None:
        c = np.ascontiguousarray
        self._put_out(*_published(c(self._p), c(self._on), c(self._hours_in_state),
                                  self._limits, self._cost))

    def _put_out(self, lo: np.ndarray, hi: np.ndarray, cost: np.ndarray, p_lo: np.ndarray,
                 p_hi: np.ndarray, can_shut_down: np.ndarray, can_start_up: np.ndarray
                 ) -> None:
        """The outputs of the state ``_p``, ``_on``, ``_hours_in_state`` from what
        :func:`_published` made of it."""
        self._window_now = lo, hi
        self._out = {"p_mw": self._p, "on": self._on, "hours_in_state": self._hours_in_state,
                     "cost_per_h": cost, "p_lo_mw": p_lo, "p_hi_mw": p_hi,
                     "can_shut_down": can_shut_down, "can_start_up": can_start_up}

    @property
    def _limits(self) -> tuple[np.ndarray, ...]:
        """The units' limits as the publishing pass takes them: p_min, p_max, ramp (float),
        min up and down hours (int64)."""
        return (self.p_min_mw, self.p_max_mw, self.ramp_mw_per_h, self.min_up_h,
                self.min_down_h)

    @property
    def _cost(self) -> tuple[np.ndarray, ...]:
        return self.cost_a, self.cost_b, self.cost_c


@numba.njit(cache=True)
def _published(p, on, hours, limits, cost_abc):  # pragma: no cover (compiled)
    """What a state (B, n) publishes, in one pass: the ramp window of an on unit next hour
    (Eq. cons_ramp_rate_thermal: p -+ ramp inside [p_min, p_max]), its cost
    (:func:`twin.metrics.thermal_cost`, 0 when off), the window as published ([0, 0] when
    off) and the flags ``can_shut_down`` (on, within :data:`AT_MIN_TOL_MW` of p_min, min up
    time served) and ``can_start_up`` (off, min down time served). The numbers
    of the numpy expressions those state, element by element."""
    p_min, p_max, ramp, min_up, min_down = limits
    a, b, c = cost_abc
    rows, n = p.shape
    lo, hi, cost = np.empty((rows, n)), np.empty((rows, n)), np.empty((rows, n))
    p_lo, p_hi = np.empty((rows, n)), np.empty((rows, n))
    shut, start = np.empty((rows, n), np.bool_), np.empty((rows, n), np.bool_)
    for i in range(rows):
        for j in range(n):
            x, up, h = p[i, j], on[i, j], hours[i, j]
            down = x - ramp[j]
            low = p_min[j] if p_min[j] > down or down != down else down   # np.maximum
            rise = x + ramp[j]
            high = p_max[j] if p_max[j] < rise or rise != rise else rise  # np.minimum
            lo[i, j], hi[i, j] = low, high
            cost[i, j] = (a[j] * x + b[j]) * x + c[j] if up else 0.0
            p_lo[i, j] = low if up else 0.0
            p_hi[i, j] = high if up else 0.0
            shut[i, j] = up and abs(x - p_min[j]) <= AT_MIN_TOL_MW and h >= min_up[j]
            start[i, j] = not up and h >= min_down[j]
    return lo, hi, cost, p_lo, p_hi, shut, start


@numba.njit(cache=True)
def _stepped(request, p, on, on_before, hours_before, limits, cost_abc):  # pragma: no cover
    """A step's bookkeeping after the unit rules (:func:`thermal_response`) in one pass:
    whether every request is finite (``abs(x) < inf``: a NaN is not), the hours in state
    (1 where the commitment changed, one more than before where it did not: ``np.where(on
    != on_before, 1, hours_before + 1)``) and what the new state ``p``, ``on`` publishes
    (:func:`_published`). Returns ``(finite, hours, *published)``."""
    rows, n = p.shape
    n_bad = 0
    for i in range(rows):
        for j in range(n):
            n_bad += not (abs(request[i, j]) < np.inf)
    hours = np.empty((rows, n), np.int64)
    for i in range(rows):
        for j in range(n):
            hours[i, j] = 1 if on[i, j] != on_before[i, j] else hours_before[i, j] + 1
    lo, hi, cost, p_lo, p_hi, shut, start = _published(p, on, hours, limits, cost_abc)
    return n_bad == 0, hours, lo, hi, cost, p_lo, p_hi, shut, start


def check_schedule(p_mw, on, *, p_min_mw, p_max_mw, ramp_mw_per_h, min_up_h=4,
                   min_down_h=4, initial_on=True, initial_p_mw=None,
                   initial_hours_in_state=None, available=None,
                   tol_mw: float = 1e-6) -> list[str]:
    """Violations of the thermal unit rules in a recorded trajectory, earliest first.

    ``p_mw`` and ``on`` are (T, B, n) (hour, scenario, unit); the initial values
    describe hour -1 with the same defaults as :class:`ThermalUnits`.
    ``available`` (T, B, n), if given, exempts forced outages: a unit that goes
    off in an outage hour need not be at p_min nor have served its min up time;
    being on while unavailable is a violation. An off spell begun by an outage
    still has to last min_down_h. Each violation reads ``"hour t, scenario b,
    unit i: ..."``.
    """
    p = np.asarray(p_mw, dtype=float)
    on = np.asarray(on, dtype=bool)
    if p.ndim != 3 or on.shape != p.shape:
        raise ValueError(f"p_mw {p.shape} and on {on.shape} must both be (T, B, n)")
    T, _, n = p.shape
    pmin = _per_unit(p_min_mw, n, "p_min_mw")
    pmax = _per_unit(p_max_mw, n, "p_max_mw")
    ramp = _per_unit(ramp_mw_per_h, n, "ramp_mw_per_h")
    up, down = _hours(min_up_h, n, "min_up_h"), _hours(min_down_h, n, "min_down_h")
    on_init = np.broadcast_to(np.asarray(initial_on, dtype=bool), (n,))
    p_init = pmin if initial_p_mw is None else _per_unit(initial_p_mw, n, "initial_p_mw")
    p_init = np.where(on_init, p_init, 0.0)
    h_init = _hours(np.maximum(up, down) if initial_hours_in_state is None
                    else initial_hours_in_state, n, "initial_hours_in_state")
    avail = (np.ones_like(on) if available is None
             else np.broadcast_to(np.asarray(available, dtype=bool), p.shape))

    p_prev = np.concatenate([np.broadcast_to(p_init, (1,) + p.shape[1:]), p[:-1]])
    on_prev = np.concatenate([np.broadcast_to(on_init, (1,) + p.shape[1:]), on[:-1]])
    # Hours in state at each hour: this hour minus the start of the current spell,
    # the start being the last change, or hour -h_init for the initial spell.
    t = np.arange(T)[:, None, None]
    changed = on != on_prev
    spell_start = np.maximum.accumulate(np.where(changed, t, -h_init), axis=0)
    hours = t - spell_start + 1
    hours_prev = np.concatenate([np.broadcast_to(h_init, (1,) + p.shape[1:]), hours[:-1]])

    stop = on_prev & ~on
    start = ~on_prev & on
    step = p - p_prev
    rules = [
        (on & ((p < pmin - tol_mw) | (p > pmax + tol_mw)), "on outside [p_min, p_max]"),
        (~on & (np.abs(p) > tol_mw), "off with nonzero output"),
        (on & ~avail, "on during an outage"),
        (on_prev & on & (step > ramp + tol_mw), "ramp up beyond limit"),
        (on_prev & on & (step < -ramp - tol_mw), "ramp down beyond limit"),
        (stop & avail & (np.abs(p_prev - pmin) > tol_mw), "shut down from above p_min"),
        (stop & avail & (hours_prev < up), "shut down before min up time"),
        (start & (np.abs(p - pmin) > tol_mw), "start-up not at p_min"),
        (start & (hours_prev < down), "start-up before min down time"),
    ]
    found = []
    for mask, what in rules:
        for hour, b, i in np.argwhere(mask):
            found.append((hour, b, i, f"hour {hour}, scenario {b}, unit {i}: {what} "
                          f"(p {p[hour, b, i]:g} MW, previous {p_prev[hour, b, i]:g} MW, "
                          f"{hours_prev[hour, b, i]} h in previous state)"))
    found.sort(key=lambda v: v[:3])
    return [v[3] for v in found]
