"""The ``ip`` controller: exact derivatives, a 33-bus day, unservable hours, install hint."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from twin.build import build
from twin.checkpoint import load_state, save_state
from twin.components.thermal import check_schedule
from twin.control import ControllerUnavailable
from twin.grid import load_case
from twin.scenario import ScenarioError, load_scenario, parse_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"
CLASSES = ("load_voltage", "gen_q", "branch_rating", "power_balance")


@pytest.fixture(scope="module")
def cyipopt():
    return pytest.importorskip("cyipopt")


@pytest.fixture(scope="module")
def day33():
    return load_scenario(SCENARIOS / "short_33.yaml", hours=24)


def record(tw, hours):
    """Run ``hours``; keep each hour's observation, setpoints, units, grid and metrics."""
    rows = []
    ctrl = tw.components["controller"]

    def observe(t, out):
        solve = getattr(tw.controller, "last_solve", [{}])
        rows.append({"t": t, "obs": ctrl.last_observation,
                     "solve": [dict(s) for s in solve],
                     **{f"{c}.{k}": np.array(v) for c in ("controller", "thermal", "grid",
                                                           "metrics")
                        for k, v in out[c].items()}})
    tw.run(hours, [observe])
    return rows


@pytest.fixture(scope="module")
def ip_day(cyipopt, day33):
    tw = build(day33, controller="ip")
    tw.setup()
    return tw, record(tw, 24)


@pytest.fixture(scope="module")
def nominal_day(day33):
    tw = build(day33, controller="nominal")
    tw.setup()
    return tw, record(tw, 24)


# -- derivatives ---------------------------------------------------------------------------
def _fd_point(tw, elastic):
    obs = tw.components["controller"].last_observation
    from twin.controllers.ip import InteriorPointController
    ctrl = InteriorPointController(tw.net)
    ctrl.bind(tw.controller.model)
    ctrl.reset(seeds=[0])
    prob = ctrl.nlp(obs, 0, elastic=elastic)
    rng = np.random.default_rng(7)
    x = prob.start(obs, 0, None) + 0.01 * rng.standard_normal(prob.n_x)
    x[prob.var.z.start] = 0.05             # z > 0 inside its bound
    return prob, x, rng.standard_normal(prob.n_g)


def _dense(n_rows, n_cols, rows, cols, vals):
    m = np.zeros((n_rows, n_cols))
    np.add.at(m, (rows, cols), vals)
    return m


@pytest.mark.parametrize("elastic", [False, True], ids=["ipopt", "elastic"])
def test_derivatives_match_finite_differences(cyipopt, ip_day, elastic):
    """Gradient, constraint Jacobian and Hessian of the Lagrangian, exact against central
    differences at a random point of an hour with every kind of row (ieee33)."""
    prob, x, lam = _fd_point(ip_day[0], elastic)
    sigma, h = 0.7, 1e-6
    eye = np.eye(prob.n_x)

    grad = prob.gradient(x)
    fd = np.array([(prob.objective(x + h * e) - prob.objective(x - h * e)) / (2 * h)
                   for e in eye])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7 * np.abs(grad).max())

    def jac(xx):
        rows, cols = prob.jacobianstructure()
        return _dense(prob.n_g, prob.n_x, rows, cols, prob.jacobian(xx))
    j = jac(x)
    fd = np.array([(prob.constraints(x + h * e) - prob.constraints(x - h * e)) / (2 * h)
                   for e in eye]).T
    np.testing.assert_allclose(j, fd, rtol=1e-6, atol=1e-9 * np.abs(j).max())

    rows, cols = prob.hessianstructure()
    assert np.all(rows >= cols), "the Hessian structure is the lower triangle"
    assert len(set(zip(rows.tolist(), cols.tolist()))) == rows.size, "each cell once"
    hl = _dense(prob.n_x, prob.n_x, rows, cols, prob.hessian(x, lam, sigma))
    hess = hl + np.tril(hl, -1).T

    def lagrangian_gradient(xx):
        return sigma * prob.gradient(xx) + jac(xx).T @ lam
    fd = np.array([(lagrangian_gradient(x + h * e) - lagrangian_gradient(x - h * e)) / (2 * h)
                   for e in eye])
    np.testing.assert_allclose(hess, fd, rtol=1e-6, atol=1e-9 * np.abs(hess).max())


# -- a day of the 33-bus system -------------------------------------------------------------
def test_every_hour_solved_and_clean(ip_day):
    """IPOPT succeeds every hour of the day (a thermal and a wind outage included), and the
    twin's own power flow of its setpoints violates no constraint class."""
    tw, rows = ip_day
    for r in rows:
        s = r["solve"][0]
        assert s["status"] == 0, f"hour {r['t']}: {s['status_msg']}"
        for c in CLASSES:
            assert not r[f"metrics.{c}"][0], f"hour {r['t']}: {c} violated"
        assert r["metrics.penalty"][0] == 0.0
    assert not [m for _, m in tw.scheduler.event_log if m.startswith("controller:")]


def test_actions_respect_bounds_and_unit_rules(ip_day):
    tw, rows = ip_day
    gens = tw.net.gens
    for r in rows:
        obs = r["obs"]
        p, v = r["controller.gen_p_mw"], r["controller.gen_vm_pu"]
        assert r["controller.n_clipped"][0] == 0, f"hour {r['t']}: the stage had to clip"
        assert np.all(p >= obs.p_lo_mw - 1e-9) and np.all(p <= obs.p_hi_mw + 1e-9)
        assert np.all(v >= gens.vm_min_pu - 1e-12) and np.all(v <= gens.vm_max_pu + 1e-12)
        # a unit's v is the voltage the twin then finds at its bus (it holds it)
        on = r["grid.gen_in_service"][0]
        np.testing.assert_allclose(r["grid.vm_pu"][0][gens.bus[on]], v[0][on], atol=1e-12)
    th = tw.index["thermal"]
    spec = tw.scenario.thermal
    p_max = gens.p_max_mw[th]
    problems = check_schedule(
        np.array([r["thermal.p_mw"] for r in rows]), np.array([r["thermal.on"] for r in rows]),
        p_min_mw=gens.p_min_mw[th], p_max_mw=p_max, ramp_mw_per_h=spec.ramp_fraction * p_max,
        min_up_h=spec.min_up_h, min_down_h=spec.min_down_h,
        available=np.array([r["obs"].gen_available[:, th] for r in rows]))
    assert problems == []
    # the dispatch the controller asked for is what the committed units delivered
    for r in rows:
        on = r["thermal.on"][0] & r["obs"].thermal_on[0]
        np.testing.assert_allclose(r["thermal.p_mw"][0][on],
                                   r["controller.gen_p_mw"][0][th][on], atol=1e-9)


def test_reported_objective_is_the_twins(ip_day):
    """The objective IPOPT reports is the one the metrics component records for the hour:
    the formulation and the twin agree (power flow, costs, mismatch epigraphs, J_vol)."""
    _, rows = ip_day
    reported = np.array([r["solve"][0]["objective"] for r in rows])
    recorded = np.array([r["metrics.objective"][0] for r in rows])
    np.testing.assert_allclose(reported, recorded, rtol=0, atol=1e-6)


def test_objective_not_above_nominal(ip_day, nominal_day):
    """On the same observation the nominal action, where it is clean, is a feasible point of
    the problem IPOPT solved: the optimum is no worse. And in the hours in which the nominal
    run itself is clean, the ip run's objective is no higher."""
    tw, rows = ip_day
    model, nominal = tw.controller.model, tw.controller.nominal
    n_clean = 0
    for r in rows:
        obs = r["obs"]
        act = nominal.act(obs)
        graded = model.evaluate(obs, act.p_mw, act.vm_pu, act.commit[0], scenario=0)
        if graded["n_violated"][0] == 0:
            n_clean += 1
            assert r["metrics.objective"][0] <= graded["objective"][0] + 1e-7, f"hour {r['t']}"
    assert n_clean >= 1
    _, nom = nominal_day
    clean = [(a, b) for a, b in zip(rows, nom) if b["metrics.n_violated"][0] == 0]
    assert clean, "the nominal run has clean hours to compare with"
    for a, b in clean:
        assert a["metrics.objective"][0] <= b["metrics.objective"][0] + 1e-6, f"hour {a['t']}"


def test_resumed_run_continues_identically(cyipopt, day33, tmp_path):
    """The controller's state (previous solution, multipliers, previous action) round-trips
    through a checkpoint, and a resumed run takes the same decisions."""
    scen = day33.replace(controller=dataclasses.replace(
        day33.controller, name="ip", params={"warm_start": "primal-dual"}))
    full = build(scen)
    full.setup()
    rows_full = record(full, 4)
    part = build(scen)
    part.setup()
    part.run(2)
    save_state(tmp_path / "ckpt", part.scheduler.get_state())
    resumed = build(scen)
    resumed.setup()
    resumed.scheduler.set_state(load_state(tmp_path / "ckpt"))
    rows_res = record(resumed, 2)
    for a, b in zip(rows_full[2:], rows_res):
        assert a["t"] == b["t"]
        np.testing.assert_array_equal(a["controller.gen_p_mw"], b["controller.gen_p_mw"])
        np.testing.assert_array_equal(a["controller.gen_vm_pu"], b["controller.gen_vm_pu"])
        assert a["solve"][0]["iterations"] == b["solve"][0]["iterations"]


def test_units_sharing_a_bus_get_the_twins_reactive_split(cyipopt, day33):
    """W1 moved onto S1's bus: the q the problem gives each unit (its share of the bus's
    reactive power, alpha + beta Q_bus) is the q the twin's power flow attributes to it."""
    net = load_case("ieee33")
    bus = np.array(net.gens.bus)
    w1, s1 = net.gens.name.index("W1"), net.gens.name.index("S1")
    bus[w1] = bus[s1]
    tw = build(day33.replace(hours=3), controller="ip",
               net=dataclasses.replace(net, gens=dataclasses.replace(net.gens, bus=bus)))
    tw.setup()
    seen = []

    def check(t, out):
        prob = tw.controller._nlps[(tw.components["controller"].last_observation
                                    .p_quantiles_mw.shape[-1], False)]
        x = tw.controller._warm[0]["x"]
        q_u = prob.hour.alpha + prob.hour.beta * x[prob.var.q.slice][prob.structure.gb_of]
        np.testing.assert_allclose(q_u, out["grid"]["gen_q_mvar"][0], atol=1e-6)
        assert out["metrics"]["n_violated"][0] == 0
        seen.append(out["grid"]["gen_q_mvar"][0][[w1, s1]])
    tw.run(3, [check])
    assert np.all(np.abs(np.array(seen)) > 1e-4)      # both units take part


# -- hours that cannot be served -----------------------------------------------------------
def test_unservable_hour_gets_least_violating_candidate(cyipopt):
    """Both thermal units out and the load scaled 2.5x: from hour 2 no setpoints keep every
    limit (branch ratings and reactive limits cannot both hold). The run goes on; each such
    hour uses the best-scoring candidate, is penalised, and says so in the event log."""
    scen = parse_scenario({
        "network": "ieee33", "start_hour": 4000, "hours": 3, "seed": 3,
        "load": {"model": "rts79", "peak_scale": 2.5},
        "faults": [{"generator": "T1", "start_h": 0, "duration_h": 24},
                   {"generator": "T2", "start_h": 0, "duration_h": 24}]})
    tw = build(scen, controller="ip")
    tw.setup()
    rows = record(tw, 3)
    msgs = [(t, m) for t, m in tw.scheduler.event_log if m.startswith("controller:")]
    failed = [r for r in rows if r["solve"][0]["status"] != 0]
    assert failed, "the scenario was meant to have an infeasible hour"
    assert {t for t, _ in msgs} == {r["t"] for r in failed}
    assert all("least-violating" in m for _, m in msgs)
    nominal = tw.controller.nominal
    for r in failed:
        s = r["solve"][0]
        assert r["metrics.penalty"][0] < 0
        # the recorded reward is the best candidate's: candidates score what the run records
        assert r["metrics.reward"][0] == pytest.approx(max(s["candidates"].values()), abs=1e-9)
        assert s["candidates"][s["used"]] == pytest.approx(r["metrics.reward"][0], abs=1e-9)
        act = nominal.act(r["obs"])
        graded = tw.controller.model.evaluate(r["obs"], act.p_mw, act.vm_pu, act.commit[0])
        assert r["metrics.n_violated"][0] <= graded["n_violated"][0]


def test_impossible_voltage_limits_are_not_an_error(cyipopt, day33):
    """A bus whose lower voltage limit lies above its upper one: no IPOPT solve can hold it;
    the hour is served by an elastic solution that violates that class only."""
    net = load_case("ieee33")
    vmin = np.array(net.vm_min_pu)
    vmin[18] = 1.06
    tw = build(day33.replace(hours=2), controller="ip",
               net=dataclasses.replace(net, vm_min_pu=vmin))
    tw.setup()
    rows = record(tw, 2)
    for r in rows:
        assert r["metrics.load_voltage"][0]
        assert r["metrics.n_violated"][0] == 1
        assert "voltage soft" in r["solve"][0]["used"]
    msgs = [m for _, m in tw.scheduler.event_log if m.startswith("controller:")]
    assert len(msgs) == 2 and all("leave no room" in m for m in msgs)


# -- construction --------------------------------------------------------------------------
def test_missing_cyipopt_says_how_to_install(monkeypatch, day33):
    from twin.controllers.ip import InteriorPointController
    monkeypatch.setitem(sys.modules, "cyipopt", None)     # import cyipopt -> ImportError
    with pytest.raises(ControllerUnavailable) as err:
        InteriorPointController(load_case("ieee33"))
    msg = str(err.value)
    assert "apt-get install coinor-libipopt-dev liblapack-dev libblas-dev " \
           "libmumps-seq-dev pkg-config" in msg
    assert "pip install cyipopt" in msg and 'pip install -e ".[ip]"' in msg
    with pytest.raises(ScenarioError, match="pip install cyipopt"):
        build(day33, controller="ip")


@pytest.mark.parametrize("param, value", [
    ("hessian", "bfgs"), ("tol", 0.0), ("tol", "small"), ("max_iter", 0), ("max_iter", 2.5),
    ("reserve_margin", -0.1), ("print_level", 13), ("mu_strategy", "fast"),
    ("warm_start", True), ("elastic_penalty", 0.0), ("ipopt_options", {"tol": [1]}),
])
def test_bad_parameters_name_themselves(cyipopt, param, value):
    from twin.controllers.ip import InteriorPointController
    with pytest.raises(ValueError, match=param):
        InteriorPointController(load_case("ieee33"), **{param: value})
