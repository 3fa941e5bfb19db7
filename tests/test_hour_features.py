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


def _by_matrix_product(net, obs, n_q=5):
    """Z_t's per-bus sums as the 0/1 unit-bus matrix products they stand for."""
    at_bus = np.zeros((net.n_gen, net.n_bus))
    at_bus[np.arange(net.n_gen), net.gens.bus] = 1.0
    base = net.base_mva
    quant = obs.p_quantiles_mw / base
    pick = np.round(np.linspace(0, quant.shape[-1] - 1, n_q)).astype(int)
    q_lo, q_hi = net.gens.q_limits_mvar(obs.p_hi_mw)
    place = np.clip(2.0 * (obs.gen_q_mvar - q_lo) / np.maximum(q_hi - q_lo, 1e-9) - 1.0, -3, 3)
    cols = [obs.p_avail_mw / base @ at_bus, obs.p_lo_mw / base @ at_bus,
            obs.p_hi_mw / base @ at_bus]
    cols += list(np.moveaxis(np.einsum("bgq,gn->bnq", quant[:, :, pick], at_bus), -1, 0))
    cols += [q_lo / base @ at_bus, q_hi / base @ at_bus, obs.gen_q_mvar / base @ at_bus,
             (place @ at_bus) / np.maximum(at_bus.sum(axis=0), 1.0)]
    return np.stack(cols, axis=-1)


def test_hour_features_bus_sums_are_the_unit_bus_matrix_products_bit_for_bit():
    twin = build(load_scenario("scenarios/year_118.yaml"), seeds=[1, 2],
                 start_hours=[3000, 7000], controller="nominal")
    twin.setup()
    q_seen = False
    for hour in range(3):
        twin.run(1)
        obs = twin.components["controller"].last_observation
        z = hour_features(twin.net, obs)
        assert np.array_equal(z[:, :, 2:14], _by_matrix_product(twin.net, obs)), hour
        q_seen |= bool(np.any(z[:, :, 12] != 0))
    assert q_seen                                      # last hour's q reached the buses


def test_bus_sums_add_a_buss_units_in_their_order():
    from types import SimpleNamespace

    from twin.features import _sum_at_buses

    net = SimpleNamespace(n_bus=3, gens=SimpleNamespace(bus=np.array([0, 2, 0, 1, 0, 2])))
    values = np.array([[[1e16], [2.0], [1.0], [3.0], [-1e16], [0.25]]])     # (1, 6, 1)
    out = np.zeros((1, 3, 1))
    _sum_at_buses(net, values, out)
    # bus 0 in unit order: (1e16 + 1) - 1e16 = 0 in float64, where 1e16 - 1e16 + 1 would be 1
    np.testing.assert_array_equal(out[0, :, 0], [(1e16 + 1.0) - 1e16, 3.0, 2.25])
