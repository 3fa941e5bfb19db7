"""A run paused inside each hour, before the controller steps, is the same run."""

import numpy as np
import pytest

from twin.build import build
from twin.scenario import load_scenario
from twin.scheduler import SchedulerError


def _record(store):
    return lambda t, out: store.append((t, {c: {k: np.array(v) for k, v in o.items()}
                                            for c, o in out.items()}))


def test_pausing_before_the_controller_every_hour_changes_nothing():
    sc = load_scenario("scenarios/short_33.yaml")          # a thermal and a wind failure in it
    hours = 40
    straight, paused = [], []
    a = build(sc, seeds=[3, 4], controller="lqp")
    a.setup()
    a.run(hours, [_record(straight)])
    b = build(sc, seeds=[3, 4], controller="lqp")
    b.setup()
    seen_inputs = []
    assert b.run(0, [_record(paused)], pause_before="controller")   # hour 0, before the controller
    assert b.scheduler.paused and b.scheduler.now_h == 0.0
    for t in range(hours):
        stage = b.components["controller"]
        seen_inputs.append(stage.observe(float(t)).p_load_mw.copy())
        assert b.run(1, [_record(paused)], pause_before="controller")
        assert b.scheduler.now_h == t + 1
    assert len(paused) == hours
    for (t1, o1), (t2, o2) in zip(straight, paused):
        assert t1 == t2
        for comp in o1:
            for k in o1[comp]:
                np.testing.assert_array_equal(o1[comp][k], o2[comp][k], err_msg=f"{comp}.{k}")
    # what the paused stage saw before acting is the hour's own load
    for t, p in enumerate(seen_inputs):
        np.testing.assert_array_equal(p, straight[t][1]["load"]["p_load_mw"])
    assert a.scheduler.event_log == b.scheduler.event_log
    with pytest.raises(SchedulerError, match="paused inside hour"):
        b.scheduler.get_state()
    with pytest.raises(SchedulerError, match="no component 'ctrl'"):
        b.run(1, pause_before="ctrl")
