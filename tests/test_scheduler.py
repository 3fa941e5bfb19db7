"""The scheduler's hour on toy components: same-hour and delayed feeds, summed inputs, and the
names of external inputs checked when it is built."""

import numpy as np
import pytest

from twin.components.base import Component, Port
from twin.scheduler import Connection, Scheduler, SchedulerError


class Counter(Component):
    """Counts its steps; changes its output dict in place (allowed: the scheduler copies it)."""

    ports = (Port("n", "1", "output"),)

    def _setup(self) -> None:
        self._out = {"n": np.zeros(self.n_scenarios)}

    def _step(self, t_h: float, dt_h: float) -> None:
        self._out["n"] = self._out["n"] + 1.0

    def _get_state(self) -> dict:
        return {"n": self._out["n"]}

    def _set_state(self, state) -> None:
        self._out["n"] = np.array(state["n"])


class Reader(Component):
    """Publishes what it was given: this hour's count, last hour's, and a sum of two."""

    ports = (Port("now", "1", "input"), Port("before", "1", "input"),
             Port("total", "1", "input", summed=True), Port("scale", "1", "input"),
             Port("seen", "1", "output", ("k",)))

    def _setup(self) -> None:
        self._out = {"seen": np.zeros((self.n_scenarios, 4))}

    def _step(self, t_h: float, dt_h: float) -> None:
        i = self._in
        self._out = {"seen": np.stack([i["now"], i["before"], i["total"], i["scale"][:, 0]],
                                         axis=1)}


def _scheduler(external=None):
    cons = [Connection("a", "n", "r", "now"), Connection("a", "n", "r", "before", delayed=True),
            Connection("a", "n", "r", "total"), Connection("b", "n", "r", "total")]
    return Scheduler([Counter("a"), Counter("b"), Reader("r")], cons,
                     external=external if external is not None else {"r": {"scale": [2.0]}})


def test_an_hour_feeds_this_hours_and_last_hours_values():
    s = _scheduler()
    s.setup([0, 0], [1, 2])
    seen = []
    s.run(3, [lambda t, out: seen.append(out["r"]["seen"].copy())])
    for t, got in enumerate(seen):
        n = t + 1.0
        np.testing.assert_array_equal(got, [[n, n - 1, 2 * n, 2.0]] * 2)


def test_a_resumed_run_continues_the_delayed_feeds():
    whole = _scheduler()
    whole.setup([0], [1])
    whole.run(5)
    split = _scheduler()
    split.setup([0], [1])
    split.run(2)
    state = split.get_state()
    again = _scheduler()
    again.setup([0], [1])
    again.set_state(state)
    again.run(3)
    np.testing.assert_array_equal(again._outputs["r"]["seen"], whole._outputs["r"]["seen"])


def test_an_external_input_the_component_lacks_is_refused_when_built():
    with pytest.raises(SchedulerError, match=r"external input r\.scal: 'r' has no input 'scal' "
                                             r"\(inputs: before, now, scale, total\)"):
        _scheduler({"r": {"scal": [2.0]}})
    # one for a component the plant does not have is no input of it: left alone, as before
    _scheduler({"r": {"scale": [2.0]}, "thermal": {"available": [True]}})


def test_hour_of_year_is_the_plain_formula_read_only():
    """Component.hour_of_year (a day's table, rows handed out): ``(start_h + t) % 8760`` for
    any hour, across day and year ends, backwards, and after the start hours change; rows
    are read-only (no caller can change another hour's)."""
    c = Component("probe")
    for start in ([0], [8759], [5, 8000, 8759, 17], list(range(0, 8760, 97))):
        c.start_h = np.array(start, np.int64)
        for t in [*range(0, 60), 8750, 8759, 8760, 8761, 20000, 123456, 3.0, 47.5, 10, 0]:
            got = c.hour_of_year(t)
            want = (c.start_h + int(t)) % 8760
            assert got.dtype == np.int64 and np.array_equal(got, want), (start, t)
            assert not got.flags.writeable
