"""The hour is defined once: the optimizers' hour model scores a run's actions exactly as the run
recorded them, bit for bit, in hours that converged and hours that did not, through outages and
repairs; after an hour that did not converge both start the power flow flat."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from twin.controllers.nominal import NominalController
from twin.build import build
from twin.components.reward import OUTPUTS
from twin.control import Action
from twin.plant import join_start
from twin.scenario import ModelSpec, load_scenario
from twin.scheduler import SchedulerError

SCENARIOS = Path(__file__).parents[1] / "scenarios"
OUTAGES = {10.0: "T1 fails", 16.0: "T1 is repaired", 20.0: "W2 fails", 23.0: "W2 is repaired"}
"""short_33's faults: the hours the units go out and come back."""


class Wild(NominalController):
    """``nominal`` with every setpoint thrown outside the hour's bounds and the thermal
    commitment drawn at random: the stage's bounds, the thermal request and the unit rules
    (start-ups, shut-downs refused by the minimum up and down times) all have work to do."""

    def reset(self, *, seeds):
        super().reset(seeds=seeds)
        self.actions = []

    def act(self, obs):
        base = super().act(obs)
        rng = self.rngs[0]
        shape = base.p_mw.shape
        p = base.p_mw + rng.uniform(-0.5, 0.5, shape) * self.net.gens.p_max_mw
        v = rng.uniform(0.9, 1.1, shape)
        commit = rng.random((shape[0], self.thermal.size)) < 0.7
        self.actions.append((p, v, commit))
        return Action(p_mw=p, vm_pu=v, commit=commit)


def _case(name: str):
    sc = load_scenario(SCENARIOS / "short_33.yaml")
    pf = sc.power_flow
    return {
        "as shipped": sc,
        # 8x the case's load: the 33-bus feeder collapses in its peak hours (no solution)
        "voltage collapse": sc.replace(load=ModelSpec("rts79", {"peak_scale": 8.0})),
        "voltage collapse, newton": sc.replace(load=ModelSpec("rts79", {"peak_scale": 8.0}),
                                               power_flow=dataclasses.replace(pf, method="newton")),
        # a solution exists, but three sweeps reach 1e-12 MVA only from a good start
        "iteration limit": sc.replace(power_flow=dataclasses.replace(pf, tol_mva=1e-12,
                                                                     max_iter=3)),
        "wild actions, voltage collapse": sc.replace(
            load=ModelSpec("rts79", {"peak_scale": 8.0}),
            controller=dataclasses.replace(sc.controller, name="tests.test_plant:Wild")),
    }[name]


def _run(name: str):
    """48 hours of two scenarios: each hour's observation, action, and the metrics and grid."""
    tw = build(_case(name), seeds=[3, 4])
    tw.setup()
    stage = tw.components["controller"]
    hours = []
    tw.run(48, [lambda t_h, out: hours.append(
        (t_h, stage.last_observation, dict(out["controller"]), dict(out["metrics"]),
         dict(out["grid"])))])
    return tw, hours


CASES = ["as shipped", "voltage collapse", "voltage collapse, newton", "iteration limit",
         "wild actions, voltage collapse"]


@pytest.mark.parametrize("name", CASES)
def test_the_hour_model_scores_the_run_s_actions_as_recorded_bit_for_bit(name):
    tw, hours = _run(name)
    model = tw.controller.model
    wild = getattr(tw.controller, "actions", None)
    ok = np.array([grid["converged"] for *_, grid in hours])          # (hours, B)
    if name != "as shipped":
        # the case has what it is here for: hours that fail, and hours that converge right
        # after one that failed (where the start rule matters)
        assert (~ok).sum() >= 10 and (ok[1:] & ~ok[:-1]).sum() >= 2, ok.sum(axis=0)
    seen = {t: label for t, label in tw.scheduler.event_log}
    assert all(seen.get(t) == label for t, label in OUTAGES.items()), seen
    for k, (t_h, obs, ctrl, met, grid) in enumerate(hours):
        for b in range(2):
            if wild is None:       # the stage's setpoints (inside the bounds already)
                p, v, commit = (ctrl["gen_p_mw"][b:b + 1], ctrl["gen_vm_pu"][b:b + 1],
                                ctrl["commit_request"][b])
            else:                  # the controller's own, outside them
                p, v, commit = (a[b:b + 1] for a in wild[k])
            got = model.evaluate(obs, p, v, commit, scenario=b)
            for key in OUTPUTS:
                np.testing.assert_array_equal(got[key][0], met[key][b],
                                              err_msg=f"{key} at {t_h} h, scenario {b}")
            for key in ("converged", "vm_pu", "gen_p_mw", "gen_q_mvar"):
                np.testing.assert_array_equal(got[key][0], grid[key][b],
                                              err_msg=f"grid {key} at {t_h} h, scenario {b}")


def test_after_an_hour_that_did_not_converge_the_power_flow_starts_flat():
    tw, hours = _run("voltage collapse")
    model = tw.controller.model
    failed = after_failure = 0
    for k, (t_h, obs, ctrl, met, grid) in enumerate(hours):
        start = join_start(grid["v_start_re_pu"], grid["v_start_im_pu"])
        for b in range(2):
            if grid["converged"][b]:
                # the solution itself (its magnitudes and angles are what the grid published)
                np.testing.assert_array_equal(np.abs(start[b]), grid["vm_pu"][b])
                np.testing.assert_array_equal(np.angle(start[b]), grid["va_rad"][b])
            else:
                failed += 1
                assert np.all(start[b] == 1.0 + 0j), f"{t_h} h, scenario {b}"
        if k + 1 < len(hours):
            nxt = hours[k + 1][1]
            # the next hour's controller and hour model start where the grid will
            np.testing.assert_array_equal(nxt.v_start_pu, start)
            np.testing.assert_array_equal(model.warm_start(nxt), start)
            after_failure += int((~grid["converged"] & hours[k + 1][4]["converged"]).sum())
    assert failed >= 10 and after_failure >= 2, (failed, after_failure)


def test_a_state_without_the_grid_s_start_is_refused_by_name():
    """A checkpoint written before the grid published its start would fail an hour after the
    resume, on a missing input; it is refused when it is restored, naming what it lacks."""
    tw = build(load_scenario(SCENARIOS / "short_33.yaml"))
    tw.setup()
    tw.run(2)
    state = tw.scheduler.get_state()
    for port in ("v_start_re_pu", "v_start_im_pu"):
        del state["outputs"]["grid"][port]
    with pytest.raises(SchedulerError, match=r"lacks the outputs grid\.v_start_im_pu, "
                                             r"grid\.v_start_re_pu"):
        tw.scheduler.set_state(state)


def _battery_run(controller: dict, hours: int = 240):
    """``hours`` of battery_33 (a 2 MWh battery at bus 18): each hour's observation, the stage's
    outputs, and the metrics, grid and battery outputs."""
    sc = load_scenario(SCENARIOS / "battery_33.yaml", hours=hours)
    sc = sc.replace(controller=type(sc.controller)(**controller))
    tw = build(sc)
    tw.setup()
    stage = tw.components["controller"]
    seen = []
    tw.run(hours, [lambda t_h, out: seen.append(
        (t_h, stage.last_observation, dict(out["controller"]), dict(out["metrics"]),
         dict(out["grid"]), dict(out["battery"])))])
    return tw, seen


_HIGHS = pytest.mark.skipif(importlib.util.find_spec("highspy") is None,
                            reason="highspy is not installed")


@pytest.mark.parametrize("controller, set_by_controller", [
    ({"name": "nominal"}, False),                              # the battery's own rule
    ({"name": "nominal", "params": {"storage": True}}, True),  # storage first sets it
    pytest.param({"name": "lqp", "params": {"storage": "optimise"}}, True, marks=_HIGHS),
])
def test_the_hour_model_runs_the_battery_s_hour_as_the_run_does(controller, set_by_controller):
    """With a battery in the plant a candidate scores what the run records, bit for bit: the
    battery's hour is run by the function its step runs (its own rule where the candidate sets
    nothing), and its injection reaches the power flow as it reaches the grid's."""
    tw, seen = _battery_run(controller, 240 if controller["name"] == "nominal" else 120)
    model = tw.controller.model
    p_bat = np.array([bat["p_mw"][0] for *_, bat in seen])
    soc = np.array([bat["soc"][0] for *_, bat in seen])
    # hours of every kind: charging, discharging, at soc_min (charging its self-discharge)
    # and, on its own rule, at soc_max
    assert (p_bat < 0).sum() >= 10 and (p_bat > 0).sum() >= 10
    assert np.isclose(soc, 0.1).sum() >= 5
    assert set_by_controller or np.isclose(soc, 0.9).sum() >= 5
    for t_h, obs, ctrl, met, grid, bat in seen:
        request = ctrl["battery.p_set_mw"]
        assert np.all(np.isfinite(request)) == set_by_controller
        # the candidate sets the battery as the controller did; on its own rule it says nothing
        given = {"devices": {"battery": {"p_set_mw": request}}} if set_by_controller else {}
        got = model.evaluate(obs, ctrl["gen_p_mw"], ctrl["gen_vm_pu"], ctrl["commit_request"][0],
                             **given)
        for key in OUTPUTS:
            np.testing.assert_array_equal(got[key], met[key], err_msg=f"{key} at {t_h} h")
        for key in ("converged", "vm_pu", "gen_p_mw", "gen_q_mvar"):
            np.testing.assert_array_equal(got[key], grid[key], err_msg=f"grid {key} at {t_h} h")
        for port, value in bat.items():
            np.testing.assert_array_equal(got["devices"]["battery"][port], value,
                                          err_msg=f"battery {port} at {t_h} h")


def test_a_device_input_the_hour_model_cannot_give_is_refused_by_name():
    """The model runs a device only from what it can give every candidate; a wiring it cannot
    follow is named, and no candidate of such a plant is scored."""
    from twin.scheduler import Connection
    tw, seen = _battery_run({"name": "nominal"}, hours=2)
    model = tw.controller.model
    cons = [c for c in tw.scheduler.connections if (c.dst, c.dst_port) != ("battery",
                                                                           "p_load_mw")]
    cons.append(Connection("solar", "p_avail_mw", "battery", "p_load_mw"))
    model.add_plant(cons, tw.components)
    assert model.device_problems == ["battery.p_load_mw: the hour model cannot give it "
                                     "solar.p_avail_mw"]
    _, obs, ctrl, *_ = seen[-1]
    with pytest.raises(ValueError, match="cannot run this plant's devices: battery.p_load_mw"):
        model.evaluate(obs, ctrl["gen_p_mw"], ctrl["gen_vm_pu"])


def _two_batteries(hours: int):
    """battery_33 with a second battery (at bus 30, other ratings) wired beside the first: both
    feed the grid's summed injection inputs."""
    import yaml

    from twin.scenario import parse_scenario

    data = yaml.safe_load((SCENARIOS / "battery_33.yaml").read_text(encoding="utf-8"))
    data["hours"] = hours
    plant = data["plant"]
    second = dict(plant["components"]["battery"])
    second["params"] = {**second["params"], "bus": 30, "e_max_mwh": 1.0, "p_charge_max_mw": 0.3,
                        "p_discharge_max_mw": 0.3, "s_max_mva": 0.4, "soc_initial": 0.3}
    plant["components"]["battery2"] = second
    plant["connections"] += [
        {**c, "from": c["from"].replace("battery.", "battery2."),
         "to": c["to"].replace("battery.", "battery2.")}
        for c in plant["connections"] if "battery." in c["from"] + c["to"]]
    return parse_scenario(data, base_dir=SCENARIOS, source="two batteries")


def test_two_batteries_feed_the_grid_s_summed_injections_and_the_hour_model_adds_them_alike():
    sc = _two_batteries(96)
    tw = build(sc)
    tw.setup()
    grid, stage = tw.components["grid"], tw.components["controller"]
    seen = []

    def watch(t_h, out):
        seen.append((t_h, stage.last_observation, dict(out["controller"]), dict(out["metrics"]),
                     dict(out["grid"]), dict(out["battery"]), dict(out["battery2"]),
                     {k: np.array(grid._in[k]) for k in ("bus_p_inj_mw", "bus_q_inj_mvar")}))
    tw.run(96, [watch])
    both = 0
    for t_h, obs, ctrl, met, out, b1, b2, inj in seen:
        # the grid took the two batteries' injections added, not one of them
        np.testing.assert_array_equal(inj["bus_p_inj_mw"], b1["bus_p_mw"] + b2["bus_p_mw"])
        np.testing.assert_array_equal(inj["bus_q_inj_mvar"], b1["bus_q_mvar"] + b2["bus_q_mvar"])
        both += bool(b1["p_mw"][0] != 0 and b2["p_mw"][0] != 0)
        got = tw.controller.model.evaluate(obs, ctrl["gen_p_mw"], ctrl["gen_vm_pu"],
                                           ctrl["commit_request"][0])
        for key in OUTPUTS:
            np.testing.assert_array_equal(got[key], met[key], err_msg=f"{key} at {t_h} h")
        np.testing.assert_array_equal(got["vm_pu"], out["vm_pu"], err_msg=f"vm_pu at {t_h} h")
        for name, bat in (("battery", b1), ("battery2", b2)):
            for port, value in bat.items():
                np.testing.assert_array_equal(got["devices"][name][port], value,
                                              err_msg=f"{name} {port} at {t_h} h")
    assert both >= 10                              # hours where both inject at once


def test_an_input_that_is_not_summed_still_takes_one_connection():
    import yaml

    from twin.scenario import parse_scenario
    from twin.schema import ScenarioError

    data = yaml.safe_load((SCENARIOS / "battery_33.yaml").read_text(encoding="utf-8"))
    data["plant"]["connections"].append({"from": "load.p_load_mw", "to": "battery.p_load_mw"})
    with pytest.raises(ScenarioError, match=r"plant\.connections\[6\]\.to: input "
                                            r"battery\.p_load_mw is fed already by "
                                            r"plant\.connections\[0\]"):
        build(parse_scenario(data, base_dir=SCENARIOS, source="twice"))
