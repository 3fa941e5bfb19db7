"""Load profiles (RTS-79) and RTS-GMLC replay: values checked against the shipped files."""

from importlib import resources

import numpy as np
import pandas as pd
import pytest

from twin.components.base import HOURS_PER_YEAR
from twin.components.load import Load, rts79_profile
from twin.components.replay import ReplayLoad, ReplaySolar, ReplayWind

GMLC = resources.files("twin") / "data" / "rts_gmlc"
P_MW = np.array([0.1, 0.09, 0.12, 0.06, 0.0])
Q_MVAR = np.array([0.06, 0.04, 0.08, 0.03, 0.0])
WIND_PLANTS = ["309_WIND_1", "317_WIND_1", "303_WIND_1", "122_WIND_1"]


def csv(name: str) -> pd.DataFrame:
    with (GMLC / name).open("rb") as f:
        return pd.read_csv(f)


def year(component) -> dict[str, np.ndarray]:
    """Outputs of every hour of the year at once: 8760 scenarios, scenario h starting at hour h."""
    component.setup(np.arange(HOURS_PER_YEAR), [0] * HOURS_PER_YEAR)
    return {k: v.copy() for k, v in component.outputs().items()}


def run(component, start_h, seeds, hours: int) -> dict[str, np.ndarray]:
    """Setup, then hourly steps t = 0..hours-1; outputs stacked over time (axis 0)."""
    component.setup(start_h, seeds)
    trace = {k: [] for k in component.outputs()}
    for t in range(hours):
        component.do_step(float(t), 1.0)
        for k, v in component.outputs().items():
            trace[k].append(v.copy())
    return {k: np.stack(v) for k, v in trace.items()}


# -- RTS-79 profile ------------------------------------------------------------------------
def test_rts79_profile_matches_the_published_model():
    p = rts79_profile()
    assert p.shape == (HOURS_PER_YEAR,)
    assert p.max() == 1.0
    assert p.min() == pytest.approx(0.3388, abs=5e-5)
    assert p[0] == 0.53711228
    np.testing.assert_array_equal(p[8736:], p[8736 - 168:8736 - 144])   # appended day
    assert p[8400:8568].max() == 1.0                                   # week 51 holds the peak
    assert p[:8400].max() < 1.0
    assert p.mean() == pytest.approx(0.6144, abs=5e-4)                 # RTS load factor 61.44 %
    assert not p.flags.writeable


# -- Load ----------------------------------------------------------------------------------
def test_annual_peak_of_total_load_is_case_load_times_scale():
    out = year(Load("load", P_MW, Q_MVAR, peak_scale=1.3))
    total = out["p_load_mw"].sum(axis=1)
    assert total.max() == pytest.approx(P_MW.sum() * 1.3, rel=1e-12)
    assert np.argmax(total) == 8441
    np.testing.assert_array_equal(out["load_pu"], rts79_profile())


@pytest.mark.parametrize("noise_std", [0.0, 0.1])
def test_q_over_p_kept_at_every_bus(noise_std):
    out = run(Load("load", P_MW, Q_MVAR, noise_std=noise_std), [0, 3000], [1, 2], 30)
    p, q = out["p_load_mw"][..., :4], out["q_load_mvar"][..., :4]
    np.testing.assert_allclose(q / p, np.broadcast_to(Q_MVAR[:4] / P_MW[:4], p.shape), rtol=1e-12)
    assert np.all(out["p_load_mw"][..., 4] == 0.0)


def test_start_offset_and_batched_starts():
    profile = rts79_profile()
    load = Load("load", P_MW, Q_MVAR)
    load.setup([100], [0])
    assert load.outputs()["load_pu"][0] == profile[100]
    starts = [0, 100, 8759]
    out = run(load, starts, [0, 0, 0], 5)
    for b, s in enumerate(starts):
        hours = (s + np.arange(5)) % HOURS_PER_YEAR
        np.testing.assert_array_equal(out["load_pu"][:, b], profile[hours])
        np.testing.assert_array_equal(out["p_load_mw"][:, b], profile[hours, None] * P_MW)
        single = run(Load("load", P_MW, Q_MVAR), [s], [0], 5)
        np.testing.assert_array_equal(single["p_load_mw"][:, 0], out["p_load_mw"][:, b])


def test_custom_profile_array():
    profile = np.full(HOURS_PER_YEAR, 0.5)
    profile[7] = 2.0
    load = Load("load", P_MW, Q_MVAR, profile=profile)
    load.setup([7], [0])
    np.testing.assert_array_equal(load.outputs()["p_load_mw"][0], 2.0 * P_MW)


def test_noise_reproducible_and_batch_row_equals_single_run():
    make = lambda: Load("load", P_MW, Q_MVAR, noise_std=0.05)  # noqa: E731
    batch = run(make(), [10, 20, 30], [1, 2, 3], 48)
    again = run(make(), [10, 20, 30], [1, 2, 3], 48)
    np.testing.assert_array_equal(batch["p_load_mw"], again["p_load_mw"])
    for b, (s, seed) in enumerate([(10, 1), (20, 2), (30, 3)]):
        single = run(make(), [s], [seed], 48)
        np.testing.assert_array_equal(single["p_load_mw"][:, 0], batch["p_load_mw"][:, b])
    other = run(make(), [10, 20, 30], [4, 5, 6], 48)
    assert not np.array_equal(other["p_load_mw"], batch["p_load_mw"])
    ratio = batch["p_load_mw"][..., :4] / (batch["load_pu"][..., None] * P_MW[:4])
    assert 0.02 < np.std(ratio) < 0.1                       # noise of about the requested size
    lag1 = np.corrcoef(ratio[1:, 0].ravel(), ratio[:-1, 0].ravel())[0, 1]
    assert lag1 > 0.7                                        # autocorrelated, a = 0.9


def test_setup_output_equals_first_step_and_dt_is_hourly():
    load = Load("load", P_MW, Q_MVAR, noise_std=0.05)
    load.setup([5], [9])
    first = load.outputs()["p_load_mw"].copy()
    load.do_step(0.0, 1.0)
    np.testing.assert_array_equal(load.outputs()["p_load_mw"], first)
    with pytest.raises(ValueError, match="dt_h"):
        load.do_step(1.0, 0.25)


def test_state_round_trip_continues_identically():
    load = Load("load", P_MW, Q_MVAR, noise_std=0.05)
    load.setup([0, 50], [1, 2])
    for t in range(10):
        load.do_step(float(t), 1.0)
    state = load.get_state()
    ahead = []
    for t in range(10, 15):
        load.do_step(float(t), 1.0)
        ahead.append(load.outputs()["p_load_mw"].copy())
    load.set_state(state)
    for t, expected in zip(range(10, 15), ahead):
        load.do_step(float(t), 1.0)
        np.testing.assert_array_equal(load.outputs()["p_load_mw"], expected)


@pytest.mark.parametrize("kwargs, arg", [
    ({"p_peak_mw": [1.0, 2.0], "q_peak_mvar": [1.0]}, "q_peak_mvar"),
    ({"p_peak_mw": [1.0, -2.0]}, "p_peak_mw"),
    ({"q_peak_mvar": [np.nan, 1.0]}, "q_peak_mvar"),
    ({"profile": np.ones(8736)}, "profile"),
    ({"profile": np.zeros(HOURS_PER_YEAR)}, "profile"),
    ({"profile": np.full(HOURS_PER_YEAR, 2.5)}, "profile"),
    ({"profile": "rts96"}, "rts79"),
    ({"peak_scale": 0.0}, "peak_scale"),
    ({"noise_std": -0.1}, "noise_std"),
    ({"noise_autocorr": 1.0}, "noise_autocorr"),
    ({"power_factor": 0.9}, "power_factor"),
])
def test_bad_load_arguments_name_the_argument(kwargs, arg):
    args = {"p_peak_mw": [1.0, 2.0], "q_peak_mvar": [0.5, 1.0], **kwargs}
    with pytest.raises(ValueError, match=arg):
        Load("load", **args)


# -- RTS-GMLC replay -----------------------------------------------------------------------
def test_replay_load_area1_peaks_at_documented_hour():
    df = csv("DAY_AHEAD_regional_Load.csv")
    row = df.index[(df.Month == 7) & (df.Day == 24) & (df.Period == 15)][0]
    assert row == 205 * 24 + 14 and df["1"].iloc[row] == 2850.0 == df["1"].max()
    out = year(ReplayLoad("load", P_MW, Q_MVAR, area=1))
    assert np.argmax(out["load_pu"]) == row and out["load_pu"][row] == 1.0
    np.testing.assert_array_equal(out["p_load_mw"][row], P_MW)
    np.testing.assert_allclose(out["load_pu"], df["1"].to_numpy()[:HOURS_PER_YEAR] / 2850.0)
    area3 = ReplayLoad("load", P_MW, Q_MVAR, area=3, peak_scale=2.0)
    area3.setup([row], [0])
    assert area3.outputs()["load_pu"][0] == df["3"].iloc[row] / 2850.0
    with pytest.raises(ValueError, match="area"):
        ReplayLoad("load", P_MW, Q_MVAR, area=4)


def test_replay_wind_capacity_factors_and_default_plants():
    wind = ReplayWind("wind", np.ones(4))
    assert list(wind.plants) == WIND_PLANTS
    assert ReplayWind("wind", np.ones(6)).plants[4:] == tuple(WIND_PLANTS[:2])
    cf = year(wind)["p_avail_mw"].mean(axis=0)
    np.testing.assert_allclose(cf, [0.281, 0.355, 0.280, 0.352], atol=1.5e-3)
    assert np.all((cf >= 0.279) & (cf <= 0.356))


def test_replay_wind_scales_the_plant_series_to_rated_power():
    df, gen = csv("DAY_AHEAD_wind.csv"), csv("gen.csv").set_index("GEN UID")
    wind = ReplayWind("wind", [10.0, 20.0], plants=["122_WIND_1", "309_WIND_1"])
    wind.setup([1234], [0])
    expected = [10.0 * df["122_WIND_1"].iloc[1234] / gen.loc["122_WIND_1", "PMax MW"],
                20.0 * df["309_WIND_1"].iloc[1234] / gen.loc["309_WIND_1", "PMax MW"]]
    np.testing.assert_allclose(wind.outputs()["p_avail_mw"][0], expected, rtol=1e-12)


def test_replay_solar_is_dark_about_half_the_hours():
    solar = ReplaySolar("pv", np.ones(25))
    assert len(set(solar.plants)) == 25
    p = year(solar)["p_avail_mw"]
    assert np.mean(p.sum(axis=1) == 0) == pytest.approx(0.51, abs=0.01)   # whole fleet dark
    assert np.all(np.abs(np.mean(p == 0, axis=0) - 0.53) < 0.01)           # each plant
    assert p.max() <= 1.0


@pytest.mark.parametrize("cls, file", [(ReplayWind, "DAY_AHEAD_wind.csv"),
                                       (ReplaySolar, "DAY_AHEAD_pv.csv")])
def test_quantiles_sorted_and_match_the_month_hour_cell(cls, file):
    comp = cls("unit", [2.0, 3.0])
    out = year(comp)
    q = out["p_quantiles_mw"]
    assert q.shape == (HOURS_PER_YEAR, 2, 32)
    assert np.all(np.diff(q, axis=-1) >= 0)
    assert np.all(q >= 0) and np.all(q <= out["p_avail_mw"].max(axis=0)[None, :, None] + 1e-12)
    # independent check of one cell: unit 1, March (month 3), 13:00 (Period 14)
    df, gen = csv(file).iloc[:HOURS_PER_YEAR], csv("gen.csv").set_index("GEN UID")
    plant = comp.plants[1]
    cell = df[(df.Month == 3) & (df.Period == 14)]
    values = 3.0 * cell[plant].to_numpy() / gen.loc[plant, "PMax MW"]
    h = cell.index[0]
    expected = np.quantile(values, (np.arange(32) + 0.5) / 32, method="hazen")
    np.testing.assert_allclose(q[h, 1], expected, rtol=1e-12)
    assert q[h, 1].mean() == pytest.approx(values.mean(), abs=3e-3)   # midpoints keep the mean


def test_unavailable_units_make_nothing():
    wind = ReplayWind("wind", [5.0, 5.0, 5.0])
    wind.setup([4000, 4001], [0, 0])
    wind.set_inputs({"available": np.array([[True, False, True], [False, True, True]])})
    wind.do_step(0.0, 1.0)
    out = wind.outputs()
    assert out["p_avail_mw"][0, 1] == 0 and out["p_avail_mw"][1, 0] == 0
    assert np.all(out["p_quantiles_mw"][0, 1] == 0) and np.all(out["p_quantiles_mw"][1, 0] == 0)
    assert out["p_quantiles_mw"][0, 0].max() > 0
    wind.set_inputs({"available": [True, True, False]})      # one row for every scenario
    wind.do_step(1.0, 1.0)
    assert np.all(wind.outputs()["p_avail_mw"][:, 2] == 0)
    with pytest.raises(ValueError, match="dt_h"):
        wind.do_step(2.0, 2.0)


def test_bad_plant_name_lists_the_known_plants():
    with pytest.raises(ValueError, match="unknown wind plant") as err:
        ReplayWind("wind", [1.0], plants=["317_WIND_2"])
    assert all(p in str(err.value) for p in WIND_PLANTS)
    with pytest.raises(ValueError, match="320_PV_1"):
        ReplaySolar("pv", [1.0], plants=["999_PV_1"])
    with pytest.raises(ValueError, match="plants"):
        ReplayWind("wind", [1.0, 2.0], plants=["317_WIND_1"])
    with pytest.raises(ValueError, match="p_rated_mw"):
        ReplaySolar("pv", [-1.0])


def test_replay_state_round_trip_and_batch_equals_single():
    solar = ReplaySolar("pv", [1.0, 2.0])
    batch = run(solar, [100, 4000], [0, 1], 6)
    single = run(ReplaySolar("pv", [1.0, 2.0]), [4000], [7], 6)
    np.testing.assert_array_equal(batch["p_avail_mw"][:, 1], single["p_avail_mw"][:, 0])
    state = solar.get_state()
    before = {k: v.copy() for k, v in solar.outputs().items()}
    solar.do_step(6.0, 1.0)
    solar.set_state(state)
    solar.do_step(5.0, 1.0)
    for k, v in solar.outputs().items():
        np.testing.assert_array_equal(v, before[k])
