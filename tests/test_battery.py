"""The battery (twin.components.battery) on 33 buses: energy balance, limits, its rule's effect,
its checkpoint, and bad parameters named by key path."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import yaml

from twin.build import build
from twin.run import main
from twin.scenario import load_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"
HOURS = 400


def run(path, hours=HOURS):
    twin = build(load_scenario(path, hours=hours))
    twin.setup()
    seen = []
    twin.run(hours, [lambda t, o: seen.append({n: dict(v) for n, v in o.items()})])
    return twin, seen


@pytest.fixture(scope="module")
def runs():
    return run(SCENARIOS / "battery_33.yaml"), run(SCENARIOS / "year_33.yaml")


def series(seen, comp, port):
    return np.array([h[comp][port][0] for h in seen])


def test_the_battery_closes_its_energy_balance_and_keeps_its_limits(runs):
    (twin, seen), _ = runs
    bat = twin.components["battery"]
    e = np.concatenate([[bat.e_initial_mwh], series(seen, "battery", "e_mwh")])
    c, d = series(seen, "battery", "p_charge_mw"), series(seen, "battery", "p_discharge_mw")
    sd = series(seen, "battery", "self_discharge_mw")
    # stored energy change = charge x eta_c - discharge / eta_d - self-discharge (dt_h = 1)
    hourly = np.diff(e) - (bat.eta_charge * c - d / bat.eta_discharge - sd)
    assert np.abs(hourly).max() < 1e-9
    assert abs(hourly.sum()) < 1e-6
    assert bat.summary()["balance_residual_mwh"] < 1e-6
    soc = series(seen, "battery", "soc")
    assert soc.min() >= 0.1 - 1e-12 and soc.max() <= 0.9 + 1e-12
    assert soc.max() - soc.min() > 0.5                   # it does cycle
    assert c.max() <= bat.p_charge_max_mw + 1e-12 and d.max() <= bat.p_discharge_max_mw + 1e-12
    assert not np.any((c > 0) & (d > 0))
    p, q = series(seen, "battery", "p_mw"), series(seen, "battery", "q_mvar")
    assert np.all(p ** 2 + q ** 2 <= bat.s_max_mva ** 2 + 1e-12)
    # the grid took the injection: its balance closes with it
    assert np.all(series(seen, "grid", "converged"))
    assert np.abs(series(seen, "grid", "balance_error_mw")).max() < 1e-6


def test_the_rule_lowers_export_and_the_import_peak(runs):
    (_, with_b), (_, without) = runs
    slack_b, slack_0 = series(with_b, "grid", "slack_p_mw"), series(without, "grid", "slack_p_mw")
    def export(s):
        return np.maximum(-s, 0).sum()
    assert export(slack_b) < export(slack_0) - 1.0       # charges from what was exported
    assert slack_b.max() < slack_0.max() - 0.1           # discharges at the import peak
    d = series(with_b, "battery", "p_discharge_mw") > 0
    assert d.any() and np.all(slack_b[d] < slack_0[d])   # every discharge hour imports less
    np.testing.assert_array_equal(series(with_b, "metrics", "p_load_mw"),
                                  series(without, "metrics", "p_load_mw"))


def test_the_battery_state_is_in_the_checkpoint(tmp_path):
    from twin.checkpoint import load_state, save_state
    scenario = load_scenario(SCENARIOS / "battery_33.yaml", hours=96)
    whole = build(scenario)
    whole.setup()
    whole.run(96)
    first = build(scenario)
    first.setup()
    first.run(48)
    save_state(tmp_path / "checkpoint", first.scheduler.get_state())
    second = build(scenario)
    second.setup()
    second.scheduler.set_state(load_state(tmp_path / "checkpoint"))
    second.run(48)
    for port, value in whole.components["battery"].outputs().items():
        np.testing.assert_array_equal(second.components["battery"].outputs()[port], value)
    assert second.components["battery"].summary() == whole.components["battery"].summary()


@pytest.mark.parametrize("param, value, path", [
    ("bus", 99, "plant.components.battery.params.bus: no bus 99 in"),
    ("e_max_mwh", -2.0, "plant.components.battery.params.e_max_mwh: must be > 0, got -2.0"),
])
def test_bad_battery_parameters_are_one_message_and_write_nothing(tmp_path, capsys, param,
                                                                  value, path):
    data = yaml.safe_load((SCENARIOS / "battery_33.yaml").read_text())
    data["plant"]["components"]["battery"]["params"][param] = value
    data["hours"] = 24
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    rc = main([str(bad), "--out", str(out), "--quiet", "--no-eval"])
    err = capsys.readouterr().err
    problems = [line[4:] for line in err.splitlines() if line.startswith("  - ")]
    assert rc == 2 and not out.exists(), err
    assert len(problems) == 1 and problems[0].startswith(path), problems


def test_a_controller_that_does_not_set_the_battery_leaves_it_to_its_rule(runs):
    """nominal (storage off) sets nothing: the stage sends NaN, and the battery does what it
    does with no controller wired to it at all, bit for bit."""
    from twin.scheduler import Scheduler
    (twin, seen), _ = runs
    assert np.all(np.isnan(series(seen, "controller", "battery.p_set_mw")))
    fresh = build(load_scenario(SCENARIOS / "battery_33.yaml", hours=HOURS))
    cons = [c for c in fresh.scheduler.connections
            if not (c.dst == "battery" and c.dst_port in ("p_set_mw", "q_set_mvar"))]
    alone = Scheduler(list(fresh.scheduler.components.values()), cons,
                      events=fresh.scheduler.events, external=fresh.scheduler.external)
    alone.setup(fresh.start_hours, fresh.seeds)
    bare = []
    alone.run(HOURS, [lambda t, o: bare.append(dict(o["battery"]))])
    for hour, outputs in enumerate(bare):
        for port, value in outputs.items():
            np.testing.assert_array_equal(seen[hour]["battery"][port], value)


def test_nominal_with_storage_sets_the_battery_inside_its_window(runs):
    (_, own), _ = runs
    scenario = load_scenario(SCENARIOS / "battery_33.yaml", hours=HOURS)
    scenario = scenario.replace(controller=type(scenario.controller)("nominal",
                                                                     {"storage": True}))
    twin, seen = run_twin(scenario)
    obs = twin.components["controller"].last_observation
    assert set(obs.devices["battery"]) == {"soc", "e_mwh", "p_lo_mw", "p_hi_mw", "at_bus"}
    request = series(seen, "controller", "battery.p_set_mw")
    p = series(seen, "battery", "p_mw")
    lo = np.concatenate([[-np.inf], series(seen, "battery", "p_lo_mw")[:-1]])
    hi = np.concatenate([[np.inf], series(seen, "battery", "p_hi_mw")[:-1]])
    assert np.all(np.isfinite(request))
    np.testing.assert_allclose(p, np.clip(request, lo, hi), atol=1e-12)
    assert np.all(request >= lo - 1e-12) and np.all(request <= hi + 1e-12)   # it used the window
    assert twin.components["battery"].summary()["balance_residual_mwh"] < 1e-6
    soc = series(seen, "battery", "soc")
    assert soc.min() >= 0.1 - 1e-12 and soc.max() <= 0.9 + 1e-12
    # storage first: the thermal units serve less than under the battery's own rule
    assert (series(seen, "metrics", "p_thermal_mw").sum()
            < series(own, "metrics", "p_thermal_mw").sum() - 1.0)


def run_twin(scenario):
    twin = build(scenario)
    twin.setup()
    seen = []
    twin.run(scenario.hours, [lambda t, o: seen.append({n: dict(v) for n, v in o.items()})])
    return twin, seen


@pytest.mark.skipif(importlib.util.find_spec("highspy") is None,
                    reason="highspy is not installed")
def test_lqp_with_storage_sets_the_battery_inside_the_hours_window():
    scenario = load_scenario(SCENARIOS / "battery_33.yaml", hours=48)
    scenario = scenario.replace(controller=type(scenario.controller)("lqp", {"storage": True}))
    twin, seen = run_twin(scenario)
    request = series(seen, "controller", "battery.p_set_mw")
    lo = np.concatenate([[-np.inf], series(seen, "battery", "p_lo_mw")[:-1]])
    hi = np.concatenate([[np.inf], series(seen, "battery", "p_hi_mw")[:-1]])
    assert np.all(np.isfinite(request))
    assert np.all(request >= lo - 1e-12) and np.all(request <= hi + 1e-12)
    np.testing.assert_allclose(series(seen, "battery", "p_mw"), request, atol=1e-12)
    assert np.abs(request).sum() > 0.5                   # it did use the battery
    assert twin.components["battery"].summary()["balance_residual_mwh"] < 1e-6
    assert np.all(series(seen, "grid", "converged"))


def test_the_devices_table_records_the_battery_and_closes_its_balance(tmp_path):
    import pandas as pd
    out = tmp_path / "out"
    rc = main([str(SCENARIOS / "battery_33.yaml"), "--out", str(out), "--hours", "72",
               "--quiet", "--no-eval", "--no-plots"])
    assert rc == 0
    df = pd.read_parquet(out / "devices.parquet")
    assert len(df) == 72 and {"battery_p_mw", "battery_soc", "battery_e_mwh"} <= set(df)
    import json
    summary = json.loads((out / "summary.json").read_text())
    bat = summary["components"]["battery"]
    e0 = 0.5 * 2.0
    change = df["battery_e_mwh"].iloc[-1] - e0
    flows = (0.95 * df["battery_p_charge_mw"].sum() - df["battery_p_discharge_mw"].sum() / 0.95
             - df["battery_self_discharge_mw"].sum())
    assert abs(change - flows) < 1e-6 and abs(bat["stored_change_mwh"] - change) < 1e-9
    assert summary["energy_per_scenario"]["storage_charge_mwh"] == bat["charge_mwh"]


@pytest.mark.skipif(importlib.util.find_spec("highspy") is None,
                    reason="highspy is not installed")
def test_lqp_optimises_the_battery_inside_the_hours_window_and_keeps_its_energy():
    """``storage: optimise``: the battery's injection is a column of the programme inside the
    hour's window, its stored energy valued (storage_value): it charges and discharges, and
    does not simply empty. ``storage: rule`` is ``storage: true`` (the default stays off)."""
    base = load_scenario(SCENARIOS / "battery_33.yaml", hours=96)
    spec = type(base.controller)
    twin, seen = run_twin(base.replace(controller=spec("lqp", {"storage": "optimise"})))
    request = series(seen, "controller", "battery.p_set_mw")
    lo = np.concatenate([[-np.inf], series(seen, "battery", "p_lo_mw")[:-1]])
    hi = np.concatenate([[np.inf], series(seen, "battery", "p_hi_mw")[:-1]])
    p, soc = series(seen, "battery", "p_mw"), series(seen, "battery", "soc")
    assert np.all(np.isfinite(request))
    assert np.all(request >= lo) and np.all(request <= hi)
    np.testing.assert_allclose(p, request, atol=1e-12)
    assert (p < 0).sum() >= 5 and (p > 0).sum() >= 5
    assert np.all(series(seen, "grid", "converged"))
    # the stored energy's value keeps more of it than a programme that gives it none
    _, worthless = run_twin(base.replace(controller=spec("lqp", {"storage": "optimise",
                                                                 "storage_value": 0.0})))
    assert soc.mean() > series(worthless, "battery", "soc").mean() + 0.01
    _, by_name = run_twin(base.replace(hours=24, controller=spec("lqp", {"storage": "rule"})))
    _, by_flag = run_twin(base.replace(hours=24, controller=spec("lqp", {"storage": True})))
    for a, b in zip(by_name, by_flag, strict=True):
        for port, value in a["battery"].items():
            np.testing.assert_array_equal(value, b["battery"][port])
    from twin.controllers.lqp import LinDistFlowController
    with pytest.raises(ValueError, match="storage must be false, true, 'rule' or 'optimise'"):
        LinDistFlowController(twin.net, storage="optimize")
