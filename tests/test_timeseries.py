"""The user's own time series (model timeseries): a year played from files equals the twin run
the files were written from, and every bad file is one message naming file, row and column."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from twin.build import build
from twin.components.base import HOURS_PER_YEAR, ComponentError
from twin.components.load import Load, rts79_profile
from twin.components.replay import ReplayWind
from twin.components.series_file import read_series
from twin.components.timeseries import TimeSeriesLoad, TimeSeriesSolar, TimeSeriesWind
from twin.components.reward import OUTPUTS
from twin.recorder import _METRIC_KINDS, Recorder
from twin.scenario import ModelSpec, ScenarioError, find_scenario, load_scenario
from twin.schema import FrozenMap

B, H = 60, 146
"""The year as a batch: row b plays hours b H .. b H + H - 1 (60 x 146 = 8760)."""
STARTS = [b * H for b in range(B)]
QUANTILE_COLUMNS = {"renewable_cost_usd_per_h", "j_gen", "r_gen", "reward", "objective"}
"""Metrics that read the quantiles, which the file's MW are divided by the rating for."""
STAMPS_2020 = pd.date_range("2020-01-01", periods=HOURS_PER_YEAR, freq="h")
"""The RTS-GMLC year's calendar (29 February in, 31 December out), as the replay's months."""


def play(scenario, starts=STARTS, hours=H):
    """Run ``scenario`` as a batch from ``starts``: its metrics and renewables, and the load."""
    tw = build(scenario, seeds=[scenario.seed] * len(starts), start_hours=starts)
    tw.setup()
    rec = Recorder(tw, ["metrics", "renewables"], hours)
    load = {"p": np.zeros((hours, len(starts), tw.net.n_bus)), "q": None}
    load["q"] = np.zeros_like(load["p"])

    def keep(t_h, out):
        load["p"][int(t_h)] = out["load"]["p_load_mw"]
        load["q"][int(t_h)] = out["load"]["q_load_mvar"]
    tw.run(hours, [rec, keep])
    return tw, rec, load


def year(arr):
    """(H, B, ...) of the batch to (8760, ...) in hour-of-year order."""
    return np.concatenate([arr[:, b] for b in range(arr.shape[1])])


def frame(values, columns, time="timestamp", stamps=STAMPS_2020):
    df = pd.DataFrame(values, columns=columns)
    if time == "timestamp":
        df.insert(0, "timestamp", stamps[:len(df)].strftime("%Y-%m-%d %H:%M"))
    else:
        df.insert(0, "hour", np.arange(len(df)))
    return df


def write_csv(df, path):
    """``df`` as CSV, each float as its repr: the shortest text that reads back to the same
    float (at most 17 digits; pandas' to_csv with float_format="%.17g" does the same, slower)."""
    lines = [",".join(df.columns)]
    lines += [",".join(map(str, row)) for row in df.itertuples(index=False)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    """year_33 on the RTS-GMLC replay, a year as a batch, and its series written as files."""
    folder = tmp_path_factory.mktemp("series")
    base = load_scenario(find_scenario("year_33")).replace(
        load=ModelSpec("replay"), wind=ModelSpec("replay"), solar=ModelSpec("replay"))
    tw, rec, load = play(base)
    names = list(tw.net.gens.name)
    wind = [names[i] for i in tw.index["wind"]]
    pv = [names[i] for i in tw.index["pv"]]
    buses = [str(int(b)) for b in tw.net.bus_id]
    table = rec.table("renewables")
    series = {}
    for key, units in (("wind", wind), ("pv", pv)):
        # the renewables table is hour-major with the scenarios inside; to the year's order
        cols = table[[f"p_avail_mw_{u}" for u in units]].to_numpy().reshape(H, B, len(units))
        series[key] = (year(cols), units)
    series["p"] = (year(load["p"]), buses)
    series["q"] = (year(load["q"]), buses)
    files = {}
    for key, (values, cols) in series.items():
        df = frame(values, cols)
        files[key] = write_csv(df, folder / f"{key}.csv")
        df.assign(timestamp=STAMPS_2020).to_parquet(folder / f"{key}.parquet", index=False)
    return {"base": base, "twin": tw, "rec": rec, "load": load, "series": series,
            "files": files, "folder": folder}


def timeseries_scenario(replayed, suffix=".csv", **extra):
    f = {k: str(v.with_suffix(suffix)) for k, v in replayed["files"].items()}
    return replayed["base"].replace(
        load=ModelSpec("timeseries", FrozenMap({"path": f["p"], "q_path": f["q"]})),
        wind=ModelSpec("timeseries", FrozenMap({"path": f["wind"], **extra})),
        solar=ModelSpec("timeseries", FrozenMap({"path": f["pv"], **extra})))


def test_a_year_from_the_files_equals_the_replayed_year(replayed):
    """Every metric of the year, played from CSV files of the replay's MW, equals the replayed
    year: bit for bit, but for the five that read the quantiles (to 1e-14, measured 5e-16: the
    file's MW are divided by the rating for them, the replay multiplies its per-unit values)."""
    tw, rec, load = play(timeseries_scenario(replayed))
    src = replayed["rec"]
    for port in OUTPUTS:
        col = _METRIC_KINDS[port][0]                    # the metrics table's column of the port
        a, b = src.arrays[("metrics", col)], rec.arrays[("metrics", col)]
        if col in QUANTILE_COLUMNS:
            np.testing.assert_allclose(b, a, rtol=1e-14, atol=1e-15, err_msg=col)  # ~5e-16
        else:
            np.testing.assert_array_equal(b, a, err_msg=col)
    for key in src.arrays:
        if key[0] == "renewables":
            np.testing.assert_array_equal(rec.arrays[key], src.arrays[key], err_msg=str(key))
    np.testing.assert_array_equal(load["p"], replayed["load"]["p"])
    np.testing.assert_array_equal(load["q"], replayed["load"]["q"])
    assert not np.all(src.arrays[("metrics", "renewable_cost_usd_per_h")] == 0)   # quantiles mattered


def components(scenario, starts=(0,)):
    tw = build(scenario, seeds=[0] * len(starts), start_hours=list(starts))
    tw.setup()
    return {k: tw.components[k] for k in ("load", "wind", "solar")}


def step_outputs(comps, hours):
    """Each component's outputs hour by hour: {(name, port): (hours, B, ...)}."""
    out: dict = {}
    for t in range(hours):
        for name, c in comps.items():
            if t:
                c.do_step(t, 1.0)
            for port, v in c.outputs().items():
                out.setdefault((name, port), []).append(np.array(v))
    return {k: np.stack(v) for k, v in out.items()}


def test_parquet_gives_the_csv_outputs_bit_for_bit(replayed):
    hours = 300
    a = step_outputs(components(timeseries_scenario(replayed), [0, 5000]), hours)
    b = step_outputs(components(timeseries_scenario(replayed, ".parquet"), [0, 5000]), hours)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=str(k))


def test_megawatt_and_per_unit_files_give_the_same_outputs(replayed, tmp_path):
    tw = replayed["twin"]
    gens = tw.net.gens
    files = {}
    for key, kind in (("wind", "wind"), ("pv", "pv")):
        values, cols = replayed["series"][key]
        rated = gens.p_max_mw[tw.index[kind]]
        files[key] = write_csv(frame(values / rated, cols), tmp_path / f"{key}_pu.csv")
    peak_p, peak_q = tw.net.p_load_mw, tw.net.q_load_mvar
    for key, peak in (("p", peak_p), ("q", peak_q)):
        values, cols = replayed["series"][key]
        with np.errstate(invalid="ignore", divide="ignore"):
            pu = np.where(peak > 0, values / peak, 0.0)
        files[key] = write_csv(frame(pu, cols), tmp_path / f"{key}_pu.csv")
    pu_scenario = replayed["base"].replace(
        load=ModelSpec("timeseries", FrozenMap({"path": str(files["p"]),
                                                "q_path": str(files["q"]), "unit": "pu"})),
        wind=ModelSpec("timeseries", FrozenMap({"path": str(files["wind"]), "unit": "pu"})),
        solar=ModelSpec("timeseries", FrozenMap({"path": str(files["pv"]), "unit": "pu"})))
    hours = 400
    mw = step_outputs(components(timeseries_scenario(replayed), [0, 4000]), hours)
    pu = step_outputs(components(pu_scenario, [0, 4000]), hours)
    for k in mw:
        # the per-unit file is the MW over the rating, played times the rating: 1 rounding
        np.testing.assert_allclose(pu[k], mw[k], rtol=1e-14, atol=1e-14, err_msg=str(k))
    assert mw[("wind", "p_avail_mw")].max() > 0 and mw[("load", "q_load_mvar")].max() > 0


def test_timestamp_and_hour_columns_give_the_same_outputs(replayed, tmp_path):
    """A 2019 timestamp column (no leap day: the months of the hour column's 365-day year)
    and an hour column give the same hours and quantiles, bit for bit."""
    stamps = pd.date_range("2019-01-01", periods=HOURS_PER_YEAR, freq="h")
    values, cols = replayed["series"]["pv"]
    by_stamp = write_csv(frame(values, cols, stamps=stamps), tmp_path / "stamp.csv")
    by_hour = write_csv(frame(values, cols, time="hour"), tmp_path / "hour.csv")
    rated = [1.0] * len(cols)
    a = TimeSeriesSolar("solar", rated, path=str(by_stamp), names=cols, unit="MW")
    b = TimeSeriesSolar("solar", rated, path=str(by_hour), names=cols, unit="MW", time="hour")
    np.testing.assert_array_equal(a.series.month, b.series.month)
    np.testing.assert_array_equal(a.series.hour_of_day, b.series.hour_of_day)
    starts = [0, 1416, 8700]                      # 1416: 1 March 00:00 in a year without 29 Feb
    a.setup(starts, [0] * 3)
    b.setup(starts, [0] * 3)
    for t in range(0, 200, 7):
        a.do_step(t, 1.0)
        b.do_step(t, 1.0)
        for port in ("p_avail_mw", "p_quantiles_mw"):
            np.testing.assert_array_equal(a.outputs()[port], b.outputs()[port])
    assert b.series.month[1416] == 2 and b.series.hour_of_day[1416] == 0


def test_quantiles_follow_the_replay_rule_or_the_value(replayed):
    """month_hour: the replay's quantile table (its months are the 2020 timestamps'); value:
    the hour's value in every quantile."""
    tw = replayed["twin"]
    units = tw.index["wind"]
    rated = tw.net.gens.p_max_mw[units]
    path = str(replayed["files"]["wind"])
    names = [tw.net.gens.name[i] for i in units]
    mine = TimeSeriesWind("wind", rated, path=path, names=names)
    point = TimeSeriesWind("wind", rated, path=path, names=names, quantiles="value",
                           n_quantiles=5)
    replay = ReplayWind("wind", rated)
    for c in (mine, point, replay):
        c.setup([7, 2000, 8759], [0] * 3)
    for t in range(0, 48, 5):
        for c in (mine, point, replay):
            c.do_step(t, 1.0)
        np.testing.assert_allclose(mine.outputs()["p_quantiles_mw"],
                                   replay.outputs()["p_quantiles_mw"], rtol=1e-13, atol=1e-13)
        p = point.outputs()["p_avail_mw"]
        np.testing.assert_array_equal(point.outputs()["p_quantiles_mw"],
                                      np.repeat(p[:, :, None], 5, axis=2))


def test_rows_play_their_own_start_hours_and_wrap_at_the_year(replayed):
    """A batch plays the same file in every row from the row's own start hour; a year's file
    wraps around at its end; a row alone equals the same row in the batch."""
    values, cols = replayed["series"]["wind"]
    path = str(replayed["files"]["wind"])
    rated = np.full(len(cols), 100.0)
    batch = TimeSeriesWind("wind", rated, path=path, names=cols)
    alone = TimeSeriesWind("wind", rated, path=path, names=cols)
    starts = [8750, 0, 4321]
    batch.setup(starts, [0, 1, 2])
    alone.setup([8750], [0])
    for t in range(30):
        if t:
            batch.do_step(t, 1.0)
            alone.do_step(t, 1.0)
        for b, s in enumerate(starts):
            row = (s + t) % HOURS_PER_YEAR
            np.testing.assert_array_equal(batch.outputs()["p_avail_mw"][b], values[row])
        np.testing.assert_array_equal(alone.outputs()["p_quantiles_mw"][0],
                                      batch.outputs()["p_quantiles_mw"][0])
    # no state but the position, which is t: a state round trip changes nothing
    state = batch.get_state()
    assert set(state) == {"rngs"}
    batch.set_state(state)
    batch.do_step(30, 1.0)
    np.testing.assert_array_equal(batch.outputs()["p_avail_mw"][1], values[30])


def test_a_unit_out_of_service_delivers_nothing(replayed):
    values, cols = replayed["series"]["wind"]
    unit = TimeSeriesWind("wind", np.full(len(cols), 100.0), path=str(replayed["files"]["wind"]),
                          names=cols)
    unit.setup([100], [0])
    down = np.ones(len(cols), dtype=bool)
    down[2] = False
    unit.set_inputs({"available": down})
    unit.do_step(1, 1.0)
    out = unit.outputs()
    assert out["p_avail_mw"][0, 2] == 0 and np.all(out["p_quantiles_mw"][0, 2] == 0)
    np.testing.assert_array_equal(out["p_avail_mw"][0, down], values[101, down])


# -- load -------------------------------------------------------------------------------------
def test_per_unit_load_equals_the_load_model_and_q_follows_the_power_factor(tmp_path):
    """A per-unit file of the RTS-79 profile at every bus is the rts79 Load bit for bit; a MW
    file without Q gets Q = P / p_peak x q_peak."""
    p_peak = np.array([0.0, 0.1, 0.09, 0.12])
    q_peak = np.array([0.0, 0.06, 0.04, 0.08])
    prof = rts79_profile()
    cols = ["B2", "3", "b4"]                              # bus 1 has no load: no column
    pu = write_csv(frame(np.tile(prof[:, None], 3), cols, time="hour"), tmp_path / "pu.csv")
    mw = write_csv(frame(prof[:, None] * p_peak[1:], cols, time="hour"), tmp_path / "mw.csv")
    names = ["1", "2", "3", "4"]
    ts = TimeSeriesLoad("load", p_peak, q_peak, path=str(pu), unit="pu", names=names)
    by_mw = TimeSeriesLoad("load", p_peak, q_peak, path=str(mw), names=names)
    ref = Load("load", p_peak, q_peak)
    for c in (ts, by_mw, ref):
        c.setup([0, 8441], [1, 2])
    for t in range(0, 60, 3):
        for c in (ts, by_mw, ref):
            c.do_step(t, 1.0)
        for port in ("p_load_mw", "q_load_mvar"):
            np.testing.assert_array_equal(ts.outputs()[port], ref.outputs()[port])
        np.testing.assert_allclose(by_mw.outputs()["q_load_mvar"], ref.outputs()["q_load_mvar"],
                                   rtol=1e-15, atol=0)
        np.testing.assert_allclose(ts.outputs()["load_pu"], ref.outputs()["load_pu"],
                                   rtol=1e-15)
    assert ts.outputs()["p_load_mw"][:, 0].tolist() == [0.0, 0.0]   # bus 1: no peak, no load


# -- bad files -----------------------------------------------------------------------------------
UNITS = ["W1", "W2"]


def wind(tmp_path, text, name="w.csv", **kw):
    path = tmp_path / name
    path.write_text(text)
    kw = {"names": UNITS, **kw}
    return TimeSeriesWind("wind", [10.0, 10.0], path=name, base_dir=tmp_path, **kw)


def good_rows(n=24, start=0):
    return "".join(f"{h},{(h % 5) / 2:g},1\n" for h in range(start, start + n))


@pytest.mark.parametrize("text, kw, message", [
    ("hour,W1\n" + "".join(f"{h},1\n" for h in range(24)), {},
     r"w\.csv: no column for wind unit\(s\) W2"),
    ("hour,W1,W22\n" + good_rows(), {},
     r"w\.csv: column 'W22' is no wind unit of the network \(did you mean 'W2'\?\); wind "
     r"units: W1, W2"),
    ("hour,W1,W2\n" + good_rows(3) + "3,abc,1\n" + good_rows(3, 4), {},
     r"w\.csv: line 5 \(hour 3\), column W1: 'abc' is not a number"),
    ("hour,W1,W2\n" + good_rows(3) + "3,__import__('os'),1\n", {},
     r"line 5 \(hour 3\), column W1: \"__import__\('os'\)\" is not a number"),
    ("hour,W1,W2\n" + good_rows(2) + "2,,1\n3,nan,1\n", {},
     r"line 4 \(hour 2\), column W1: no value \(empty or NaN\); line 5 \(hour 3\), column W1"),
    ("hour,W1,W2\n0,1,1\n1,1,1\n3,1,1\n", {},
     r"line 4 \(hour 2\): hour 3 after hour 1: a gap of 1 hour\(s\)"),
    ("hour,W1,W2\n" + good_rows(5) + "5,-0.5,1\n", {},
     r"w\.csv: line 7 \(hour 5\), column W1: -0.5 is negative"),
    ("hour,W1,W2\n" + good_rows(5) + "5,10.5,1\n", {},
     r"line 7 \(hour 5\), column W1: 10.5 is above the unit's rating, 10 MW"),
    ("hour,W1,W2\n" + good_rows(5) + "5,0.5,1.25\n", {"unit": "pu"},
     r"line 7 \(hour 5\), column W2: 1.25 is above 1 p.u. \(the rating\)"),
    ("hour,W1,W2\n" + good_rows(8761), {},
     r"w\.csv: 8761 rows, more than a year of 8760 hours"),
    ("hour,W1,W2\n" + good_rows(24), {"run_hours": (10, 20)},
     r"w\.csv: 24 rows \(hours of year 0\.\.23\), but the run plays hours 10\.\.29"),
    ("timestamp,W1,W2\n2019-01-01 00:00,1,1\n2019-01-01 01:00,1,1\n2019-01-01 01:00,1,1\n", {},
     r"line 4 \(hour 2\): 2019-01-01 01:00 again \(a duplicate\)"),
    ("timestamp,W1,W2\n2019-01-01 00:00,1,1\n2019-01-01 02:00,1,1\n2019-01-01 01:00,1,1\n", {},
     r"line 4 \(hour 2\): 2019-01-01 01:00 after 2019-01-01 02:00: rows must be in time order"),
    ("timestamp,W1,W2\n2019-01-01 00:00,1,1\n2019-01-01 00:30,1,1\n", {},
     r"line 3 \(hour 1\): 2019-01-01 00:30 after 2019-01-01 00:00: rows are hourly"),
    ("timestamp,W1,W2\n2019-01-01 00:00,1,1\n1 Jan 2019,1,1\n", {},
     r"line 3 \(hour 1\), column timestamp: '1 Jan 2019' is not a timestamp"),
    ("hour,W1,W2\n" + good_rows(), {"unit": "kW"}, r"unit: 'kW' is not known; known: MW, pu"),
    ("hour,W1,W2\n" + good_rows(), {"quantiles": "hourly"}, r"quantiles: 'hourly' is not known"),
    ("time,W1,W2\n" + good_rows(), {},
     r"w\.csv: no time column 'hour' \(0, 1, 2, \.\.\.\) or 'timestamp' \(hourly\); columns: "
     r"time, W1, W2"),
    ("hour;W1;W2\n0;1;1\n", {}, r"separated by ';'"),
    ("hour,W1,W1\n" + good_rows(), {}, r"column\(s\) W1 given more than once"),
    ("hour,a,b,c\n0,1,1,1\n", {"columns": "position"},
     r"w\.csv: 3 value columns for 2 wind units"),
    ("hour,W1,W2\n2,1,1\n3,1,1\n", {}, r"the hour column starts at 2; it counts the rows from 0"),
])
def test_a_bad_file_is_named_with_its_row_and_column(tmp_path, text, kw, message):
    with pytest.raises(ValueError, match=message):
        wind(tmp_path, text, **kw)


def test_a_missing_or_unreadable_file_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"path: nope\.csv: no file '.*nope\.csv'"):
        TimeSeriesWind("wind", [1.0], path="nope.csv", base_dir=tmp_path)
    with pytest.raises(ValueError, match=r"twin reads \.csv and \.parquet files, not \.xlsx"):
        TimeSeriesWind("wind", [1.0], path="w.xlsx", base_dir=tmp_path)
    (tmp_path / "bad.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(ValueError, match=r"bad\.parquet: cannot be read as PARQUET"):
        TimeSeriesWind("wind", [1.0], path="bad.parquet", base_dir=tmp_path)
    (tmp_path / "latin.csv").write_bytes("hour,W1\n0,\xe91\n".encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin\.csv: cannot be read as CSV"):
        TimeSeriesWind("wind", [1.0], path="latin.csv", base_dir=tmp_path)
    with pytest.raises(ValueError, match=r"^path: give the file of the series"):
        TimeSeriesWind("wind", [1.0])


def test_load_files_checks(tmp_path):
    p_peak, q_peak, names = [0.0, 1.0, 2.0], [0.0, 0.5, 1.0], ["1", "2", "3"]
    (tmp_path / "p.csv").write_text("hour,2,B3\n" + "".join(f"{h},0.5,1\n" for h in range(48)))
    (tmp_path / "q.csv").write_text("hour,2,3\n" + "".join(f"{h},-0.1,1\n" for h in range(24)))
    (tmp_path / "q48.csv").write_text("hour,2,3\n" + "".join(f"{h},-0.1,1\n" for h in range(48)))
    (tmp_path / "neg.csv").write_text("hour,2,3\n0,0.5,1\n1,-0.5,1\n")
    (tmp_path / "one.csv").write_text("hour,1,2,3\n0,0.5,0.5,0.5\n")
    (tmp_path / "two.csv").write_text("hour,2\n0,0.5\n")
    (tmp_path / "both.csv").write_text("hour,2,B2,3\n0,0.5,0.5,1\n")

    def load(**kw):
        return TimeSeriesLoad("load", p_peak, q_peak, names=names, base_dir=tmp_path, **kw)
    ok = load(path="p.csv")                                    # bus 1: no peak, no column
    ok.setup([0], [0])
    np.testing.assert_array_equal(ok.outputs()["q_load_mvar"], [[0.0, 0.25, 0.5]])
    with pytest.raises(ValueError, match=r"q_path: 24 rows, but path has 48"):
        load(path="p.csv", q_path="q.csv")
    signed = load(path="p.csv", q_path="q48.csv", run_hours=(0, 48))   # Q may be negative
    signed.setup([47], [0])
    np.testing.assert_array_equal(signed.outputs()["q_load_mvar"], [[0.0, -0.1, 1.0]])
    with pytest.raises(ValueError, match=r"path: neg\.csv: line 3 \(hour 1\), column 2: -0\.5 is "
                                         r"negative"):
        load(path="neg.csv")
    with pytest.raises(ValueError, match=r"bus 1 has no peak load, so a per-unit column"):
        load(path="one.csv", unit="pu")
    with pytest.raises(ValueError, match=r"path: two\.csv: no column for bus\(s\) 3"):
        load(path="two.csv")
    with pytest.raises(ValueError, match=r"both\.csv: columns '2' and 'B2' both give bus 2"):
        load(path="both.csv")
    with pytest.raises(ValueError, match=r"run plays hours 0\.\.48"):
        load(path="p.csv", run_hours=(0, 49))


# -- scenarios ------------------------------------------------------------------------------------
SCENARIO = """\
name: mine
network: ieee33
hours: 24
load: {model: timeseries, path: data/p.csv}
wind: {model: timeseries, path: data/w.csv, unit: MW}
solar: {model: timeseries, path: data/s.csv, unit: pu, quantiles: value}
"""


def user_files(folder: Path, net_units=5) -> None:
    data = folder / "data"
    data.mkdir()
    rows = range(48)
    data.joinpath("p.csv").write_text(
        "hour," + ",".join(f"B{b}" for b in range(2, 34)) + "\n"
        + "".join(f"{h}," + ",".join([str(load_mw(h))] * 32) + "\n" for h in rows))
    for name, prefix in (("w.csv", "W"), ("s.csv", "S")):
        data.joinpath(name).write_text(
            "hour," + ",".join(f"{prefix}{i}" for i in range(1, net_units + 1)) + "\n"
            + "".join(f"{h}," + ",".join([str(0.25 + 0.01 * (h % 24))] * net_units) + "\n"
                      for h in rows))


def load_mw(h: int) -> float:
    return 0.05 + 0.001 * (h % 7)


def test_a_scenario_reads_its_files_against_its_folder(tmp_path):
    user_files(tmp_path)
    path = tmp_path / "mine.yaml"
    path.write_text(SCENARIO)
    sc = load_scenario(path)
    tw = build(sc)
    tw.setup()
    tw.run(24)
    out = tw.components["solar"].outputs()
    assert np.all(out["p_quantiles_mw"] == out["p_avail_mw"][..., None])
    np.testing.assert_array_equal(tw.components["load"].outputs()["p_load_mw"][0, 1:],
                                  np.full(32, load_mw(23)))          # the last hour run
    with pytest.raises(ScenarioError) as err:                 # 48 rows do not hold 40..63
        build(sc.replace(start_hour=40))
    assert re.search(r"wind: path: data/w\.csv: 48 rows .* the run plays hours 40\.\.63",
                     str(err.value))


def test_scenario_problems_are_listed_together(tmp_path):
    user_files(tmp_path)
    path = tmp_path / "bad.yaml"
    path.write_text(SCENARIO.replace("unit: MW", "unit: kW").replace("quantiles: value",
                                                                      "quantile: value")
                    .replace("data/p.csv", "data/none.csv"))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert "solar.quantile: unknown key (did you mean 'quantiles'?)" in msg
    fine = path.read_text().replace("quantile: value", "quantiles: valu").replace(
        "data/s.csv", "data/gone.parquet")
    path.write_text(fine)
    with pytest.raises(ScenarioError) as err:
        build(load_scenario(path))
    msg = str(err.value)
    assert "3 problems" in msg              # one per section; solar: its option and its file
    assert "load: path: data/none.csv: no file" in msg
    assert "wind: unit: 'kW' is not known; known: MW, pu" in msg
    assert re.search(r"solar: quantiles: 'valu' is not known \(did you mean 'value'\?\); "
                     r"known: month_hour, value; path: data/gone\.parquet: no file", msg)


def test_read_series_is_cached_per_version_of_the_file(tmp_path):
    f = tmp_path / "w.csv"
    f.write_text("hour,W1\n0,1\n1,2\n")
    first = read_series(str(f))
    assert read_series(str(f)) is first
    f.write_text("hour,W1\n0,1\n1,2\n2,3\n")
    assert read_series(str(f)).rows == 3


def test_a_twin_resumed_from_a_saved_state_continues_the_same(tmp_path):
    """The series components keep no state but the hour: a saved twin continues exactly."""
    user_files(tmp_path)
    path = tmp_path / "mine.yaml"
    path.write_text(SCENARIO.replace("hours: 24", "hours: 30"))
    sc = load_scenario(path)
    whole = build(sc)
    whole.setup()
    rec = Recorder(whole, ["metrics"], 30)
    whole.run(20, [rec])
    saved = whole.scheduler.get_state()
    whole.run(10, [rec])
    again = build(sc)
    again.setup()
    again.scheduler.set_state(saved)
    tail = Recorder(again, ["metrics"], 10, t0_h=20)
    again.run(10, [tail])
    for col in ("reward", "p_load_mw", "p_renewable_avail_mw", "renewable_cost_usd_per_h"):
        np.testing.assert_array_equal(tail.arrays[("metrics", col)],
                                      rec.arrays[("metrics", col)][20:], err_msg=col)


def test_offsets_are_compared_in_utc_and_many_problems_are_counted(tmp_path):
    """Across a change of daylight saving time (+01:00 to +02:00) the hours are consecutive;
    a column of bad cells lists eight and counts the rest."""
    text = ("timestamp,W1,W2\n2019-03-31T00:00+01:00,1,1\n2019-03-31T01:00+01:00,2,1\n"
            "2019-03-31T03:00+02:00,3,1\n2019-03-31T04:00+02:00,4,1\n")
    unit = wind(tmp_path, text)
    assert unit.series.hour_of_day.tolist() == [23, 0, 1, 2]          # UTC
    np.testing.assert_array_equal(unit.series.values[:, 0], [1, 2, 3, 4])
    bad = "hour,W1,W2\n" + "".join(f"{h},x{h},1\n" for h in range(20))
    with pytest.raises(ValueError, match=r"line 9 \(hour 7\), column W1: 'x7' is not a number; "
                                         r"\.\.\. and 12 more like these$"):
        wind(tmp_path, bad, name="bad.csv")


def test_a_row_that_starts_after_a_short_file_is_refused_at_setup(tmp_path):
    unit = wind(tmp_path, "hour,W1,W2\n" + good_rows(24))
    unit.setup([3, 20], [0, 1])       # rows within the data
    assert unit.outputs()["p_avail_mw"][1, 0] == (20 % 5) / 2
    unit.do_step(3, 1.0)
    with pytest.raises(ComponentError, match=r"hour of year 24 is beyond the 24 rows of w\.csv"):
        unit.do_step(4, 1.0)          # a run past the end (the build refuses it for the year)
    with pytest.raises(ValueError, match=r"scenario 1 starts at hour of year 30, after the 24 "
                                         r"rows of w\.csv"):
        unit.setup([3, 30], [0, 1])


def test_columns_by_position_read_the_value_columns_in_order(tmp_path):
    by_name = wind(tmp_path, "hour,W2,W1\n0,1,2\n1,3,4\n")              # named: any order
    by_place = wind(tmp_path, "hour,first,second\n0,2,1\n1,4,3\n", name="p.csv",
                    columns="position")
    for unit in (by_name, by_place):
        unit.setup([1], [0])
    np.testing.assert_array_equal(by_name.outputs()["p_avail_mw"], [[4.0, 3.0]])
    np.testing.assert_array_equal(by_place.outputs()["p_avail_mw"], [[4.0, 3.0]])
