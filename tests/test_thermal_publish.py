"""The thermal units' published outputs (one compiled pass) against the numpy statement."""

from __future__ import annotations

import numpy as np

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
