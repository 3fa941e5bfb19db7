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
    """A bus's units are added to it in unit order, from 0 (three units at bus 0)."""
    from types import SimpleNamespace

    bus = np.array([0, 2, 0, 1, 0, 2])
    gens = SimpleNamespace(name=tuple("abcdef"), bus=bus,
                           q_limits_mvar=lambda p: (np.full(p.shape, -1.0), np.full(p.shape, 1.0)))
    net = SimpleNamespace(n_bus=3, n_gen=6, base_mva=1.0, gens=gens)
    avail = np.array([[1e16, 2.0, 1.0, 3.0, -1e16, 0.25]])
    zeros, ones = np.zeros((1, 6)), np.ones((1, 6))
    obs = SimpleNamespace(p_load_mw=np.zeros((1, 3)), q_load_mvar=np.zeros((1, 3)),
                          p_avail_mw=avail, p_lo_mw=zeros, p_hi_mw=ones,
                          p_quantiles_mw=np.zeros((1, 6, 5)), gen_q_mvar=zeros,
                          hour_of_year=np.array([6.0]))
    z = hour_features(net, obs)
    # bus 0 in unit order: (1e16 + 1) - 1e16 = 0 in float64, where 1e16 - 1e16 + 1 would be 1
    np.testing.assert_array_equal(z[0, :, 2], [(1e16 + 1.0) - 1e16, 3.0, 2.25])
    np.testing.assert_array_equal(z[0, :, 4], [3.0, 1.0, 2.0])          # p_hi: units per bus
    np.testing.assert_array_equal(z[0, :, 13], [0.0, 0.0, 0.0])         # the mean place
    np.testing.assert_array_equal(z[0, :, 14], np.sin(2 * np.pi * 6.0 / 24.0))


def _numpy_reference(net, obs, n_q=5):
    """Z_t with numpy: each unit's columns, then added to its bus in unit order (np.add.at)."""
    base, gens = net.base_mva, net.gens
    b = obs.p_load_mw.shape[0]
    z = np.zeros((b, net.n_bus, hour_feature_size(n_q)))
    z[:, :, 0], z[:, :, 1] = obs.p_load_mw / base, obs.q_load_mvar / base
    pick = np.round(np.linspace(0, obs.p_quantiles_mw.shape[-1] - 1, n_q)).astype(int)
    q_lo, q_hi = gens.q_limits_mvar(obs.p_hi_mw)
    cols = [obs.p_avail_mw, obs.p_lo_mw, obs.p_hi_mw, *np.moveaxis(obs.p_quantiles_mw[:, :, pick], -1, 0),
            q_lo, q_hi]
    per_unit = [c / base for c in cols]
    if obs.gen_q_mvar is not None:
        q = obs.gen_q_mvar
        per_unit += [q / base, np.clip(2.0 * (q - q_lo) / np.maximum(q_hi - q_lo, 1e-9) - 1.0, -3, 3)]
    for j, col in enumerate(per_unit):
        for row in range(b):
            np.add.at(z[row, :, 2 + j], gens.bus, col[row])
    if obs.gen_q_mvar is not None:
        z[:, :, 8 + n_q] /= np.maximum(np.bincount(gens.bus, minlength=net.n_bus), 1)
    angle = 2 * np.pi * (obs.hour_of_year % 24.0) / 24.0
    z[:, :, 9 + n_q], z[:, :, 10 + n_q] = np.sin(angle)[:, None], np.cos(angle)[:, None]
    return z


def test_hour_features_keep_numpys_numbers_for_odd_values():
    """NaN, infinities, -0.0, a window narrower than 1e-9, no last q, non-C-ordered rows:
    the numbers (NaN's place and every zero's sign included) numpy's expressions give."""
    from types import SimpleNamespace

    twin = build(load_scenario("scenarios/year_33.yaml"), seeds=[1, 2], controller="nominal")
    twin.setup()
    twin.run(3)
    obs = twin.components["controller"].last_observation
    rng = np.random.default_rng(0)
    fields = ("p_load_mw", "q_load_mvar", "p_avail_mw", "p_lo_mw", "p_hi_mw", "p_quantiles_mw",
              "gen_q_mvar")
    for k in range(40):
        odd = {}
        for f in fields:
            x = np.array(getattr(obs, f), float)
            m = rng.random(x.shape) < 0.1
            x[m] = rng.choice([np.nan, -0.0, np.inf, -np.inf, 1e-12, -1e300], size=int(m.sum()))
            odd[f] = x if k % 2 else np.asfortranarray(x)
        if k % 4 == 0:
            odd["gen_q_mvar"] = None
        if k % 5 == 0:                                   # q window narrower than 1e-9
            odd["p_hi_mw"] = np.array(twin.net.gens.s_max_mva, float)[None].repeat(2, 0)
        o = SimpleNamespace(**odd, hour_of_year=np.array([5.0 + k, 7000.0]))
        with np.errstate(all="ignore"):                  # the q limits' numpy warns
            want = _numpy_reference(twin.net, o)
            got = hour_features(twin.net, o)
        np.testing.assert_array_equal(got, want)
        assert np.array_equal(np.signbit(got), np.signbit(want)), k
