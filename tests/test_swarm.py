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
    with pytest.raises(ValueError, match="screen"):
        resolve_controller("gwo")(net, screen="yes")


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


# Decisions of hho and gwo (default budget, 30 x 50) recorded by the code before the hour's
# screen and the side-by-side searches (main at 203a295, run as _decisions runs them: the
# controller stage's gen_p_mw and gen_vm_pu, the metrics' reward and the controller's best
# fitness, every hour from hour 4000). The new code must give them bit for bit, alone and in a
# batch of B scenarios.
DECISIONS = Path(__file__).parent / "data" / "swarm_decisions.json"


def _decisions(name, system, seeds, hours, start_hour, params=None):
    sc = load_scenario(SCENARIOS / f"year_{system}.yaml", hours=hours, start_hour=start_hour)
    tw = build(sc, controller=name, seeds=seeds, controller_params=params)
    tw.setup()
    seen = []

    def keep(t_h, out):
        seen.append({"p_mw": np.asarray(out["controller"]["gen_p_mw"]),
                     "vm_pu": np.asarray(out["controller"]["gen_vm_pu"]),
                     "reward": np.asarray(out["metrics"]["reward"]),
                     "fitness": np.array(tw.controller.last_fitness)})
    tw.run(hours, [keep])
    return seen


def _cases():
    import json
    cases = json.loads(DECISIONS.read_text())
    # every case with the screen; two (33 buses, a batch of 3 among them) by the hour model's
    # evaluate too, the path of a plant with devices
    return ([(c, True) for c in cases]
            + [(c, False) for c in cases if c["system"] == "33"])


@pytest.mark.parametrize("case,screen", _cases(),
                         ids=lambda c: (f"{c['controller']}-{c['system']}-B{len(c['seeds'])}"
                                        if isinstance(c, dict) else f"screen={c}"))
def test_decisions_are_those_of_the_code_before_the_screen(case, screen):
    seen = _decisions(case["controller"], case["system"], tuple(case["seeds"]), case["hours"],
                      case["start_hour"], {"screen": screen})
    assert len(seen) == len(case["steps"])
    for got, want in zip(seen, case["steps"]):
        for key in ("p_mw", "vm_pu", "reward", "fitness"):
            np.testing.assert_array_equal(got[key], np.array(want[key]), err_msg=key)


@pytest.mark.parametrize("system", ["33", "69", "118"])
def test_the_screen_scores_what_the_hour_model_scores_bit_for_bit(system):
    from twin.controllers.screen import HourScreen
    sc = load_scenario(SCENARIOS / f"year_{system}.yaml", hours=2, start_hour=4000)
    tw = build(sc, controller="nominal", seeds=(1, 2))
    tw.setup()
    seen = []
    tw.run(2, [lambda t_h, out: seen.append(tw.components["controller"].last_observation)])
    model = tw.controller.model
    rng = np.random.default_rng(int(system))
    n_p, n_g, n_t = 40, tw.net.n_gen, model.index["thermal"].size
    n_ok = []
    for obs in seen:
        commit = rng.random((2, n_t)) < 0.7          # some units asked to shut down or start
        screen = HourScreen(model, obs, commit, max_iter=8)
        rows = rng.integers(0, 2, n_p)
        lo, hi = obs.p_lo_mw[rows], obs.p_hi_mw[rows]
        p = lo + rng.uniform(-0.1, 1.1, (n_p, n_g)) * (hi - lo)     # some beyond the bounds
        v = rng.uniform(0.99, 1.01, (n_p, n_g))
        v[::4] = rng.uniform(0.9, 1.1, (n_p // 4, n_g))           # and some that collapse
        reward, ok = screen(rows, p, v)
        n_ok.append(ok.sum())
        for b in (0, 1):
            k = rows == b
            ref = model.evaluate(obs, p[k], v[k], commit[b], scenario=b, max_iter=8)
            np.testing.assert_array_equal(reward[k], ref["reward"])
            np.testing.assert_array_equal(ok[k], ref["converged"])
    assert sum(n_ok) > 0
    if system != "33":                                  # the 33-bus feeder holds them all
        assert sum(n_ok) < len(seen) * n_p              # and candidates that collapse


def test_the_prepared_power_flow_is_solve_batch_bit_for_bit():
    from twin.grid import load_case, solve_batch
    from twin.grid.screen import PreparedBatch
    net = load_case("ieee69")
    rng = np.random.default_rng(5)
    loads = net.p_load_mw * rng.uniform(0.5, 1.5, (3, net.n_bus))
    q_loads = net.q_load_mvar * rng.uniform(0.5, 1.5, (3, net.n_bus))
    start = np.ones((3, net.n_bus), complex) * rng.uniform(0.98, 1.02, (3, 1))
    flow = PreparedBatch(net, p_load_mw=loads, q_load_mvar=q_loads, v_init=start, max_iter=8)
    rows = np.array([2, 0, 0, 1, 2])
    gen_p = net.gens.p_max_mw * rng.uniform(0, 1, (5, net.n_gen))
    gen_v = rng.uniform(0.95, 1.05, (5, net.n_gen))
    on = rng.random((5, net.n_gen)) < 0.9
    got = flow.solve(rows, gen_p, gen_v, on)
    want = solve_batch(net, p_load_mw=loads[rows], q_load_mvar=q_loads[rows], gen_p_mw=gen_p,
                       gen_vm_pu=gen_v, gen_in_service=on, v_init=start[rows], max_iter=8)
    for name in ("v", "status", "iterations", "gen_p_mw", "gen_q_mvar", "p_loss_mw",
                 "branch_overload", "gen_q_violation"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    with pytest.raises(ValueError, match="p_load_mw"):
        PreparedBatch(net, p_load_mw=loads[:, :5], q_load_mvar=q_loads, v_init=start)


def _shared_bus(net):
    """ieee33 with unit S5 moved onto W4's bus (two units holding one bus's voltage)."""
    import dataclasses
    bus = np.array(net.gens.bus)
    bus[net.gens.name.index("S5")] = bus[net.gens.name.index("W4")]
    return dataclasses.replace(net, gens=dataclasses.replace(net.gens, bus=bus))


@pytest.mark.parametrize("case,enforce", [("ieee33", False), ("ieee69", False),
                                          ("ieee118", False), ("ieee118", True),
                                          ("shared33", False)])
def test_the_screened_flags_are_those_of_the_result_bit_for_bit(case, enforce):
    """PreparedBatch.screen computes on the columns the grading reads what the result derives
    on all of them: each array equals solve_batch's, on candidates that break every class."""
    from twin.grid import load_case, solve_batch
    from twin.grid.screen import PreparedBatch
    net = _shared_bus(load_case("ieee33")) if case == "shared33" else load_case(case)
    rng = np.random.default_rng(11)
    heavy = np.array([[1.0], [1.0], [1.8]])                 # a row that overloads branches
    loads = net.p_load_mw * rng.uniform(0.5, 1.5, (3, net.n_bus)) * heavy
    q_loads = net.q_load_mvar * rng.uniform(0.5, 1.5, (3, net.n_bus)) * heavy
    start = np.ones((3, net.n_bus), complex) * rng.uniform(0.98, 1.02, (3, 1))
    flow = PreparedBatch(net, p_load_mw=loads, q_load_mvar=q_loads, v_init=start, max_iter=8,
                         enforce_q_limits=enforce)
    n_p = 60
    rows = rng.integers(0, 3, n_p)
    gen_p = net.gens.p_max_mw * rng.uniform(0, 1, (n_p, net.n_gen))
    gen_v = rng.uniform(0.99, 1.01, (n_p, net.n_gen))
    gen_v[::4] = rng.uniform(0.9, 1.1, (n_p // 4, net.n_gen))       # and some that collapse
    if case == "shared33":                          # one setpoint for the bus they share
        a, b = net.gens.name.index("W4"), net.gens.name.index("S5")
        gen_v[:, b] = gen_v[:, a]
    on = rng.random((n_p, net.n_gen)) < 0.9
    got = flow.screen(rows, gen_p, gen_v, on)
    want = solve_batch(net, p_load_mw=loads[rows], q_load_mvar=q_loads[rows], gen_p_mw=gen_p,
                       gen_vm_pu=gen_v, gen_in_service=on, v_init=start[rows], max_iter=8,
                       enforce_q_limits=enforce)
    for name in ("converged", "vm_pu", "vm_violation", "gen_q_violation", "branch_overload",
                 "gen_p_mw"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    # both sides of every flag the grading reads (the equality is not of zeros, nor of ones)
    for name in ("converged", "vm_violation", "gen_q_violation", "branch_overload"):
        flag = np.asarray(getattr(got, name))
        assert 0 < flag.sum() < flag.size, name


def test_flags_at_their_limits_are_those_of_the_result_bit_for_bit(monkeypatch):
    """Branch ratings and reactive limits put on a candidate's own flows and outputs, where
    the screen's compiled pass cannot tell the side by its rounding: it says so, and the flags
    are still the result's (numpy's arithmetic)."""
    import dataclasses

    from twin.grid import load_case, solve_batch
    from twin.grid import screen as grid_screen
    base = load_case("ieee69")
    rng = np.random.default_rng(3)
    n_p = 8
    loads = base.p_load_mw * rng.uniform(0.5, 1.5, (1, base.n_bus))
    start = np.ones((1, base.n_bus), complex)
    gen_p = base.gens.p_max_mw * rng.uniform(0, 1, (n_p, base.n_gen))
    gen_v = rng.uniform(0.99, 1.01, (n_p, base.n_gen))
    on = np.ones((n_p, base.n_gen), bool)
    kw = dict(p_load_mw=loads, q_load_mvar=base.q_load_mvar[None], v_init=start, max_iter=8)
    first = solve_batch(base, gen_p_mw=gen_p, gen_vm_pu=gen_v, gen_in_service=on,
                        **{k: np.repeat(a, n_p, axis=0) if k != "max_iter" else a
                           for k, a in kw.items()})
    # every rating and upper reactive limit a hair below candidate 0's flow and output: over
    # by 1e-12 of them, inside the compiled pass's band
    s0 = np.maximum(first.s_from_mva, first.s_to_mva)[0]
    q0 = first.gen_q_mvar[0]
    gens = dataclasses.replace(base.gens, q_max_mvar=q0 - 1e-6 - 1e-12 * np.abs(q0),
                               q_min_mvar=np.minimum(base.gens.q_min_mvar, q0 - 1.0),
                               s_max_mva=np.full(base.n_gen, np.inf))
    net = dataclasses.replace(base, rate_mva=s0 * (1 - 1e-12) / (1 + 1e-9), gens=gens)
    undecided = []
    compiled = grid_screen._flag_rows

    def spy(*args):
        undecided.append(compiled(*args))
        return undecided[-1]
    monkeypatch.setattr(grid_screen, "_flag_rows", spy)
    flow = grid_screen.PreparedBatch(net, **kw)
    got = flow.screen(np.zeros(n_p, np.intp), gen_p, gen_v, on)
    want = solve_batch(net, gen_p_mw=gen_p, gen_vm_pu=gen_v, gen_in_service=on,
                       **{k: np.repeat(a, n_p, axis=0) if k != "max_iter" else a
                          for k, a in kw.items()})
    assert undecided and undecided[0] > 0
    for name in ("vm_violation", "gen_q_violation", "branch_overload"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert got.branch_overload[0].all() and got.gen_q_violation[0].all()


def test_the_screens_unit_pass_is_the_plants_numpy_bit_for_bit():
    """The screen's compiled pass over the candidates' units (:func:`_units`) gives what
    :func:`twin.plant.bound_setpoints`, :func:`~twin.plant.thermal_request`,
    :func:`twin.components.thermal.thermal_response`, :func:`twin.metrics.thermal_cost` and
    :func:`twin.plant.dispatch` give: every combination of commitment asked, unit state,
    shut-down and start-up permission and availability, setpoints beyond every bound."""
    from twin import metrics
    from twin.components.thermal import thermal_response
    from twin.controllers.screen import _units
    from twin.grid import load_case
    from twin.plant import bound_setpoints, dispatch, thermal_request
    net = load_case("ieee118")
    gens = net.gens
    th = np.flatnonzero(np.array(gens.kind) == "thermal").astype(np.int64)
    rng = np.random.default_rng(8)
    n_p, n_g, n_t = 64, net.n_gen, th.size
    p_max = gens.p_max_mw
    p_lo = p_max * rng.uniform(0, 0.5, (n_p, n_g))
    p_hi = np.maximum(p_lo, p_max * rng.uniform(0.3, 1.0, (n_p, n_g)))
    p_hi[::5] = p_lo[::5]                                     # fixed windows
    p = p_lo + rng.uniform(-0.3, 1.3, (n_p, n_g)) * (p_hi - p_lo)
    p[3, :] = p_lo[3, :]                                      # at the bounds
    v = rng.uniform(0.9, 1.1, (n_p, n_g))
    flags = [rng.random((n_p, n_t)) < 0.5 for _ in range(5)]
    keep, on, may_shut, may_start, th_avail = flags
    available = rng.random((n_p, n_g)) < 0.9
    available[:, th] = th_avail
    cost = [rng.uniform(0, 2, n_t) for _ in range(3)]
    th_lo, th_hi = p_lo[:, th], p_hi[:, th]
    p_min = gens.p_min_mw[th]
    # numpy's
    pb, vb = bound_setpoints(net, p_lo, p_hi, p, v)
    request = thermal_request(pb[:, th], keep, p_max[th])
    p_th, on_th = thermal_response(request, keep, th_avail, on=on, p_lo_mw=th_lo, p_hi_mw=th_hi,
                                   p_min_mw=p_min, may_shut_down=may_shut,
                                   may_start_up=may_start)
    c_th = metrics.thermal_cost(p_th, *cost, on=on_th)
    gen_p, in_service = dispatch(pb, p_th, on_th, available, th)
    # compiled
    shape = (n_p, n_g)
    got_p, got_v, got_on = np.empty(shape), np.empty(shape), np.empty(shape, bool)
    got_c = np.empty((n_p, n_t))
    c = np.ascontiguousarray
    _units(p, v, p_lo, p_hi, c(gens.vm_min_pu), c(gens.vm_max_pu), available, th, keep,
           th_avail, on, c(th_lo), c(th_hi), c(p_min), c(p_max[th]), may_shut, may_start,
           *cost, got_p, got_v, got_on, got_c)
    for got, want in ((got_p, gen_p), (got_v, vb), (got_on, in_service), (got_c, c_th)):
        assert got.tobytes() == want.tobytes()
    assert 0 < on_th.sum() < on_th.size and (on_th != on).any()    # the rules changed states
