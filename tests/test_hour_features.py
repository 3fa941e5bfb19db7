"""Z_t, the controller's own hour as node features: totals and windows match the observation."""

import numpy as np

from twin.build import build
from twin.features import hour_feature_size, hour_features
from twin.scenario import load_scenario


def test_hour_features_sum_to_the_observation_and_see_last_hours_q():
    twin = build(load_scenario("scenarios/year_69.yaml"), seeds=[1, 2], controller="nominal")
    twin.setup()
    seen = []
    twin.run(6, [lambda t, out: seen.append(out["grid"]["gen_q_mvar"].copy())])
    obs = twin.components["controller"].last_observation          # what hour 5 acted on
    z = hour_features(twin.net, obs)
    base = twin.net.base_mva
    assert z.shape == (2, twin.net.n_bus, hour_feature_size())
    np.testing.assert_allclose(z[:, :, 0].sum(1) * base, obs.p_load_mw.sum(1))
    np.testing.assert_allclose(z[:, :, 4].sum(1) * base, obs.p_hi_mw.sum(1))
    # last hour's q is the grid's output of hour 4 (the delayed feedback)
    np.testing.assert_array_equal(obs.gen_q_mvar, seen[4])
    assert not np.array_equal(seen[4], seen[5])
    np.testing.assert_allclose(z[:, :, 12].sum(1) * base, seen[4].sum(1))
    assert np.all(np.abs(z[:, :, 13]) <= 3.0)
    hour = obs.hour_of_year % 24
    np.testing.assert_allclose(z[:, 0, 14], np.sin(2 * np.pi * hour / 24))
