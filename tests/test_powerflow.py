"""Invariants of the AC power flow: balance, batch = single, methods agree, bounded divergence."""


import numpy as np
import pytest

from twin.grid import load_case, solve, solve_batch

SYSTEMS = ["ieee33", "ieee69", "ieee118"]


def random_points(net, rng, b, v_spread_pu=0.002):
    """B random operating points: loads x 0.3-1.3, units at random p inside their limits and
    voltage setpoints within ``v_spread_pu`` of the voltage the bus has with the units in PQ
    mode at q = 0, clipped to the units' limits.

    Setpoints drawn independently over the whole 0.95-1.05 band have no power-flow solution
    on these feeders (neighbouring voltage-holding units would exchange hundreds of MVAr), so
    the draw stays near the natural voltage profile; see the grid core's notes.
    """
    g = net.gens
    scale = rng.uniform(0.3, 1.3, size=(b, 1)) * rng.uniform(0.9, 1.1, size=(b, net.n_bus))
    p = rng.uniform(g.p_min_mw, g.p_max_mw, size=(b, net.n_gen))
    pts = dict(p_load_mw=net.p_load_mw * scale, q_load_mvar=net.q_load_mvar * scale, gen_p_mw=p)
    natural = solve_batch(net, voltage_control=np.zeros(net.n_gen, bool),
                          gen_q_mvar=np.zeros(net.n_gen), **pts)
    assert natural.converged.all()
    v = natural.vm_pu[:, g.bus] + rng.uniform(-v_spread_pu, v_spread_pu, size=(b, net.n_gen))
    pts["gen_vm_pu"] = np.clip(v, g.vm_min_pu, g.vm_max_pu)
    return pts


def converged_points(net, rng, b):
    """Random points (see :func:`random_points`) of which at least 80 % converge; those rows."""
    pts = random_points(net, rng, b)
    ok = solve_batch(net, **pts).converged
    assert ok.mean() >= 0.8
    return {k: v[ok] for k, v in pts.items()}


@pytest.fixture(scope="module", params=SYSTEMS)
def net(request):
    return load_case(request.param)


def test_power_balance_every_solve(net):
    pts = converged_points(net, np.random.default_rng(1), 50)
    res = solve_batch(net, **pts)
    assert res.converged.all()
    assert np.max(np.abs(res.balance_error_mw)) < 1e-8
    # reactive balance too: slack + units = load + losses (no shunts in these cases)
    q_err = (res.slack_q_mvar + res.gen_q_mvar.sum(axis=1) - pts["q_load_mvar"].sum(axis=1)
             - res.q_loss_mvar)
    assert np.max(np.abs(q_err)) < 1e-8


def test_batch_equals_single_solves(net):
    pts = random_points(net, np.random.default_rng(2), 40)
    batch = solve_batch(net, **pts)
    for b in range(40):
        one = solve(net, **{k: v[b] for k, v in pts.items()})
        assert one.converged == batch.converged[b]
        assert np.max(np.abs(one.vm_pu - batch.vm_pu[b])) < 1e-9
        assert np.max(np.abs(one.va_rad - batch.va_rad[b])) < 1e-9
        assert one.p_loss_mw == pytest.approx(batch.p_loss_mw[b], abs=1e-9)


def test_batch_row_indexing_gives_single_result(net):
    pts = random_points(net, np.random.default_rng(3), 5)
    batch = solve_batch(net, **pts)
    row = batch[3]
    assert not row.batched and row.vm_pu.shape == (net.n_bus,)
    assert row.p_loss_mw == pytest.approx(batch.p_loss_mw[3], rel=1e-13)


def test_radial_and_general_newton_agree(net):
    pts = converged_points(net, np.random.default_rng(4), 10)
    a = solve_batch(net, method="radial", **pts)
    b = solve_batch(net, method="newton", **pts)
    assert a.converged.all() and b.converged.all()
    assert np.max(np.abs(a.v - b.v)) < 1e-9
    np.testing.assert_array_equal(a.iterations, b.iterations)


def test_pv_units_hold_their_setpoints_and_pq_units_their_q(net):
    rng = np.random.default_rng(5)
    pts = converged_points(net, rng, 20)
    pts = {k: v[0] for k, v in pts.items()}
    res = solve(net, **pts)
    assert res.converged
    np.testing.assert_allclose(res.vm_pu[net.gens.bus], pts["gen_vm_pu"], atol=1e-12)
    q_set = rng.uniform(-0.1, 0.1, net.n_gen)
    res = solve(net, **pts, gen_q_mvar=q_set, voltage_control=np.zeros(net.n_gen, bool))
    assert res.converged
    np.testing.assert_allclose(res.gen_q_mvar, q_set, atol=1e-12)
    # a PQ unit's bus injection equals its (p, q) less the bus load
    b = net.gens.bus
    np.testing.assert_allclose(res.q_inj_mvar[b], q_set - pts["q_load_mvar"][b], atol=1e-7)


def test_out_of_service_units_inject_nothing(net):
    off = np.zeros(net.n_gen, bool)
    base = solve(load_case(net.notes["case"], base_mva=net.base_mva))
    res = solve(net, gen_in_service=off, gen_p_mw=np.ones(net.n_gen))
    assert res.converged
    np.testing.assert_allclose(res.vm_pu, base.vm_pu, atol=1e-12)
    np.testing.assert_array_equal(res.gen_q_mvar, 0.0)


def test_warm_start_from_a_nearby_point_needs_fewer_iterations(net):
    pts = converged_points(net, np.random.default_rng(6), 20)
    one = {k: v[0] for k, v in pts.items()}
    first = solve(net, **one)
    nearby = dict(one, p_load_mw=one["p_load_mw"] * 1.01, q_load_mvar=one["q_load_mvar"] * 1.01)
    cold = solve(net, **nearby)
    warm = solve(net, **nearby, v_init=first.v)
    assert warm.converged and cold.converged and warm.n_iter < cold.n_iter
    np.testing.assert_allclose(warm.vm_pu, cold.vm_pu, atol=1e-9)


def test_reactive_limits_follow_the_inverter_circle():
    net = load_case("ieee33")
    g = net.gens
    wind = g.kind.index("wind")
    p = g.p_set_mw.copy()
    p[wind] = g.p_max_mw[wind]
    res = solve(net, gen_p_mw=p)
    lo, hi = res.gen_q_limits_mvar
    s = g.s_max_mva[wind]
    assert hi[wind] == pytest.approx(np.sqrt(s ** 2 - p[wind] ** 2))
    assert lo[wind] == pytest.approx(-hi[wind])
    thermal = g.kind.index("thermal")
    assert (lo[thermal], hi[thermal]) == (g.q_min_mvar[thermal], g.q_max_mvar[thermal])
    outside = (res.gen_q_mvar < lo - 1e-6) | (res.gen_q_mvar > hi + 1e-6)
    np.testing.assert_array_equal(res.gen_q_violation, outside)


@pytest.mark.parametrize("factor", [3.0, 4.0, 5.0])
def test_near_collapse_reports_non_convergence_in_bounded_time(factor):
    net = load_case("case118zh")
    res = solve(net, p_load_mw=net.p_load_mw * factor, q_load_mvar=net.q_load_mvar * factor)
    assert not res.converged
    assert res.n_iter <= 20       # the bound on the iterations is the bound on the time
    for a in (res.vm_pu, res.va_rad, res.p_loss_mw, res.mismatch_mva, res.slack_p_mw):
        assert np.all(np.isfinite(a))
    assert res.mismatch_mva > 1e-3


def test_batch_with_diverging_rows_keeps_the_others():
    net = load_case("case118zh")
    scale = np.array([1.0, 4.0, 0.5, 5.0])[:, None]
    res = solve_batch(net, p_load_mw=net.p_load_mw * scale, q_load_mvar=net.q_load_mvar * scale)
    np.testing.assert_array_equal(res.converged, [True, False, True, False])
    assert np.all(np.isfinite(res.vm_pu))
    assert res[0].p_loss_mw == pytest.approx(solve(net).p_loss_mw, rel=1e-12)


def test_input_shapes_are_checked():
    net = load_case("ieee33")
    with pytest.raises(ValueError, match="p_load_mw"):
        solve(net, p_load_mw=np.ones(5))
    with pytest.raises(ValueError, match="method"):
        solve(net, method="gauss")
    p = net.gens.p_set_mw.copy()
    p[3] = np.nan
    with pytest.raises(ValueError, match="gen_p_mw: not a finite number at row 0, column 3"):
        solve(net, gen_p_mw=p)
    with pytest.raises(ValueError, match="slack_vm_pu"):
        solve(net, slack_vm_pu=-1.0)


def test_result_tables_have_one_row_per_element():
    net = load_case("ieee69")
    res = solve(net)
    assert len(res.bus_table()) == net.n_bus
    br = res.branch_table()
    assert len(br) == net.n_branch
    assert br.loading_percent.notna().all()
    assert len(res.gen_table()) == net.n_gen


def test_enforced_q_limits_hold_units_at_their_limits(net):
    pts = converged_points(net, np.random.default_rng(7), 30)
    free = solve_batch(net, **pts)
    assert free.gen_q_violation.any()  # the draw does push units past their limits
    res = solve_batch(net, **pts, enforce_q_limits=True)
    ok = res.converged
    assert ok.mean() >= 0.8
    lo, hi = res.gen_q_limits_mvar
    q = res.gen_q_mvar
    assert not res.gen_q_violation[ok].any()
    lim = res.gen_q_limited & ok[:, None]
    assert lim.any()
    at_limit = np.isclose(q, lo, atol=1e-9) | np.isclose(q, hi, atol=1e-9)
    assert at_limit[lim].all()
    # units that were not switched still hold their setpoints
    hold = ~res.gen_q_limited & ok[:, None]
    vm_units = res.vm_pu[:, net.gens.bus]
    np.testing.assert_allclose(vm_units[hold], pts["gen_vm_pu"][hold], atol=1e-10)
    assert np.max(np.abs(res.balance_error_mw[ok])) < 1e-8
    # a single solve gives the same as its row of the batch
    one = solve(net, **{k: v[0] for k, v in pts.items()}, enforce_q_limits=True)
    np.testing.assert_allclose(one.vm_pu, res.vm_pu[0], atol=1e-9)
    np.testing.assert_array_equal(one.gen_q_limited, res.gen_q_limited[0])


def test_units_sharing_a_bus_split_its_reactive_power_by_range():
    import dataclasses

    from twin.grid import Generators

    base = load_case("ieee33")
    g = base.gens
    extra = {f.name: getattr(g, f.name) for f in dataclasses.fields(Generators)}
    # a second unit on T1's bus with another reactive range and the same setpoint
    for k, v in extra.items():
        extra[k] = tuple(v) + (v[0],) if isinstance(v, tuple) else np.append(v, v[0])
    extra["name"] = g.name + ("T1b",)
    extra["q_min_mvar"] = np.append(g.q_min_mvar, -0.1)
    extra["q_max_mvar"] = np.append(g.q_max_mvar, 0.3)
    extra["p_set_mw"] = np.append(g.p_set_mw, 0.0)  # reactive support only
    extra["p_min_mw"] = np.append(g.p_min_mw, 0.0)
    net = dataclasses.replace(base, gens=Generators(**extra))
    res = solve(net)
    assert res.converged
    q = res.gen_q_mvar
    q_bus = q[0] + q[-1]
    lo, hi = net.gens.q_min_mvar[[0, -1]], net.gens.q_max_mvar[[0, -1]]
    expect = lo + (q_bus - lo.sum()) * (hi - lo) / (hi - lo).sum()
    np.testing.assert_allclose([q[0], q[-1]], expect, atol=1e-12)
    # the two units together carry what one unit alone would
    alone = solve(base)
    assert q_bus == pytest.approx(alone.gen_q_mvar[0], abs=1e-8)
    # different setpoints on one bus are refused
    v = np.append(g.vm_set_pu, 1.01)
    with pytest.raises(ValueError, match="different voltage setpoints"):
        solve(net, gen_vm_pu=v)
