"""The ``lqp`` controller: LinDistFlow of the radial feeder, an LP solved by HiGHS each hour.

What is checked: the model's voltages against the twin's AC power flow of the same
setpoints, the programme's own equations, the hour's bounds and unit rules, the recorded
objective against the nominal controller's, curtailment only where it pays, the elastic
limits of an hour that cannot be served, reactive sharing at a bus two units hold,
resume and batch reproducibility, parameter checks, and a missing solver.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from twin.controllers.lqp import LinDistFlowController
from twin.build import build
from twin.checkpoint import load_state, save_state
from twin.components.thermal import check_schedule
from twin.control import ControllerUnavailable
from twin.grid import load_case
from twin.scenario import load_scenario, parse_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"
needs_highspy = pytest.mark.skipif(importlib.util.find_spec("highspy") is None,
                                   reason="highspy is not installed")


def day(scenario, controller="lqp", *, hours=24, params=None, net=None, seeds=None):
    """Run ``hours`` and keep, per hour, what the tests look at."""
    tw = build(scenario, controller=controller, controller_params=params, net=net,
               seeds=seeds)
    tw.setup()
    stage = tw.components["controller"]
    hours_seen = []

    def keep(t, out):
        sol = getattr(tw.controller, "last_solution", None)
        hours_seen.append({
            "obs": stage.last_observation,
            "metrics": {k: np.array(v) for k, v in out["metrics"].items()},
            "grid": {k: np.array(v) for k, v in out["grid"].items()},
            "controller": {k: np.array(v) for k, v in out["controller"].items()},
            "thermal": {k: np.array(v) for k, v in out["thermal"].items()},
            "solution": [dict(s) for s in sol] if sol is not None else None})
    tw.run(hours, [keep])
    return tw, hours_seen


def series(hours_seen, part, key, b=0):
    return np.array([h[part][key][b] for h in hours_seen])


@pytest.fixture(scope="module")
def short33():
    return load_scenario(SCENARIOS / "short_33.yaml", hours=24)


@pytest.fixture(scope="module")
def day33(short33):
    """One day of the 33-bus system (a thermal unit fails at hour 10, a wind unit at 20)."""
    return day(short33, "lqp"), day(short33, "nominal")


# -- the model ----------------------------------------------------------------------------
@needs_highspy
@pytest.mark.parametrize("name", ["short_33", "year_69", "year_118"])
def test_model_voltages_match_the_ac_power_flow_of_the_same_setpoints(name):
    """max |V_model - V_AC| over 12 hours and all buses, the AC flow being the twin's run of
    the controller's own setpoints. Measured over 24 h (33/69/118 buses): 9.6e-7 / 2.8e-6 /
    9.9e-7 p.u. with the loss correction (3 passes), 2.1e-4 / 2.5e-5 / 2.2e-4 with one pass,
    2.3e-4 / 4.0e-5 / 2.7e-4 without it (over these 12 h 69 buses: 2.8e-6 and 1.3e-5)."""
    sc = load_scenario(SCENARIOS / f"{name}.yaml", hours=12)
    err = {}
    for corrected in (True, False):
        _, hs = day(sc, hours=12, params={"loss_correction": corrected})
        err[corrected] = max(np.abs(h["solution"][0]["vm_pu"] - h["grid"]["vm_pu"][0]).max()
                             for h in hs)
    assert err[True] < 2e-5
    assert err[False] > 3 * err[True]


@needs_highspy
def test_programme_equations_hold_at_the_solution(day33):
    """Balances and voltage drops recomputed from the network data, at every hour's solution:
    they hold to the simplex tolerance (1e-7 p.u., 1e-5 MW on the 100 MVA base)."""
    (tw, hs), _ = day33
    net = tw.net
    base = net.base_mva
    topo = net.topology
    gens = net.gens
    for h in hs:
        sol, obs = h["solution"][0], h["obs"]
        for c in range(net.n_bus):
            if c == net.slack:
                continue
            kids = np.flatnonzero(topo.parent == c)
            at = gens.bus == c
            p_in = sol["p_mw"][c] - sol["p_mw"][kids].sum() + sol["gen_p_mw"][at].sum()
            q_in = sol["q_mvar"][c] - sol["q_mvar"][kids].sum() + sol["gen_q_mvar"][at].sum()
            assert p_in == pytest.approx(obs.p_load_mw[0, c] + sol["loss_p_mw"][c], abs=1e-5)
            assert q_in == pytest.approx(obs.q_load_mvar[0, c] + sol["loss_q_mvar"][c],
                                         abs=1e-5)
            (k,) = topo.parent_branches[c]
            u_par = sol["u"][topo.parent[c]]
            drop = 2 * (net.r_pu[k] * sol["p_mw"][c] + net.x_pu[k] * sol["q_mvar"][c]) / base
            assert sol["u"][c] == pytest.approx(u_par - drop + sol["loss_dv2"][c], abs=1e-7)


@needs_highspy
def test_last_hour_rows_and_columns_within_their_bounds(day33):
    """Every row and column of the last solve at the bounds HiGHS holds (the last hour's)."""
    (tw, hs), _ = day33
    ctrl = tw.controller
    x = hs[-1]["solution"][0]["x"]
    lp = ctrl._highs.getLp()
    assert np.all(x >= np.array(lp.col_lower_) - 1e-7)
    assert np.all(x <= np.array(lp.col_upper_) + 1e-7)
    ax = ctrl.a_matrix @ x
    assert np.all(ax >= np.array(lp.row_lower_) - 1e-7)
    assert np.all(ax <= np.array(lp.row_upper_) + 1e-7)


# -- a day of the 33-bus system -------------------------------------------------------------
@needs_highspy
def test_setpoints_inside_the_hours_bounds_and_the_unit_rules(day33):
    (tw, hs), _ = day33
    gens = tw.net.gens
    assert series(hs, "controller", "n_clipped").sum() == 0     # nothing for the stage to clip
    for h in hs:
        obs, act = h["obs"], h["controller"]
        assert np.all(act["gen_p_mw"] >= obs.p_lo_mw - 1e-9)
        assert np.all(act["gen_p_mw"] <= obs.p_hi_mw + 1e-9)
        assert np.all((act["gen_vm_pu"] >= gens.vm_min_pu) & (act["gen_vm_pu"] <= gens.vm_max_pu))
    th = tw.index["thermal"]
    p = np.array([h["thermal"]["p_mw"] for h in hs])
    on = np.array([h["thermal"]["on"] for h in hs])
    avail = np.array([h["obs"].gen_available[:, th] for h in hs])
    sc = tw.scenario.thermal
    assert check_schedule(p, on, p_min_mw=gens.p_min_mw[th], p_max_mw=gens.p_max_mw[th],
                          ramp_mw_per_h=sc.ramp_fraction * gens.p_max_mw[th],
                          min_up_h=sc.min_up_h, min_down_h=sc.min_down_h,
                          available=avail) == []
    # the model knew what the units would do: its thermal outputs are the enforced ones
    model_p = np.array([h["solution"][0]["gen_p_mw"][th] for h in hs])
    assert np.allclose(model_p, p[:, 0], atol=1e-6)
    assert np.all(p[10:16, 0, 0] == 0)                             # T1's outage


@needs_highspy
def test_objective_against_nominal_on_a_day(day33):
    """The recorded objective (Eq. optimization_obj) is lower than nominal's in 14 of the 24
    hours and over the day (by 0.015); in the other hours nominal holds the voltages flatter
    (a lower J_vol, higher by < 1e-3 in the objective) by driving units beyond their reactive
    limits and branches beyond their ratings, which lqp does in no hour. Measured on 69 and
    118 buses: lower in 24 and 23 of 24 hours."""
    (_, hs), (_, nom) = day33
    obj, obj_nom = series(hs, "metrics", "objective"), series(nom, "metrics", "objective")
    assert (obj <= obj_nom).sum() >= 12
    assert obj.sum() < obj_nom.sum() - 0.01
    assert np.max(obj - obj_nom) < 1e-3
    for cls in ("load_voltage", "gen_q", "branch_rating", "power_balance"):
        assert not series(hs, "metrics", cls).any(), cls
    assert series(nom, "metrics", "gen_q").sum() >= 15
    assert series(hs, "metrics", "reward").sum() > series(nom, "metrics", "reward").sum() + 100
    # thermal units at the bottom of their windows: the grid's energy costs nothing
    assert series(hs, "metrics", "j_gen").sum() < series(nom, "metrics", "j_gen").sum()
    assert series(hs, "metrics", "p_curtailed_mw").max() == 0.0   # curtailing never paid


@needs_highspy
def test_curtailment_only_where_it_pays(short33):
    """W3 sits at the end of a lateral whose last branch is derated to 0.25 MVA: in the hours
    its output would overload that branch, lqp curtails W3 and nothing else; the same
    setpoints with W3 at its available power break the rating. Other hours: no curtailment."""
    net = load_case("ieee33")
    w3 = net.gens.name.index("W3")
    (k,) = net.topology.parent_branches[int(net.gens.bus[w3])]
    rate = np.array(net.rate_mva)
    rate[k] = 0.25
    tw, hs = day(short33, net=dataclasses.replace(net, rate_mva=rate))
    ren = tw.index["renewable"]
    model = tw.controller.model
    curtailed = 0
    for h in hs:
        obs, act = h["obs"], h["controller"]
        short = obs.p_hi_mw[0, ren] - act["gen_p_mw"][0, ren]
        others = np.delete(short, list(ren).index(w3))
        assert np.all(others < 1e-9)
        assert not h["metrics"]["branch_rating"][0]
        export = obs.p_avail_mw[0, w3] - obs.p_load_mw[0, net.gens.bus[w3]]
        if short[list(ren).index(w3)] > 1e-6:
            curtailed += 1
            full = act["gen_p_mw"].copy()
            full[0, w3] = obs.p_hi_mw[0, w3]
            ev = model.evaluate(obs, np.concatenate([act["gen_p_mw"], full]),
                                np.concatenate([act["gen_vm_pu"], act["gen_vm_pu"]]),
                                np.repeat(act["commit_request"], 2, axis=0),
                                scenario=np.zeros(2, dtype=int))
            assert not ev["branch_rating"][0] and ev["branch_rating"][1]
            assert ev["reward"][0] > ev["reward"][1]
        else:
            assert export < 0.25
    assert curtailed >= 3


# -- an hour that cannot be served ---------------------------------------------------------
@needs_highspy
def test_unservable_hours_give_least_violating_setpoints_and_say_so():
    """Both thermal units fail at hour 2 for 4 hours under 4 x the load: the limits cannot be
    met; every hour still has setpoints, a converged power flow and its penalty, and the
    event log says which limits gave way."""
    sc = parse_scenario({"name": "stress_33", "network": "ieee33", "start_hour": 4000,
                         "hours": 8, "seed": 3, "load": {"model": "rts79", "peak_scale": 4.0},
                         "faults": [{"generator": "T1", "start_h": 2, "duration_h": 4},
                                    {"generator": "T2", "start_h": 2, "duration_h": 4}]})
    tw, hs = day(sc, hours=8)
    assert len(hs) == 8
    assert series(hs, "grid", "converged").all()
    assert np.all(series(hs, "metrics", "penalty")[2:6] < 0)
    assert series(hs, "controller", "n_clipped").sum() == 0
    said = [(t, m) for t, m in tw.scheduler.event_log if "LinDistFlow cannot" in m]
    assert {t for t, _ in said} >= {2.0, 3.0, 4.0, 5.0}
    assert any("load-bus voltage limits" in m and "max shortfall" in m for _, m in said)
    assert any("reactive limits" in m for _, m in said)
    assert all("least-violating setpoints" in m for _, m in said)


@needs_highspy
def test_a_failed_solve_falls_back_to_the_nominal_setpoints(short33):
    tw, hs = day(short33, hours=2, params={"time_limit_s": 1e-12})
    _, nom = day(short33, "nominal", hours=2)
    assert any("used the nominal setpoints" in m for _, m in tw.scheduler.event_log)
    assert np.array_equal(series(hs, "controller", "gen_p_mw"),
                          series(nom, "controller", "gen_p_mw"))


# -- units sharing a bus ------------------------------------------------------------------------
@needs_highspy
def test_units_holding_one_bus_share_its_q_as_the_twin_does(short33):
    """S5 moved onto W4's bus: both hold that bus's voltage; the model's split of the bus's q
    is the power flow's (each q_min + range share of the rest)."""
    net = load_case("ieee33")
    names = net.gens.name
    bus = np.array(net.gens.bus)
    bus[names.index("S5")] = bus[names.index("W4")]
    shared = dataclasses.replace(net, gens=dataclasses.replace(net.gens, bus=bus))
    tw, hs = day(short33, hours=6, net=shared)
    a, b = names.index("W4"), names.index("S5")
    for h in hs:
        q_model, q_ac = h["solution"][0]["gen_q_mvar"], h["grid"]["gen_q_mvar"][0]
        assert q_model[[a, b]] == pytest.approx(q_ac[[a, b]], abs=1e-3)
    assert not series(hs, "metrics", "gen_q").any()


# -- state ----------------------------------------------------------------------------------
@needs_highspy
def test_resumed_and_batched_runs_equal_uninterrupted_and_lone_runs(short33, tmp_path):
    def setpoints(hs):
        return np.array([np.concatenate([h["controller"]["gen_p_mw"].ravel(),
                                         h["controller"]["gen_vm_pu"].ravel()]) for h in hs])
    _, whole = day(short33, hours=16)
    tw = build(short33, controller="lqp")
    tw.setup()
    tw.run(9)
    save_state(tmp_path / "ck", tw.scheduler.get_state())      # through JSON and npz
    tw2 = build(short33, controller="lqp")
    tw2.setup()
    tw2.scheduler.set_state(load_state(tmp_path / "ck"))
    rest = []
    tw2.run(7, [lambda t, out: rest.append({"controller": {
        k: np.array(v) for k, v in out["controller"].items()}})])
    assert np.array_equal(setpoints(whole)[9:], setpoints(rest))

    _, batch = day(short33.replace(scenarios=2), hours=6)
    _, alone = day(short33, hours=6, seeds=[short33.seed + 1])
    assert np.array_equal(np.array([h["controller"]["gen_vm_pu"][1] for h in batch]),
                          np.array([h["controller"]["gen_vm_pu"][0] for h in alone]))


# -- construction ----------------------------------------------------------------------------
@needs_highspy
@pytest.mark.parametrize("name, value", [
    ("reserve_margin", -0.1), ("loss_correction", "yes"), ("passes", 0),
    ("branch_sides", 6), ("capability_sides", 2), ("elastic_penalty", 0.0),
    ("voltage_margin_pu", 0.1), ("q_margin", 0.5), ("j_vol_floor", 0.0),
    ("n_quantiles", 0), ("time_limit_s", float("nan")), ("rating_margin", -0.01)])
def test_bad_parameters_are_named(name, value):
    with pytest.raises(ValueError, match=name):
        LinDistFlowController(load_case("ieee33"), **{name: value})


@needs_highspy
def test_a_meshed_network_is_refused():
    net = load_case("ieee33")                   # its five tie switches close five loops
    meshed = dataclasses.replace(net, in_service=np.ones(net.n_branch, dtype=bool))
    with pytest.raises(ValueError, match="LinDistFlow needs a radial feeder"):
        LinDistFlowController(meshed)


def test_missing_highspy_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "highspy", None)     # import highspy raises ImportError
    with pytest.raises(ControllerUnavailable, match="pip install highspy"):
        LinDistFlowController(load_case("ieee33"))
