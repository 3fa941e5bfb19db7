"""The thermal units' published outputs (one compiled pass) against the numpy statement."""

from __future__ import annotations

import numpy as np
import pytest

from twin.components.base import ComponentError
from twin.components.thermal import AT_MIN_TOL_MW, ThermalUnits
from twin.metrics import thermal_cost


def test_published_outputs_equal_numpy_bit_for_bit():
    rng = np.random.default_rng(4)
    n, b = 5, 6
    p_max = rng.uniform(20, 80, n)
    p_min = np.r_[0.0, 0.3 * p_max[1:]]
    u = ThermalUnits("thermal", p_min, p_max, ramp_mw_per_h=rng.uniform(2, 30, n),
                     min_up_h=[1, 2, 3, 4, 5], min_down_h=[5, 4, 3, 2, 1],
                     cost_a=rng.uniform(0.01, 0.03, n), cost_b=1.75, cost_c=rng.uniform(0, 9, n))
    u.setup([0] * b, list(range(b)))
    for _ in range(30):
        on = rng.random((b, n)) < 0.6
        p = np.where(on, rng.uniform(p_min, p_max, (b, n)), 0.0)
        p[0] = np.where(on[0], p_min, 0.0)                  # at the lower limit
        p[1, :2] = p_min[:2] + AT_MIN_TOL_MW                # at the tolerance's edge
        p[2] = np.where(on[2], p_max, 0.0)
        h = rng.integers(1, 8, (b, n))
        u._p, u._on, u._hours_in_state = p, on, h
        u._publish()
        out = u.outputs()
        ramp = u.ramp_mw_per_h
        lo, hi = np.maximum(p_min, p - ramp), np.minimum(p_max, p + ramp)
        want = {"cost_per_h": thermal_cost(p, u.cost_a, u.cost_b, u.cost_c, on=on),
                "p_lo_mw": np.where(on, lo, 0.0), "p_hi_mw": np.where(on, hi, 0.0),
                "can_shut_down": on & (np.abs(p - p_min) <= AT_MIN_TOL_MW) & (h >= u.min_up_h),
                "can_start_up": ~on & (h >= u.min_down_h)}
        for k, w in want.items():
            assert out[k].dtype == w.dtype and out[k].tobytes() == w.tobytes(), k
        assert u._window_now[0].tobytes() == lo.tobytes()
        assert u._window_now[1].tobytes() == hi.tobytes()


def test_a_step_counts_hours_and_publishes_as_numpy_and_refuses_a_bad_request():
    """A step's one pass after the unit rules: the hours in state (np.where(on != before, 1,
    hours + 1)) and the outputs of the new state as _publish gives them, bit for bit, over
    random requests and commitments; a NaN or infinite request is refused with the state
    left as it was."""
    rng = np.random.default_rng(9)
    n, b = 4, 3
    p_max = rng.uniform(20, 80, n)
    u = ThermalUnits("thermal", 0.3 * p_max, p_max, min_up_h=[1, 2, 3, 1],
                     min_down_h=[1, 3, 2, 1])
    u.setup([0] * b, list(range(b)))
    for t in range(40):
        on0, h0 = u._on.copy(), u._hours_in_state.copy()
        u.set_inputs({"p_request_mw": rng.uniform(-5, 90, (b, n)),
                      "commit_request": rng.random((b, n)) < 0.7})
        u.do_step(float(t), 1.0)
        out = dict(u.outputs())
        assert u._hours_in_state.dtype == np.int64
        assert np.array_equal(u._hours_in_state, np.where(u._on != on0, 1, h0 + 1))
        u._publish()                                        # the same state, published apart
        for k, w in u.outputs().items():
            assert out[k].dtype == w.dtype and out[k].tobytes() == w.tobytes(), k
    before = {k: v.copy() for k, v in u.get_state().items() if isinstance(v, np.ndarray)}
    for bad in (np.nan, np.inf):
        req = np.full((b, n), 10.0)
        req[1, 2] = bad
        u.set_inputs({"p_request_mw": req})
        with pytest.raises(ComponentError, match="p_request_mw contains NaN or inf"):
            u.do_step(40.0, 1.0)
        for k, v in u.get_state().items():
            if k in before:
                assert np.array_equal(v, before[k]), k
