"""What a run writes: column types and units, timestamps, the summary's keys, file modes, the policy."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import stat
import subprocess
import sys
import types
from datetime import date
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from twin import run as twin_run
from twin.build import build
from twin.components.reward import OUTPUTS as METRIC_OUTPUTS
from twin.recorder import _METRIC_KINDS, Recorder
from twin.scenario import ScenarioError, load_scenario, parse_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"
TABLES = ("metrics", "buses", "generators", "renewables", "branches")

# what the recorder decided, column by column (module docstring of twin.recorder)
INTS = {"t_h", "scenario", "hour_of_year", "n_violated", "n_vm_violations", "n_gen_q_violations",
        "n_branch_overloads", "n_iter", "n_clipped"}
FLAGS = {"converged", "load_voltage", "gen_q", "branch_rating", "power_balance"}


@pytest.fixture(scope="module")
def short33():
    return load_scenario(SCENARIOS / "short_33.yaml")


@pytest.fixture(scope="module")
def recorded(short33):
    tw = build(short33)
    tw.setup()
    rec = Recorder(tw, TABLES, 12)
    tw.run(12, [rec])
    return rec


@pytest.fixture(scope="module")
def run_folder(short33, tmp_path_factory):
    """A 30-hour run written as Parquet under umask 022, with its plots."""
    out = tmp_path_factory.mktemp("run") / "r"
    old = os.umask(0o022)
    try:
        sc = short33.replace(hours=30, outputs=dataclasses.replace(short33.outputs,
                                                                   format="parquet"))
        summary = twin_run.run_scenario(sc, out, progress=False, evaluate=False, plots=True,
                                        log=lambda s: None)
    finally:
        os.umask(old)
    return out, summary


def _expected_dtype(table: str, column: str):
    if column == "timestamp":
        return np.dtype("datetime64[ns]")
    if column in INTS:
        return np.dtype(np.int64)
    if column in FLAGS or (table == "generators" and column.startswith("in_service_")):
        return np.dtype(bool)
    return np.dtype(np.float64)


def test_every_metric_output_has_its_unit_and_type():
    assert set(_METRIC_KINDS) == set(METRIC_OUTPUTS)


@pytest.mark.parametrize("table", TABLES)
def test_column_types_are_what_the_recorder_decided(recorded, table):
    df = recorded.table(table)
    assert len(df) == 12
    wrong = {c: str(t) for c, t in df.dtypes.items() if t != _expected_dtype(table, c)}
    assert not wrong, wrong
    if table == "generators":
        assert df.filter(like="in_service_").shape[1] == recorded.twin.net.n_gen


def test_counts_and_flags_keep_their_values(recorded):
    m = recorded.table("metrics")
    classes = m[["load_voltage", "gen_q", "branch_rating", "power_balance"]].sum(axis=1)
    assert (m["n_violated"] == classes).all()
    assert (m["penalty"] == -10.0 * m["n_violated"]).all()
    assert m["n_iter"].min() >= 1 and m["converged"].all()


def test_the_costs_carry_their_unit_in_the_name(recorded):
    m = recorded.table("metrics")
    assert {"thermal_cost_usd_per_h", "renewable_cost_usd_per_h"} <= set(m.columns)
    assert not {"thermal_cost", "renewable_cost"} & set(m.columns)
    units = recorded.units("metrics")
    assert units["thermal_cost_usd_per_h"] == "$/h" and units["j_gen"] == "$/h"
    np.testing.assert_allclose(m["j_gen"], m["thermal_cost_usd_per_h"]
                               + m["renewable_cost_usd_per_h"], rtol=1e-12)


@pytest.mark.parametrize("table", TABLES)
def test_every_column_but_the_timestamp_has_a_unit(recorded, table):
    units = recorded.units(table)
    columns = set(recorded.table(table).columns) - {"timestamp"}
    assert set(units) == columns
    assert all(units.values()), {c: u for c, u in units.items() if not u}


def test_timestamps_run_hourly_from_the_configured_start(short33):
    sc = short33.replace(outputs=dataclasses.replace(short33.outputs,
                                                     start_date=date(2021, 3, 1)))
    tw = build(sc, seeds=[3, 4], start_hours=[4000, 8759])
    tw.setup()
    rec = Recorder(tw, ["metrics"], 5)
    tw.run(5, [rec])
    m = rec.table("metrics")
    for b, start in ((0, 4000), (1, 8759)):
        stamps = m.loc[m.scenario == b, "timestamp"]
        first = pd.Timestamp("2021-03-01") + pd.Timedelta(hours=start)
        assert stamps.tolist() == list(pd.date_range(first, periods=5, freq="h"))
    # the timestamp runs on into the next year where hour_of_year wraps to 0
    late = m[m.scenario == 1]
    assert late.hour_of_year.tolist() == [8759, 0, 1, 2, 3]
    assert late.timestamp.iloc[1] == pd.Timestamp("2022-03-01 00:00")   # 2021 has 365 days


def test_the_default_start_date_is_a_monday_of_a_365_day_year(short33):
    start = short33.outputs.start_date
    assert start == date(2018, 1, 1) and start.weekday() == 0


@pytest.mark.parametrize("value, ok", [("2019-01-01", True), ("'2019-06-30'", True),
                                       ("'2019-13-01'", False), ("2019-01-01 10:00:00", False),
                                       ("20", False)])
def test_start_date_is_read_as_a_date_and_bad_ones_are_named(value, ok):
    text = f"network: ieee33\nhours: 2\noutputs: {{start_date: {value}}}\n"
    import yaml
    raw = yaml.safe_load(text)
    if ok:
        sc = parse_scenario(raw)
        assert isinstance(sc.outputs.start_date, date)
        assert sc.outputs.start_date.isoformat() == value.strip("'")
    else:
        with pytest.raises(ScenarioError, match=r"outputs\.start_date: expected a date"):
            parse_scenario(raw)


def test_parquet_fields_carry_units_and_types_round_trip(run_folder):
    out, _ = run_folder
    for name in ("metrics", "buses", "generators", "renewables"):
        schema = pq.read_schema(out / f"{name}.parquet")
        df = pd.read_parquet(out / f"{name}.parquet")
        for f in schema:
            if f.name == "timestamp":
                assert str(f.type).startswith("timestamp")
                continue
            assert f.metadata and f.metadata.get(b"unit"), (name, f.name)
        wrong = {c: str(t) for c, t in df.dtypes.items() if t != _expected_dtype(name, c)}
        assert not wrong, (name, wrong)
    metrics = pq.read_schema(out / "metrics.parquet")
    unit = {f.name: f.metadata[b"unit"] for f in metrics if f.metadata}
    assert unit["p_load_mw"] == b"MW" and unit["vm_min_pu"] == b"p.u."
    assert unit["thermal_cost_usd_per_h"] == b"$/h" and unit["t_h"] == b"h"
    buses = pq.read_schema(out / "buses.parquet")
    assert buses.field("vm_pu_18").metadata == {b"unit": b"p.u."}


def test_csv_tables_have_the_timestamp(short33, tmp_path):
    sc = short33.replace(hours=3, outputs=dataclasses.replace(
        short33.outputs, format="csv", tables=("metrics",), start_date=date(2020, 1, 1)))
    twin_run.run_scenario(sc, tmp_path, progress=False, evaluate=False, plots=False,
                          log=lambda s: None)
    m = pd.read_csv(tmp_path / "metrics.csv", parse_dates=["timestamp"])
    first = pd.Timestamp("2020-01-01") + pd.Timedelta(hours=4000)   # a leap year: 14 June
    assert m.timestamp.tolist() == list(pd.date_range(first, periods=3, freq="h"))
    assert m.converged.dtype == bool and m.n_iter.dtype == np.int64


def test_events_with_commas_read_back_whole(tmp_path):
    # a controller's message names several constraint classes, comma-separated
    log = [(3.0, "gwo: violated: branch_rating, gen_q"), (4.5, 'fault "T1", out'), (5.0, "")]
    twin = types.SimpleNamespace(scheduler=types.SimpleNamespace(event_log=log))
    twin_run._write_events(tmp_path / "events.csv", twin)
    events = pd.read_csv(tmp_path / "events.csv")
    assert events.t_h.tolist() == [3.0, 4.5]
    assert events.event.tolist() == ["gwo: violated: branch_rating, gen_q", 'fault "T1", out']


def test_summary_energy_keys_and_versions(run_folder):
    out, summary = run_folder
    energy = json.loads((out / "summary.json").read_text())["energy_per_scenario"]
    assert set(energy) == {"load_mwh", "renewable_avail_mwh", "renewable_mwh", "curtailed_mwh",
                           "thermal_mwh", "loss_mwh", "grid_import_mwh", "grid_export_mwh"}
    m = pd.read_parquet(out / "metrics.parquet")
    assert energy["load_mwh"] == pytest.approx(m.p_load_mw.sum(), rel=1e-12)
    assert energy["loss_mwh"] == pytest.approx(m.p_loss_mw.sum(), rel=1e-12)
    versions = summary["versions"]
    for pkg in ("python", "twin", "numpy", "scipy", "numba", "pandas", "pyarrow", "simpy",
                "matplotlib", "gymnasium", "highspy"):
        assert versions.get(pkg), pkg
    assert "policy" not in summary                        # nominal has no policy file
    assert summary["scenario"]["outputs"]["start_date"] == date(2018, 1, 1)


def test_every_file_the_run_writes_is_mode_644(run_folder):
    out, _ = run_folder
    files = sorted(p for p in out.iterdir() if p.is_file())
    assert {p.suffix for p in files} >= {".parquet", ".json", ".csv", ".png"}
    modes = {p.name: oct(stat.S_IMODE(p.stat().st_mode)) for p in files}
    assert set(modes.values()) == {"0o644"}, modes


def test_the_run_writes_the_new_plots(run_folder):
    out, _ = run_folder
    names = {"voltage_heatmap.png", "voltage_profile.png", "daily_renewables.png",
             "generation_mix.png", "violations.png"}
    assert names <= {p.name for p in out.iterdir()}
    assert not (out / "reward.png").exists()


def test_a_ddpg_run_records_its_policy_file_and_hash(short33, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    from twin.controllers.ddpg.policyfile import POLICY_DIR

    sc = short33.replace(hours=2, controller=dataclasses.replace(short33.controller, name="ddpg"),
                         outputs=dataclasses.replace(short33.outputs, tables=("metrics",)))
    summary = twin_run.run_scenario(sc, tmp_path, progress=False, evaluate=False, plots=False,
                                    log=lambda s: None)
    policy = POLICY_DIR / "ieee33.safetensors"
    assert summary["policy"] == {"path": str(policy.resolve()),
                                 "sha256": hashlib.sha256(policy.read_bytes()).hexdigest(),
                                 "bytes": policy.stat().st_size}
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["policy"]["sha256"] == summary["policy"]["sha256"]
    assert written["versions"]["torch"] and written["versions"]["safetensors"]


def test_device_columns_carry_their_ports_units(tmp_path):
    sc = load_scenario(SCENARIOS / "battery_33.yaml")
    sc = sc.replace(hours=3, outputs=dataclasses.replace(sc.outputs, tables=("metrics", "devices"),
                                                         format="parquet"))
    twin_run.run_scenario(sc, tmp_path, progress=False, evaluate=False, plots=False,
                          log=lambda s: None)
    schema = pq.read_schema(tmp_path / "devices.parquet")
    unit = {f.name: f.metadata[b"unit"] for f in schema if f.metadata}
    assert unit["battery_e_mwh"] == b"MWh" and unit["battery_p_mw"] == b"MW"
    assert unit["battery_soc"] == b"1" and unit["t_h"] == b"h"
    df = pd.read_parquet(tmp_path / "devices.parquet")
    assert (df.filter(like="battery_").dtypes == np.float64).all()


def test_figures_drawn_beside_the_year_are_the_ones_drawn_here(short33, short_cli_runs,
                                                               tmp_path, monkeypatch):
    """With the protocol in a second process, that process draws a share of the figures: the
    same files, byte for byte, as a serial run draws (both as a user starts them: fresh
    processes, whose plotting state no earlier test has touched: ``short_cli_runs``); and where
    it fails, this process draws its share itself."""
    runs = short_cli_runs
    pngs = sorted(p.name for p in runs["serial"].glob("*.png"))
    assert len(pngs) == 5 and set(twin_run.BESIDE_FIGURES) < {p[:-4] for p in pngs}
    for name in pngs:
        assert (runs["beside"] / name).read_bytes() == (runs["serial"] / name).read_bytes(), name

    sc = short33.replace(hours=30, evaluation=dataclasses.replace(short33.evaluation,
                                                                  episodes=2, episode_hours=4))
    from twin import protocol

    monkeypatch.setattr(protocol.Beside, "draw", lambda self, *a: _Failed())
    twin_run.run_scenario(sc, tmp_path / "fallback", progress=False, plots=True, serial=False,
                          log=lambda s: None)
    assert sorted(p.name for p in (tmp_path / "fallback").glob("*.png")) == pngs


class _Failed:
    def get(self):
        return "error", "the second process died"


def test_exit_now_flushes_and_skips_the_teardown(tmp_path):
    """``python -m twin.run`` ends with :func:`twin.protocol.exit_now`: the output written so
    far arrives, the exit status is the one given, and what the interpreter's teardown would
    run (an atexit handler here) does not."""
    marker = tmp_path / "teardown-ran"
    code = ("import atexit, pathlib, sys\n"
            "from twin.protocol import exit_now\n"
            f"atexit.register(pathlib.Path({str(marker)!r}).touch)\n"
            "print('summary line', end='')\n"
            "sys.stderr.write('note')\n"
            "exit_now(3)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert (done.returncode, done.stdout, done.stderr) == (3, "summary line", "note")
    assert not marker.exists()


def test_the_second_process_draws_nothing_once_the_protocol_failed(tmp_path, monkeypatch):
    """The year's figures are handed to the second process when the year ends, queued behind
    the protocol; where the protocol failed, the run stops that process, so it draws none
    (no half-written file for the stop to leave behind)."""
    from twin import protocol

    monkeypatch.setattr(protocol, "_FAILED", ["ValueError: boom"])
    status, message = protocol._plots_worker({}, str(tmp_path), ["violations"], {})
    assert status == "error" and "ValueError: boom" in message
    assert list(tmp_path.iterdir()) == []


def test_exit_now_under_a_profiler_lets_it_write_its_data(tmp_path):
    """A profile of ``python -m twin.run`` (cProfile.run of the module) is still written: under
    a profiler exit_now leaves the teardown, where it writes, in place."""
    prof = tmp_path / "run.prof"
    code = ("import cProfile\n"
            "from twin.protocol import exit_now\n"
            f"cProfile.run('exit_now(0)', {str(prof)!r})\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert prof.stat().st_size > 0
