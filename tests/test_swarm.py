"""The ``hho`` and ``gwo`` controllers inside the twin: bounds, unit rules, improvement, reproducibility."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from twin.controllers.nominal import NominalController
from twin.build import build
from twin.components.thermal import check_schedule
from twin.control import resolve_controller
from twin.recorder import Recorder
from twin.scenario import load_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"
HOURS = 12


def run(name, seed=3, params=None, hours=HOURS, state_at=None):
    sc = load_scenario(SCENARIOS / "short_33.yaml").replace(seed=seed)
    tw = build(sc, controller=name, controller_params=params)
    tw.setup()
    stage = tw.components["controller"]
    nominal = NominalController(tw.net)
    seen = []

    def keep(t_h, out):
        obs = stage.last_observation
        base = nominal.act(obs)
        ref = tw.controller.model.evaluate(obs, base.p_mw, base.vm_pu, base.commit[0])
        seen.append({"obs": obs, "p": np.array(out["controller"]["gen_p_mw"]),
                     "v": np.array(out["controller"]["gen_vm_pu"]),
                     "clipped": int(out["controller"]["n_clipped"][0]),
                     "reward": float(out["metrics"]["reward"][0]),
                     "nominal_reward": float(ref["reward"][0]),
                     "thermal_p": np.array(out["thermal"]["p_mw"][0]),
                     "thermal_on": np.array(out["thermal"]["on"][0])})
    tw.run(hours, [keep])
    return tw, seen


@pytest.mark.parametrize("name", ["hho", "gwo"])
def test_setpoints_respect_bounds_and_unit_rules_and_beat_the_nominal_action(name):
    tw, seen = run(name)
    gens = tw.net.gens
    for h in seen:
        assert h["clipped"] == 0                       # never asked beyond the bounds
        assert np.all(h["p"] >= h["obs"].p_lo_mw - 1e-9)
        assert np.all(h["p"] <= h["obs"].p_hi_mw + 1e-9)
        assert np.all((h["v"] >= gens.vm_min_pu - 1e-12) & (h["v"] <= gens.vm_max_pu + 1e-12))
        # the nominal action is in the initial population and the best is kept
        assert h["reward"] >= h["nominal_reward"] - 1e-6
    th = tw.index["thermal"]
    sc = tw.scenario.thermal
    problems = check_schedule(np.array([h["thermal_p"] for h in seen])[:, None],
                              np.array([h["thermal_on"] for h in seen])[:, None],
                              p_min_mw=gens.p_min_mw[th], p_max_mw=gens.p_max_mw[th],
                              ramp_mw_per_h=sc.ramp_fraction * gens.p_max_mw[th],
                              min_up_h=sc.min_up_h, min_down_h=sc.min_down_h,
                              available=np.array([h["obs"].gen_available[:, th] for h in seen]))
    assert not problems
    # it does optimise: on this day the nominal action violates something almost every hour
    gain = np.mean([h["reward"] - h["nominal_reward"] for h in seen])
    assert gain > 1.0                 # hho 3-4, gwo 2.5 per hour on this day
    assert tw.controller.n_evaluations >= HOURS * 30 * 50


def test_same_seed_same_run_other_seed_other_search():
    _, a = run("gwo", hours=4)
    _, b = run("gwo", hours=4)
    _, c = run("gwo", seed=4, hours=4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["v"], y["v"])
    assert any(not np.array_equal(x["v"], z["v"]) for x, z in zip(a, c))


def test_state_round_trip_continues_identically():
    sc = load_scenario(SCENARIOS / "short_33.yaml")
    params = {"n_pop": 8, "n_iter": 5}
    straight = build(sc, controller="hho", controller_params=params)
    straight.setup()
    rec = Recorder(straight, ["metrics"], 6)
    straight.run(6, [rec])
    first = build(sc, controller="hho", controller_params=params)
    first.setup()
    first.run(3)
    state = first.scheduler.get_state()
    second = build(sc, controller="hho", controller_params=params)
    second.setup()
    second.scheduler.set_state(state)
    rec2 = Recorder(second, ["metrics"], 3, t0_h=3)
    second.run(3, [rec2])
    np.testing.assert_array_equal(rec.arrays[("metrics", "reward")][3:],
                                  rec2.arrays[("metrics", "reward")])


def test_parameters_are_checked():
    from twin.grid import load_case
    net = load_case("ieee33")
    with pytest.raises(ValueError, match="n_pop"):
        resolve_controller("hho")(net, n_pop=1)
    with pytest.raises(ValueError, match="beta"):
        resolve_controller("hho")(net, beta=3.0)
    with pytest.raises(TypeError):
        resolve_controller("gwo")(net, beta=1.5)


def test_an_hour_that_cannot_be_served_gets_the_least_violating_setpoints():
    # both thermal units out and the load doubled: the substation's feeder cannot hold voltages
    sc = load_scenario(SCENARIOS / "short_33.yaml").replace(faults=())
    from twin.scenario import FaultSpec, ModelSpec
    sc = sc.replace(faults=(FaultSpec("T1", 2, 4), FaultSpec("T2", 2, 4)),
                    load=ModelSpec("rts79", {"peak_scale": 2.5}))
    tw = build(sc, controller="gwo", controller_params={"n_pop": 10, "n_iter": 8})
    tw.setup()
    rec = Recorder(tw, ["metrics"], 8)
    tw.run(8, [rec])                                      # no exception: the run goes on
    pen = rec.arrays[("metrics", "penalty")][:, 0]
    assert np.all(pen[2:6] <= -10)                        # the penalty is recorded
    said = [m for t, m in tw.scheduler.event_log if m.startswith("controller:")]
    assert any("least-violating" in m for m in said)


def test_a_collapsed_grid_never_wins_the_search():
    # on 69 buses with every unit at 1.0 p.u. most hours violate two classes (unit q, branch
    # rating): -20 plus a voltage term below sqrt(68) = 8.2 scores less than a collapse (-10)
    sc = load_scenario(SCENARIOS / "year_69.yaml").replace(hours=6, start_hour=4000)
    tw = build(sc, controller="gwo", controller_params={"n_pop": 12, "n_iter": 10})
    tw.setup()
    rec = Recorder(tw, ["metrics"], 6)
    tw.run(6, [rec])
    assert rec.arrays[("metrics", "converged")].all()
