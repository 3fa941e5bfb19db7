"""twin.plots: figures are valid, non-trivial PNGs; daily energy sums are right; bad tables fail clearly."""

from __future__ import annotations


import numpy as np
import pandas as pd
import pytest

pytest.importorskip("matplotlib")
from matplotlib.image import imread  # noqa: E402

from twin import plots  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _metrics(n_hours: int = 72, scenarios=(0, 1), seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    frames = []
    for s in scenarios:
        t = np.arange(n_hours)
        hod = t % 24
        load = 50 + 20 * np.sin(2 * np.pi * (hod - 6) / 24) + rng.normal(0, 2, n_hours)
        avail = np.clip(40 * np.sin(np.pi * (hod - 6) / 12), 0, None) + 10 + rng.uniform(0, 5, n_hours)
        ren = avail * rng.uniform(0.7, 1.0, n_hours)
        thermal = np.full(n_hours, 20.0)
        loss = 0.03 * load
        flags = {c: rng.random(n_hours) < 0.05 for c in plots.VIOLATION_CLASSES}
        penalty = -10.0 * sum(f.astype(float) for f in flags.values())
        frames.append(pd.DataFrame({
            "t_h": t, "scenario": s, "hour_of_year": t % 8760,
            "timestamp": pd.Timestamp("2018-01-01") + pd.to_timedelta(t, "h"),
            "reward": 30 + rng.normal(0, 1, n_hours) + penalty, "penalty": penalty, **flags,
            "p_load_mw": load, "p_renewable_avail_mw": avail, "p_renewable_mw": ren,
            "p_curtailed_mw": avail - ren, "p_thermal_mw": thermal,
            "p_slack_mw": load + loss - ren - thermal, "p_loss_mw": loss,
        }))
    return pd.concat(frames, ignore_index=True)


def _buses(n_hours: int = 72, n_bus: int = 10, scenarios=(0, 1), seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    frames = []
    for s in scenarios:
        vm = 1.0 - 0.04 * np.linspace(0, 1, n_bus)[None, :] * rng.uniform(0.5, 1.2, (n_hours, 1))
        frame = pd.DataFrame(vm, columns=[f"vm_pu_{b}" for b in range(1, n_bus + 1)])
        frame.insert(0, "scenario", s)
        frame.insert(0, "t_h", np.arange(n_hours))
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


def _assert_png(path, min_bytes: int = 5_000) -> None:
    assert path.exists(), path
    assert path.read_bytes()[:8] == PNG_MAGIC, f"{path} is not a PNG"
    assert path.stat().st_size > min_bytes, f"{path} is only {path.stat().st_size} bytes"
    img = imread(path)
    assert img.shape[0] > 200 and img.shape[1] > 400, img.shape
    assert np.ptp(img[..., :3]) > 0.5, "image is blank"


def test_daily_energy_sums_hand_made_example():
    # 30 hours: day 0 full (24 h), day 1 partial (6 h); slack imports and exports within day 0.
    t = np.arange(30)
    slack = np.where(t < 12, 5.0, -2.0)            # day 0: 12 h x 5 import, 12 h x 2 export
    avail = np.where(t < 24, 10.0, 0.0)            # day 1: nothing available
    metrics = pd.DataFrame({
        "t_h": t, "scenario": 0, "p_load_mw": 3.0, "p_renewable_avail_mw": avail,
        "p_renewable_mw": avail * 0.75, "p_curtailed_mw": avail * 0.25,
        "p_thermal_mw": 1.0, "p_slack_mw": slack,
    })
    other = metrics.assign(scenario=1, p_load_mw=1000.0)   # must not leak into scenario 0
    daily = plots.daily_energy(pd.concat([other, metrics]).sample(frac=1, random_state=1), 0)
    assert daily.index.tolist() == [0, 1]
    assert daily["hours"].tolist() == [24, 6]
    assert daily["load_mwh"].tolist() == [72.0, 18.0]
    assert daily["renewable_avail_mwh"].tolist() == [240.0, 0.0]
    assert daily["renewable_mwh"].tolist() == [180.0, 0.0]
    assert daily["curtailed_mwh"].tolist() == [60.0, 0.0]
    assert daily["thermal_mwh"].tolist() == [24.0, 6.0]
    assert daily["import_mwh"].tolist() == [60.0, 0.0]     # not the net 60 - 24 = 36
    assert daily["export_mwh"].tolist() == [24.0, 12.0]
    assert daily["accommodation_pct"].iloc[0] == pytest.approx(75.0)
    assert np.isnan(daily["accommodation_pct"].iloc[1])


@pytest.mark.parametrize("n_hours", [24, 72, 30])
def test_metric_figures_are_valid_pngs(tmp_path, n_hours):
    metrics = _metrics(n_hours)
    for func in (plots.daily_renewables, plots.generation_mix, plots.daily_violations):
        for table in (metrics, metrics.drop(columns="timestamp")):     # calendar or run days
            path = tmp_path / f"{func.__name__}_{table.shape[1]}.png"
            assert func(table, path, scenario=1, title="test case", controller="ip") == path
            _assert_png(path)


def test_voltage_heatmap_is_valid_png(tmp_path):
    path = plots.voltage_heatmap(_buses(), tmp_path / "vm.png", title="test case")
    _assert_png(path)


def test_voltage_heatmap_of_a_year_of_118_buses(tmp_path):
    # its speed is bench material (a timing assertion fails on a busy machine); here: it draws
    buses = _buses(n_hours=8760, n_bus=118, scenarios=(0,))
    path = plots.voltage_heatmap(buses, tmp_path / "vm_year.png", title="year")
    _assert_png(path)


def test_write_all_writes_five_files_and_no_temporaries(tmp_path):
    out = tmp_path / "figs"
    written = plots.write_all({"metrics": _metrics(), "buses": _buses()}, out, title="t",
                              controller="nominal")
    names = {"voltage_heatmap.png", "voltage_profile.png", "daily_renewables.png",
             "generation_mix.png", "violations.png"}
    assert {p.name for p in written} == names
    assert {p.name for p in out.iterdir()} == names       # no leftover temporary files
    for p in written:
        _assert_png(p)


def test_write_all_skips_absent_tables(tmp_path):
    written = plots.write_all({"buses": _buses()}, tmp_path)
    assert [p.name for p in written] == ["voltage_heatmap.png", "voltage_profile.png"]


@pytest.mark.parametrize("func", [plots.daily_renewables, plots.generation_mix,
                                  plots.daily_violations])
def test_missing_metrics_column_is_named(tmp_path, func):
    column = "p_slack_mw" if func is not plots.daily_violations else "branch_rating"
    with pytest.raises(ValueError, match=rf"'metrics'.*{column}"):
        func(_metrics().drop(columns=[column]), tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_missing_buses_columns_are_named(tmp_path):
    with pytest.raises(ValueError, match=r"'buses'.*vm_pu_"):
        plots.voltage_heatmap(_buses()[["t_h", "scenario"]], tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"'buses'.*scenario"):
        plots.voltage_heatmap(_buses().drop(columns=["scenario"]), tmp_path / "x.png")


def test_absent_scenario_lists_present_ones(tmp_path):
    with pytest.raises(ValueError, match=r"scenario 7.*\[0, 1\]"):
        plots.daily_violations(_metrics(), tmp_path / "x.png", scenario=7)


# (height, width) in pixels of each figure write_all draws: its size in inches x DPI
SIZES = {"voltage_heatmap.png": (660, 1320), "voltage_profile.png": (600, 1320),
         "daily_renewables.png": (780, 1320), "generation_mix.png": (660, 1320),
         "violations.png": (900, 1320)}


def test_every_figure_has_its_size(tmp_path):
    written = plots.write_all({"metrics": _metrics(), "buses": _buses()}, tmp_path,
                              feeder={b: b - 1 for b in range(2, 11)})
    assert {p.name for p in written} == set(SIZES)
    for p in written:
        assert imread(p).shape[:2] == SIZES[p.name], p.name


def test_daily_violation_hours_hand_made_example():
    t = np.arange(30)                                   # day 0 full, day 1 six hours
    metrics = pd.DataFrame({"t_h": t, "scenario": 0, "reward": np.where(t < 24, 2.0, 5.0),
                            "load_voltage": t % 12 == 0, "gen_q": t >= 20,
                            "branch_rating": False, "power_balance": t == 29,
                            "timestamp": pd.Timestamp("2019-05-01 00:00") + pd.to_timedelta(t, "h")})
    daily = plots.daily_violation_hours(metrics.sample(frac=1, random_state=2), 0)
    assert daily["hours"].tolist() == [24, 6]
    assert daily["load_voltage"].tolist() == [2, 1]
    assert daily["gen_q"].tolist() == [4, 6]
    assert daily["branch_rating"].tolist() == [0, 0]
    assert daily["power_balance"].tolist() == [0, 1]
    assert daily["reward_mean"].tolist() == [2.0, 5.0]
    assert daily["start"].tolist() == [pd.Timestamp("2019-05-01"), pd.Timestamp("2019-05-02")]


def test_daily_energy_days_start_at_their_first_timestamp():
    m = _metrics(50, scenarios=(0,))
    assert plots.daily_energy(m)["start"].tolist() == list(
        pd.date_range("2018-01-01", periods=3, freq="D"))
    assert "start" not in plots.daily_energy(m.drop(columns="timestamp"))


def test_voltage_quantiles_leave_blank_hours_out():
    buses = _buses(n_hours=48, n_bus=5, scenarios=(0, 1))
    buses.loc[(buses.scenario == 0) & (buses.t_h == 7), "vm_pu_3"] = np.nan
    buses.loc[buses.scenario == 0, "vm_pu_5"] = np.nan          # never seen: NaN, not an error
    q = plots.voltage_quantiles(buses, 0)
    assert q.index.tolist() == ["1", "2", "3", "4", "5"]
    one = buses[buses.scenario == 0]
    vm3 = one["vm_pu_3"].dropna().to_numpy()
    assert q.loc["3"].tolist() == [vm3.min(), np.median(vm3), vm3.max()]
    assert q.loc["5"].isna().all()


def test_the_heat_map_scale_follows_the_data_not_the_limits():
    rng = np.random.default_rng(5)
    vm = 1.0 + rng.uniform(-0.004, 0.003, (33, 1000))
    vm[0, 0] = 0.97                                      # one extreme value does not set it
    half = plots.colour_half_width(vm)
    assert 0.0035 < half < 0.0041
    assert plots.colour_half_width(np.full((3, 4), 1.0)) == 1e-3
    assert plots.colour_half_width(np.full((3, 4), np.nan)) == 1e-3


def test_laterals_break_the_profile_where_they_leave_the_main_feeder():
    ids = [str(b) for b in range(1, 34)]
    # the IEEE 33-bus feeder: 1-18 main, 19-22 from 2, 23-25 from 3, 26-33 from 6
    parent = {b: b - 1 for b in range(2, 34)}
    parent.update({19: 2, 23: 3, 26: 6})
    runs = plots._chains(ids, parent)
    assert [ids[r[0]] for r in runs] == ["1", "19", "23", "26"]
    assert plots._chains(ids, None) == [list(range(33))]
