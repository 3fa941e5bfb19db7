"""The co-simulation core end to end: ordering, reproducibility, batching, balances, faults, rules."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from twin.build import build, episode_plan
from twin.components.base import ComponentError
from twin.components.thermal import check_schedule
from twin.control import ControllerNameError, resolve_controller
from twin.recorder import Recorder
from twin.scenario import load_scenario, parse_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"
TABLES = ("metrics", "buses", "generators", "renewables", "branches")


def run(scenario, *, hours=None, seeds=None, tables=TABLES, observers=()):
    tw = build(scenario, seeds=seeds)
    tw.setup()
    hours = hours or scenario.hours
    rec = Recorder(tw, tables, hours)
    tw.run(hours, [rec, *observers])
    return tw, rec


@pytest.fixture(scope="module")
def short33():
    return load_scenario(SCENARIOS / "short_33.yaml")


def test_step_order_within_each_hour(short33):
    tw = build(short33)
    tw.setup()
    tw.scheduler.trace = []
    tw.run(3)
    order = ["load", "wind", "solar", "controller", "thermal", "grid", "metrics"]
    assert tw.scheduler.trace == [(float(t), n) for t in range(3) for n in order]


def test_controller_sees_last_hours_grid_state(short33):
    """Feedback is delayed one hour: the observation at t holds the voltages solved at t - 1."""
    tw = build(short33)
    tw.setup()
    seen, solved = [], []

    def probe(t, out):
        seen.append(tw.components["controller"].last_observation.vm_pu.copy())
        solved.append(out["grid"]["vm_pu"].copy())
    tw.run(4, [probe])
    assert np.all(seen[0] == 1.0)                       # flat before the first hour
    for t in range(1, 4):
        assert np.array_equal(seen[t], solved[t - 1])
        assert not np.array_equal(seen[t], solved[t])


def test_same_seed_same_year_other_seed_other_weather(short33):
    sc = short33.replace(hours=120)
    _, a = run(sc)
    _, b = run(sc)
    for key, arr in a.arrays.items():
        assert np.array_equal(arr, b.arrays[key]), key
    _, c = run(sc.replace(seed=sc.seed + 1))
    wind_a = a.arrays[("renewables", "p_avail_mw")]
    assert not np.array_equal(wind_a, c.arrays[("renewables", "p_avail_mw")])
    # the load is the deterministic RTS-79 shape: the same under every seed
    assert np.array_equal(a.arrays[("metrics", "p_load_mw")], c.arrays[("metrics", "p_load_mw")])


def test_batched_run_equals_separate_runs_bit_for_bit(short33):
    sc = short33.replace(hours=72)
    seeds = [11, 12, 13]
    _, batch = run(sc, seeds=seeds)
    for b, s in enumerate(seeds):
        _, single = run(sc, seeds=[s])
        for key, arr in batch.arrays.items():
            assert np.array_equal(arr[:, b], single.arrays[key][:, 0]), (key, s)


def test_energy_balance_every_hour(short33):
    """slack import + generation = load + losses, hour by hour (no shunts in case33bw)."""
    balance = []
    tw, rec = run(short33.replace(hours=96), observers=[
        lambda t, o: balance.append(o["grid"]["balance_error_mw"].copy())])
    m = rec.table("metrics")
    assert m["converged"].all()
    gap = m.p_slack_mw + m.p_thermal_mw + m.p_renewable_mw - m.p_load_mw - m.p_loss_mw
    assert np.abs(gap).max() < 1e-6
    assert np.abs(np.array(balance)).max() < 1e-6
    assert m.p_loss_mw.min() > 0


def test_fault_removes_the_unit_for_its_duration(short33):
    tw, rec = run(short33.replace(hours=30))
    g = rec.table("generators")
    t1 = g["in_service_T1"].to_numpy().astype(bool)
    assert t1[:10].all() and not t1[10:16].any() and t1[16]   # restarts once repaired
    assert np.all(g["p_mw_T1"].to_numpy()[10:16] == 0.0)
    w2 = rec.table("renewables")
    assert np.all(w2["p_avail_mw_W2"].to_numpy()[20:23] == 0.0)
    assert w2["p_avail_mw_W2"].to_numpy()[[19, 23]].max() > 0
    assert [lbl for _, lbl in tw.scheduler.event_log] == ["T1 fails", "T1 is repaired",
                                                          "W2 fails", "W2 is repaired"]


def test_year_respects_thermal_rules_hour_by_hour():
    """A whole year of the 33-bus system with faults: no ramp, min up or min down violation."""
    sc = load_scenario(SCENARIOS / "year_33.yaml").replace(
        faults=parse_scenario({"network": "ieee33", "faults": [
            {"generator": "T1", "start_h": 3000, "duration_h": 30},
            {"generator": "T2", "start_h": 6001, "duration_h": 2}]}).faults)
    p, on, avail = [], [], []

    def probe(t, out):
        p.append(out["thermal"]["p_mw"].copy())
        on.append(out["thermal"]["on"].copy())
        avail.append(out["grid"]["gen_in_service"][:, tw.index["thermal"]]
                     | out["thermal"]["on"])
    tw = build(sc)
    tw.setup()
    tw.run(8760, [probe])
    th = tw.components["thermal"]
    p, on = np.array(p), np.array(on)
    ext = np.ones_like(on)
    ext[3000:3030, :, 0] = False
    ext[6001:6003, :, 1] = False
    problems = check_schedule(p, on, p_min_mw=th.p_min_mw, p_max_mw=th.p_max_mw,
                              ramp_mw_per_h=th.ramp_mw_per_h, min_up_h=4, min_down_h=4,
                              available=ext)
    assert problems == []
    changes = np.abs(np.diff(on.astype(int), axis=0)).sum()
    assert changes >= 10          # the nominal controller does commit and decommit units
    assert np.all(p[3000:3030, :, 0] == 0)


def test_resume_after_interruption_equals_uninterrupted(short33, tmp_path):
    from twin import run as twin_run

    sc = short33.replace(hours=40)
    full = twin_run.run_scenario(sc, tmp_path / "full", progress=False, evaluate=False,
                                 plots=False)

    class Stop(Exception):
        pass

    # interrupt after the second checkpoint (every 12 h): hour 30 raises inside the run
    original = twin_run.Recorder.__call__

    def boom(self, t_h, outputs):
        if t_h >= 30:
            raise KeyboardInterrupt
        original(self, t_h, outputs)
    twin_run.Recorder.__call__ = boom
    try:
        with pytest.raises(KeyboardInterrupt):
            twin_run.run_scenario(sc, tmp_path / "cut", progress=False, evaluate=False,
                                  plots=False)
    finally:
        twin_run.Recorder.__call__ = original
    assert (tmp_path / "cut" / "checkpoint").is_dir()
    again = twin_run.run_scenario(sc, tmp_path / "cut", resume=True, progress=False,
                                  evaluate=False, plots=False)
    assert not (tmp_path / "cut" / "checkpoint").exists()
    import pandas as pd
    for name in ("metrics", "buses", "generators", "renewables"):
        a = pd.read_csv(tmp_path / "full" / f"{name}.csv")
        b = pd.read_csv(tmp_path / "cut" / f"{name}.csv")
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    assert full["run"]["score"] == again["run"]["score"]


def test_failing_component_names_itself_and_the_hour(short33, tmp_path):
    from twin import run as twin_run
    sc = short33.replace(hours=20, controller=short33.controller.__class__(
        name="tests.test_twin:FailsAtHour5"))
    with pytest.raises(twin_run.RunError) as err:
        twin_run.run_scenario(sc, tmp_path, progress=False, evaluate=False, plots=False)
    msg = str(err.value)
    assert "'controller'" in msg and "t = 5 h" in msg and "no setpoint" in msg
    assert isinstance(err.value.__cause__, ComponentError)
    import pandas as pd
    assert len(pd.read_csv(tmp_path / "metrics.csv")) == 5     # hours 0-4 are kept


from twin.controllers.nominal import NominalController  # noqa: E402


class FailsAtHour5(NominalController):
    def act(self, obs):
        if obs.t_h == 5:
            raise RuntimeError("no setpoint for this hour")
        return super().act(obs)


def test_controller_registry():
    assert resolve_controller("nominal") is NominalController
    assert resolve_controller("twin.controllers.nominal:NominalController") is NominalController
    with pytest.raises(ControllerNameError,
                       match="did you mean 'nominal'.*known: ddpg, gwo, hho, ip, lqp, nominal"):
        resolve_controller("nominl")
    with pytest.raises(ControllerNameError, match="cannot import"):
        resolve_controller("no.such.module:Thing")


def test_actions_inside_bounds_and_renewables_fully_used(short33):
    tw, rec = run(short33.replace(hours=48))
    m = rec.table("metrics")
    assert (m.n_clipped == 0).all()
    assert m.p_curtailed_mw.max() == 0.0              # nominal curtails nothing
    g = rec.table("generators")
    gens = tw.net.gens
    for k, name in enumerate(gens.name):
        v = g[f"vm_set_pu_{name}"]
        assert v.between(gens.vm_min_pu[k], gens.vm_max_pu[k]).all()
        assert g[f"p_mw_{name}"].between(0, gens.p_max_mw[k] + 1e-12).all()


def test_evaluation_protocol_is_the_same_for_every_controller(short33):
    from twin.run import evaluate_protocol
    starts, seeds = episode_plan(short33)
    assert (starts, seeds) == episode_plan(short33)
    assert len(starts) == short33.evaluation.episodes
    assert max(starts) <= 8760 - short33.evaluation.episode_hours
    res = evaluate_protocol(short33)
    assert res["n_episodes"] == 8 and res["episode_hours"] == 24
    assert 0 < res["alpha_rer_percent"] <= 100
    timing = ("wall_s", "controller_s_per_step", "controller_s_per_batch_step")
    again = evaluate_protocol(short33)
    np.testing.assert_array_equal(res.pop("hourly_reward"), again.pop("hourly_reward"))
    assert {k: v for k, v in res.items() if k not in timing} == \
        {k: v for k, v in again.items() if k not in timing}
    # a controller that cannot batch is evaluated episode by episode, with the same result
    import tests.test_twin as me

    class Alone(NominalController):
        can_batch = False
    me.Alone = Alone
    alone = evaluate_protocol(short33, controller="tests.test_twin:Alone")
    assert not alone["batched"] and res["batched"]
    for k in ("score", "alpha_vol_percent", "alpha_rer_percent"):
        assert alone[k] == pytest.approx(res[k], rel=1e-12)


def test_replay_scenario_runs_on_measured_data():
    sc = load_scenario(SCENARIOS / "replay_118.yaml").replace(hours=48, start_hour=4920)
    tw, rec = run(sc, tables=("metrics",))
    m = rec.table("metrics")
    assert m.converged.all()
    peak = sc.start_hour + np.argmax(m.p_load_mw.to_numpy())
    assert abs(m.p_load_mw.max() - tw.net.p_load_mw.sum()) < 1e-9   # area-1 peak hour 4934
    assert peak == 4934


def test_killed_year_run_resumes_to_the_same_results(tmp_path):
    """SIGKILL a year's run part way (after a checkpoint); --resume completes it identically.

    The first 3000 hours of the year: the kill lands after the checkpoint of hour 1500 and
    before the end, as it would in the full year (the same checkpoint and resume)."""
    import signal
    import subprocess
    import sys
    import time

    import pandas as pd

    scen = tmp_path / "year.yaml"
    scen.write_text((SCENARIOS / "year_118.yaml").read_text().replace(
        "checkpoint_every_h: 1000", "checkpoint_every_h: 1500").replace(
        "hours: 8760", "hours: 3000").replace(
        "controller: {name: ddpg, params: {checkpoint: ieee118}}", "controller: {name: nominal}"))
    assert "name: nominal" in scen.read_text() and "hours: 3000" in scen.read_text()
    cmd = [sys.executable, "-m", "twin.run", str(scen), "--quiet", "--no-eval", "--no-plots"]
    cut, full = tmp_path / "cut", tmp_path / "full"
    proc = subprocess.Popen(cmd + ["--out", str(cut)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while not (cut / "checkpoint" / "state.json").exists() and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (cut / "summary.json").exists()          # killed before the end
    res = subprocess.run(cmd + ["--out", str(cut), "--resume"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "resuming" in res.stderr
    res = subprocess.run(cmd + ["--out", str(full)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    for name in ("metrics", "buses", "generators", "renewables"):
        a = pd.read_parquet(full / f"{name}.parquet")
        b = pd.read_parquet(cut / f"{name}.parquet")
        assert len(a) == 3000
        pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_a_component_that_cannot_batch_runs_only_alone(short33):
    from twin.scenario import ScenarioError

    class Lonely(NominalController):
        can_batch = False

    import tests.test_twin as me
    me.Lonely = Lonely
    sc = short33.replace(controller=short33.controller.__class__(name="tests.test_twin:Lonely"))
    tw = build(sc)                                  # B = 1 is fine
    tw.setup()
    tw.run(2)
    with pytest.raises(ScenarioError, match="controller: cannot run 2 scenarios at once"):
        build(sc, seeds=[1, 2])
    with pytest.raises(ValueError, match="cannot batch"):
        tw.components["controller"].setup([0, 0], [1, 2])


def test_timing_is_recorded_per_hour_but_kept_out_of_the_results(short33):
    tw, rec = run(short33.replace(hours=5), tables=("metrics",))
    t = rec.timing_table()
    assert list(t.columns) == ["t_h", "controller_s", "power_flow_s", "other_components_s",
                               "compile_s"]
    assert len(t) == 5 and (t.power_flow_s > 0).all() and (t.controller_s > 0).all()
    assert "controller_s" not in rec.table("metrics")


def test_control_matters_on_the_118_bus_system():
    """Under nominal (every v = 1.0) units leave their q limits; at unity power factor voltages
    leave theirs: the setpoints a controller picks decide the penalties (bench/control_matters.py)."""
    from twin.grid import solve_batch
    sc = load_scenario(SCENARIOS / "year_118.yaml", controller={"name": "nominal"}).replace(
        hours=24 * 21, start_hour=24 * 14)
    loads = []
    tw, rec = run(sc, tables=("metrics", "generators"), observers=[
        lambda t, o: loads.append((o["load"]["p_load_mw"][0].copy(),
                                   o["load"]["q_load_mvar"][0].copy()))])
    m = rec.table("metrics")
    assert m.gen_q.mean() > 0.5
    p = rec.arrays[("generators", "p_mw")][:, 0]
    on = rec.arrays[("generators", "in_service")][:, 0].astype(bool)
    res = solve_batch(tw.net, p_load_mw=np.array([x[0] for x in loads]),
                      q_load_mvar=np.array([x[1] for x in loads]), gen_p_mw=p,
                      gen_q_mvar=np.zeros_like(p), gen_in_service=on,
                      voltage_control=np.zeros_like(on))
    assert res.converged.all()
    assert res.vm_violation.any(axis=1).mean() > 0.1


def test_diverging_hours_are_recorded_and_penalised_and_the_run_goes_on():
    """Loads far beyond the feeder's capability: those hours do not converge; nothing raises."""
    sc = parse_scenario({"network": "ieee118", "hours": 24, "start_hour": 4900,
                         "load": {"model": "rts79", "peak_scale": 4.0}})
    tw, rec = run(sc, tables=("metrics", "buses"))
    m = rec.table("metrics")
    bad = ~m.converged
    assert 0 < bad.sum() < len(m)                      # the heavy hours fail, the light ones not
    assert (m.power_balance == bad).all()
    assert (m.r_vol[bad] == 0).all() and (m.penalty[bad] == -10).all()
    assert m.j_vol[bad].isna().all() and m.j_vol[~bad].notna().all()
    assert not m.load_voltage[bad].any() and not m.gen_q[bad].any()
    assert np.isfinite(rec.arrays[("buses", "vm_pu")]).all()
    ok = m.converged.to_numpy()
    assert ok[np.flatnonzero(~ok)[-1] + 1:].all()      # a flat restart after the failures


def test_the_scenarios_controller_parameters_go_to_its_controller_only(short33):
    sc = short33.replace(controller=short33.controller.__class__("gwo", {"n_pop": 5}))
    assert build(sc).controller.n_pop == 5
    assert isinstance(build(sc, controller="nominal").controller, NominalController)


def test_the_protocol_beside_the_year_gives_what_it_gives_after_it(short33, tmp_path):
    """The evaluation protocol in a second process (the default on two CPUs) and in this one
    after the year (``--serial``) write the same summary, timings aside; a protocol that fails
    in the second process comes back named."""
    import dataclasses
    import json

    from twin import protocol as twin_protocol
    from twin import run as twin_run

    sc = dataclasses.replace(short33, hours=24)
    timing = ("wall_s", "controller_s_per_step", "controller_s_per_batch_step")
    got = {}
    for serial in (True, False):
        out = tmp_path / f"serial_{serial}"
        twin_run.run_scenario(sc, out, progress=False, plots=False, serial=serial)
        ev = json.loads((out / "summary.json").read_text())["evaluation"]
        got[serial] = {k: v for k, v in ev.items() if k not in timing}
    assert got[True]["n_episodes"] == 8
    assert got[True] == got[False]

    bad = dataclasses.replace(sc, controller=dataclasses.replace(sc.controller,
                                                                 name="tests.test_twin:Gone"))
    with pytest.raises(twin_run.RunError, match="evaluation protocol: .*Gone"):
        # the second process's error comes back as text, named
        twin_protocol.Beside(bad).result()
