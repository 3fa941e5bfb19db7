"""Weather components: Weibull wind and lognormal solar (paper Sec. II), stepped as the scheduler does."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.stats import weibull_min

from twin.components import ComponentError
from twin.components.solar import SolarPV, clear_sky_ghi_w_m2
from twin.components.wind import (WindFarm, available_only, quantile_rows, speed_autocorr,
                                   weibull_of_normal, wind_power_mw)

YEAR = 8760
N_UNITS = 8


def run(comp, hours: int, *, start_h=(0,), seeds=(1,), t0: int = 0, setup: bool = True):
    """Step ``comp`` over ``hours`` hours from ``t0``; every output stacked on a leading time axis."""
    if setup:
        comp.setup(start_h=list(start_h), seeds=list(seeds))
    trace: dict[str, list] = {}
    for t in range(t0, t0 + hours):
        comp.do_step(float(t), 1.0)
        for key, value in comp.outputs().items():
            trace.setdefault(key, []).append(value.copy())
    return {key: np.stack(values) for key, values in trace.items()}


def make_wind(**kw):
    return WindFarm(name="wind", p_rated_mw=np.full(kw.pop("n", N_UNITS), 2.0), **kw)


def make_solar(**kw):
    return SolarPV(name="pv", p_rated_mw=np.full(kw.pop("n", N_UNITS), 1.5), **kw)


FACTORIES = pytest.mark.parametrize("make", [make_wind, make_solar], ids=["wind", "solar"])


@pytest.fixture(scope="module")
def wind_year():
    return run(make_wind(), YEAR, seeds=(11,))


@pytest.fixture(scope="module")
def solar_year():
    return run(make_solar(), YEAR, seeds=(11,))


# -- wind statistics -------------------------------------------------------------------------
@pytest.mark.parametrize("k, c, rho", [(2.0, 8.0, 0.85), (1.6, 6.0, 0.7), (3.0, 10.0, 0.5)])
def test_wind_year_fits_weibull_and_autocorrelation(k, c, rho):
    speed = run(make_wind(weibull_k=k, weibull_c_m_s=c, lag1_autocorr=rho), YEAR,
                seeds=(5,))["wind_speed_m_s"][:, 0]                       # (8760, n)
    # one unit's year has few independent hours at high persistence (k-hat sd ~ 2-4 %):
    # the marginal is checked on the units of the scenario pooled, persistence per unit
    k_fit, _, c_fit = weibull_min.fit(speed.ravel(), floc=0)
    assert abs(k_fit / k - 1) < 0.05
    assert abs(c_fit / c - 1) < 0.05
    for i in range(speed.shape[1]):
        lag1 = np.corrcoef(speed[:-1, i], speed[1:, i])[0, 1]
        assert abs(lag1 - rho) < 0.03, (i, lag1)


@pytest.mark.parametrize("k, rho_x", [(1.0, 0.5), (1.2, 0.9)])
def test_copula_correlation_quadrature_matches_monte_carlo(k, rho_x):
    # the calibration of phi rests on this quadrature; exponential speeds (k = 1) lose ~0.05
    x = np.random.default_rng(0).standard_normal((2, 400_000))
    x2 = rho_x * x[0] + np.sqrt(1 - rho_x**2) * x[1]
    sample = np.corrcoef(weibull_of_normal(x[0], k), weibull_of_normal(x2, k))[0, 1]
    assert speed_autocorr(rho_x, k) < rho_x - 0.01
    assert abs(speed_autocorr(rho_x, k) - sample) < 0.005


def test_power_curve_values():
    v = np.array([0.0, 2.99, 3.0, 7.5, 12.0, 20.0, 24.99, 25.0, 30.0])
    ramp = 2.0 * (7.5**3 - 27.0) / (12.0**3 - 27.0)
    expected = [0.0, 0.0, 0.0, ramp, 2.0, 2.0, 2.0, 0.0, 0.0]
    np.testing.assert_allclose(wind_power_mw(v, 2.0, 3.0, 12.0, 25.0), expected, rtol=1e-12)


def test_wind_capacity_factor(wind_year):
    cf = wind_year["p_avail_mw"].mean() / 2.0
    assert 0.2 < cf < 0.5


# -- solar -----------------------------------------------------------------------------------
def test_summer_noon_clear_sky_ghi():
    noon = 171 * 24 + 12                        # 21 June (day 172), 12:00-13:00
    assert 800.0 < float(clear_sky_ghi_w_m2(noon, 35.0)) < 1050.0
    assert float(clear_sky_ghi_w_m2(noon, 35.0)) > float(clear_sky_ghi_w_m2(355 * 24 + 12, 35.0))


def test_solar_zero_at_night_positive_at_noon(solar_year):
    hour = np.arange(YEAR)
    # solar geometry written out again here, independently of the component
    decl = np.radians(23.45) * np.sin(2 * np.pi * (284 + hour // 24 + 1) / 365)
    omega = np.radians(15.0 * (hour % 24 + 0.5 - 12))
    lat = np.radians(35.0)
    cosz = np.sin(lat) * np.sin(decl) + np.cos(lat) * np.cos(decl) * np.cos(omega)
    night = cosz <= 0
    assert 0.3 < night.mean() < 0.7
    for key in ("irradiance_w_m2", "p_avail_mw", "p_quantiles_mw"):
        assert np.all(solar_year[key][night] == 0.0), key
    assert np.all(solar_year["p_avail_mw"][~night] > 0.0)


def test_solar_noon_at_mean_clearness():
    pv = make_solar(n=3, clearness_mu=np.log(0.7), clearness_sigma=1e-9, hourly_sigma=0.0)
    noon = 171 * 24 + 12
    pv.setup(start_h=[noon], seeds=[3])
    pv.do_step(0.0, 1.0)
    expected = 1.5 * 0.7 * clear_sky_ghi_w_m2(noon, 35.0) / 1000.0
    np.testing.assert_allclose(pv.outputs()["p_avail_mw"], expected, rtol=1e-6)


def test_solar_capacity_factor(solar_year):
    cf = solar_year["p_avail_mw"].mean() / 1.5
    assert 0.15 < cf < 0.30


# -- both components -------------------------------------------------------------------------
@pytest.mark.parametrize("year", ["wind_year", "solar_year"])
def test_quantiles_sorted_and_match_mean_power(year, request):
    out = request.getfixturevalue(year)
    q = out["p_quantiles_mw"]
    assert q.shape == (YEAR, 1, N_UNITS, 32)
    assert np.all(np.diff(q, axis=-1) >= 0.0)
    assert abs(q.mean() / out["p_avail_mw"].mean() - 1) < 0.05


@FACTORIES
def test_same_seed_same_draws_other_seed_different(make):
    a = run(make(), 200, seeds=(42,))
    b = run(make(), 200, seeds=(42,))
    c = run(make(), 200, seeds=(43,))
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    assert not np.array_equal(a["p_avail_mw"], c["p_avail_mw"])


@FACTORIES
def test_batched_rows_equal_single_runs(make):
    seeds, starts = (101, 202, 303), (0, 4000, 8750)
    batched = run(make(), 300, start_h=starts, seeds=seeds)
    for b, (start, seed) in enumerate(zip(starts, seeds)):
        single = run(make(), 300, start_h=(start,), seeds=(seed,))
        for key in batched:
            assert np.array_equal(batched[key][:, b], single[key][:, 0]), (key, b)


@FACTORIES
def test_state_restore_half_way_continues_identically(make):
    half = YEAR // 2
    whole = run(make(), YEAR, seeds=(9,))
    first = make()
    run(first, half, seeds=(9,))
    state = copy.deepcopy(first.get_state())
    resumed = make()
    resumed.setup(start_h=[0], seeds=[9])
    resumed.set_state(state)
    for key in whole:
        assert np.array_equal(resumed.outputs()[key], whole[key][half - 1]), key
    rest = run(resumed, YEAR - half, t0=half, setup=False)
    for key in whole:
        assert np.array_equal(rest[key], whole[key][half:]), key


@FACTORIES
def test_first_step_publishes_setup_draw(make):
    comp = make()
    comp.setup(start_h=[171 * 24 + 10], seeds=[4])      # mid-morning, so PV is not at 0
    at_setup = {k: v.copy() for k, v in comp.outputs().items()}
    comp.do_step(0.0, 1.0)
    for key, value in at_setup.items():
        assert np.array_equal(comp.outputs()[key], value), key
    comp.do_step(1.0, 1.0)
    assert not np.array_equal(comp.outputs()["p_avail_mw"], at_setup["p_avail_mw"])


@FACTORIES
def test_dt_other_than_one_hour_raises(make):
    comp = make()
    comp.setup(start_h=[0], seeds=[1])
    with pytest.raises(ComponentError, match="dt_h") as info:
        comp.do_step(0.0, 0.5)
    assert isinstance(info.value.__cause__, ValueError)


@FACTORIES
def test_unavailable_units_give_zero(make):
    free = run(make(n=3), 48, start_h=(4000,), seeds=(8,))
    comp = make(n=3)
    comp.setup(start_h=[4000], seeds=[8])
    comp.set_inputs({"available": np.array([[True, False, True]])})
    faulted = run(comp, 48, setup=False)
    assert np.all(faulted["p_avail_mw"][:, :, 1] == 0.0)
    assert np.all(faulted["p_quantiles_mw"][:, :, 1] == 0.0)
    assert free["p_avail_mw"][:, :, 1].max() > 0.0
    for key in faulted:                         # the weather and the other units are untouched
        keep = [0, 2] if key.startswith("p_") else [0, 1, 2]
        assert np.array_equal(faulted[key][:, :, keep], free[key][:, :, keep]), key


@pytest.mark.parametrize("kwargs, name", [
    ({"cut_in_m_s": 13.0}, "rated_m_s"),
    ({"cut_out_m_s": 10.0}, "cut_out_m_s"),
    ({"lag1_autocorr": 1.0}, "lag1_autocorr"),
    ({"diurnal_amplitude": 0.5}, "diurnal_amplitude"),
    ({"weibull_k": -1.0}, "weibull_k"),
    ({"weibull_c_m_s": [1.0, 2.0]}, "weibull_c_m_s"),
])
def test_wind_bad_arguments_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_wind(**kwargs)


@pytest.mark.parametrize("kwargs, name", [
    ({"clearness_sigma": 0.0}, "clearness_sigma"),
    ({"daily_autocorr": -1.0}, "daily_autocorr"),
    ({"hourly_sigma": -0.1}, "hourly_sigma"),
    ({"latitude_deg": 95.0}, "latitude_deg"),
    ({"clearness_max": 0.6}, "clearness_max"),
])
def test_solar_bad_arguments_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_solar(**kwargs)


# -- weather drawn a block of hours ahead ----------------------------------------------------
def test_wind_block_draws_are_the_hours_drawn_one_at_a_time():
    """The AR(1) of the module docstring stepped hour by hour from the component's own
    generator, one standard_normal(n) an hour, gives the published speeds bit for bit."""
    from twin.components.base import component_rng

    wind = make_wind()
    got = run(wind, 60, start_h=(300,), seeds=(3,))["wind_speed_m_s"][:, 0]
    rng = component_rng(3, "wind")
    z = rng.standard_normal(N_UNITS)
    innovation = np.sqrt(1.0 - wind.phi**2)
    for t in range(60):
        if t > 0:
            z = wind.phi * z + innovation * rng.standard_normal(N_UNITS)
        speed = weibull_of_normal(wind._shift[300 + t] + wind._scale * z, wind.weibull_k,
                                  wind.weibull_c_m_s)
        assert np.array_equal(got[t], speed), t


@FACTORIES
def test_a_jump_of_hours_equals_stepping_each(make):
    every = run(make(), 80, start_h=(2000,), seeds=(6,))
    comp = make()
    comp.setup(start_h=[2000], seeds=[6])
    for t in (0, 1, 23, 24, 25, 70, 70, 79):         # across block ends, and a repeated hour
        comp.do_step(float(t), 1.0)
        for key, value in comp.outputs().items():
            assert np.array_equal(value, every[key][t]), (key, t)


@FACTORIES
@pytest.mark.parametrize("saved_at", [24, 37])
def test_a_state_saved_inside_a_block_or_without_the_draws_ahead_continues(make, saved_at):
    """Saved at hour 37 the state carries the block's draws still to come; at 24 (a block's
    end) it has none, as a state saved before blocks existed: both continue identically."""
    whole = run(make(), 100, start_h=(5000,), seeds=(2,))
    first = make()
    run(first, saved_at + 1, start_h=(5000,), seeds=(2,))
    state = copy.deepcopy(first.get_state())
    key = "eps_ahead" if "z" in state else "draws_ahead"
    assert state[key].shape[0] == (0 if saved_at == 24 else 24 - saved_at % 24)
    if saved_at == 24:
        del state[key]
    resumed = make()
    resumed.setup(start_h=[5000], seeds=[2])
    resumed.set_state(state)
    rest = run(resumed, 100 - saved_at - 1, t0=saved_at + 1, setup=False)
    for key in whole:
        assert np.array_equal(rest[key], whole[key][saved_at + 1:]), key


@FACTORIES
def test_a_fault_inside_a_block_acts_in_its_hour(make):
    free = run(make(n=3), 48, start_h=(4000,), seeds=(8,))
    comp = make(n=3)
    comp.setup(start_h=[4000], seeds=[8])
    run(comp, 30, setup=False)
    comp.set_inputs({"available": np.array([[True, False, True]])})
    faulted = run(comp, 18, t0=30, setup=False)
    assert np.all(faulted["p_avail_mw"][:, :, 1] == 0.0)
    assert np.all(faulted["p_quantiles_mw"][:, :, 1] == 0.0)
    assert np.any(free["p_quantiles_mw"][30:, :, 1] > 0.0)
    for key in ("p_avail_mw", "p_quantiles_mw"):
        assert np.array_equal(faulted[key][:, :, [0, 2]], free[key][30:, :, [0, 2]]), key


@pytest.mark.parametrize("cls", [WindFarm, SolarPV])
def test_one_scenario_publishes_the_rows_of_two_bit_for_bit(cls):
    """Published quantile rows are views with one scenario and copies with several; the
    numbers are the same, hour by hour, and a fault zeroes its unit's power and quantiles."""
    one, two = cls(name="w", p_rated_mw=[1.0, 2.0]), cls(name="w", p_rated_mw=[1.0, 2.0])
    one.setup([100], [5])
    two.setup([100, 100], [5, 5])
    for t in range(1, 40):
        if t == 30:
            for c in (one, two):
                c.set_inputs({"available": np.array([True, False])})
        one.do_step(float(t), 1.0)
        two.do_step(float(t), 1.0)
        for port, value in one.outputs().items():
            assert value.tobytes() == two.outputs()[port][:1].tobytes(), (t, port)
    assert np.all(one.outputs()["p_quantiles_mw"][:, 1] == 0.0)
    assert np.all(one.outputs()["p_avail_mw"][:, 1] == 0.0)


def test_quantile_rows_and_available_only():
    table = np.arange(2 * 3 * 4, dtype=float).reshape(2, 3, 4)
    view = quantile_rows(table, np.array([1]))
    assert np.shares_memory(view, table) and np.array_equal(view, table[[1]])
    assert np.array_equal(quantile_rows(table, np.array([1, 0])), table[[1, 0]])
    p, q = np.ones((2, 3)), np.ones((2, 3, 4))
    assert available_only({}, p, q)[0] is p
    assert available_only({"available": np.ones(3, bool)}, p, q)[1] is q
    p2, q2 = available_only({"available": np.array([True, False, True])}, p, q)
    assert np.array_equal(p2[:, 1], [0.0, 0.0]) and np.all(q2[:, 1] == 0.0)
    assert np.all(p2[:, [0, 2]] == 1.0) and np.all(q2[:, [0, 2]] == 1.0)
