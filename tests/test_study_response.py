"""The response-time rule (twin.study.response) on constructed voltage series with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.study.response import deviation_pu, response_time_h

NAN = math.nan


def series(*values: float) -> np.ndarray:
    return np.array(values, dtype=float)


def test_a_grid_that_recovers():
    # fault at hour 2; out of the band (0.01) for hours 2-4, back from hour 5 on
    dev = series(0.002, 0.003, 0.04, 0.03, 0.02, 0.004, 0.003, 0.002, 0.002)
    assert response_time_h(dev, 2, 0.01, 3) == 3
    assert response_time_h(dev, 2, 0.01, 1) == 3
    assert response_time_h(dev, 2, 0.05, 3) == 0          # never left a wider band


def test_a_grid_that_recovers_and_relapses_counts_from_the_lasting_return():
    # back at hour 4 for two hours, out again at 6, back for good from hour 8
    dev = series(0.0, 0.05, 0.05, 0.05, 0.005, 0.005, 0.03, 0.03, 0.001, 0.001, 0.001, 0.001)
    assert response_time_h(dev, 1, 0.01, 3) == 7
    assert response_time_h(dev, 1, 0.01, 2) == 3          # two hours in a row are enough here


def test_a_grid_that_never_recovers_is_none_not_a_number():
    dev = series(0.0, 0.02, 0.005, 0.005, 0.02, 0.005, 0.005)
    assert response_time_h(dev, 1, 0.01, 3) is None
    # recovered, but with too few hours left to show it stays
    assert response_time_h(series(0.0, 0.02, 0.02, 0.001, 0.001), 1, 0.01, 3) is None


def test_an_hour_without_voltages_is_outside_every_band():
    dev = deviation_pu(series(0.99, NAN, 0.99, 0.99, 0.99), series(1.0, NAN, 1.0, 1.0, 1.0))
    assert np.isnan(dev[1]) and dev[0] == pytest.approx(0.01)
    assert response_time_h(dev, 1, 0.02, 2) == 1


def test_the_deviation_is_the_worse_side():
    dev = deviation_pu(series(0.97, 0.999), series(1.01, 1.04))
    np.testing.assert_allclose(dev, [0.03, 0.04])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="hold_h"):
        response_time_h(series(0.0), 0, 0.01, 0)
    with pytest.raises(ValueError, match="fault_h = 3"):
        response_time_h(series(0.0, 0.0), 3, 0.01, 1)
