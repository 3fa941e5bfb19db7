"""The grid's outputs in one pass (PowerFlowResult.derive, twin.plant.grid_outputs) give the
bits of the quantities written out plainly, one by one, as the results derived them before."""

import dataclasses
import math

import numpy as np
import pytest

from twin.grid import Generators, load_case, solve_batch
from twin.grid.powerflow import PreparedRows
from twin.grid.results import DERIVED
from twin.plant import GRADED_GRID_PORTS, GRID_RESULTS, grid_outputs, solve_hour


def plain(res) -> dict[str, np.ndarray]:
    """Each quantity on its own, from the solved voltages, in the results' arithmetic."""
    net, v = res.net, res._v
    base = net.base_mva
    s_inj = v * np.conj((net.ybus @ v.T).T) * base
    yff, yft, ytf, ytt = net.branch_admittance
    vf, vt = v[:, net.f_bus], v[:, net.t_bus]
    sf = vf * np.conj(yff * vf + yft * vt) * base
    st = vt * np.conj(ytf * vf + ytt * vt) * base
    s_big = np.maximum(np.abs(sf), np.abs(st))
    k = net.slack
    slack_p = s_inj[:, k].real + res._p_load[:, k]
    p_loss = np.add.reduce(np.ascontiguousarray((sf + st).real), axis=-1)
    vm = np.abs(v)
    bad_v = (vm < net.vm_min_pu - 1e-9) | (vm > net.vm_max_pu + 1e-9)
    bad_v[:, k] = False
    gens = net.gens
    pv = res._gen_pv
    q_fixed = res._gen_q_set * (res._gen_on & ~pv)
    q_min = np.where(pv, gens.q_min_mvar, 0.0)
    cg = net._gen_incidence
    q_bus = s_inj.imag + res._q_load - q_fixed @ cg
    w = pv * np.maximum(gens.q_max_mvar - gens.q_min_mvar, 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(pv, w / ((w @ cg) @ cg.T), 0.0)
    q = q_fixed + q_min + share * ((q_bus - q_min @ cg) @ cg.T)
    if not net._shared_gen_buses:
        b = gens.bus
        rest = (s_inj.imag[:, b] + res._q_load[:, b]) - q_fixed - q_min
        q = q_fixed + q_min + np.where(pv, 1.0, 0.0) * rest
    circle = np.sqrt(np.maximum(gens.s_max_mva ** 2 - res._gen_p ** 2, 0.0))
    lo, hi = np.maximum(gens.q_min_mvar, -circle), np.minimum(gens.q_max_mvar, circle)

    def rsum(x):
        return np.add.reduce(np.ascontiguousarray(x), axis=-1)
    return {
        "vm_pu": vm, "va_rad": np.angle(v), "converged": res._status == 0,
        "n_iter": res._iters, "p_loss_mw": p_loss, "q_loss_mvar": rsum((sf + st).imag),
        "slack_p_mw": slack_p, "slack_q_mvar": s_inj[:, k].imag + res._q_load[:, k],
        "balance_error_mw": (slack_p + rsum(res._gen_p) - rsum(res._p_load) - p_loss
                             - rsum(vm ** 2 * net.gs_mw)),
        "gen_p_mw": res._gen_p, "gen_q_mvar": q,
        "gen_q_violation": ((q < lo - 1e-6) | (q > hi + 1e-6)) & res._gen_on,
        "vm_violation": bad_v, "p_from_mw": sf.real, "q_from_mvar": sf.imag,
        "loading_percent": 100.0 * s_big / net.rate_mva,
        "branch_overload": s_big > net.rate_mva * (1 + 1e-9),
    }


def same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def shared_bus_net():
    """ieee33 with a second unit on T1's bus (another reactive range) and a shunt conductance
    at two buses: the general sharing rule and the shunts' term of the balance."""
    base = load_case("ieee33")
    g = base.gens
    extra = {f.name: getattr(g, f.name) for f in dataclasses.fields(Generators)}
    for key, val in extra.items():
        extra[key] = tuple(val) + (val[0],) if isinstance(val, tuple) else np.append(val, val[0])
    extra["name"] = g.name + ("T1b",)
    extra["q_min_mvar"] = np.append(g.q_min_mvar, -0.1)
    extra["q_max_mvar"] = np.append(g.q_max_mvar, 0.3)
    extra["p_set_mw"] = np.append(g.p_set_mw, 0.0)
    extra["p_min_mw"] = np.append(g.p_min_mw, 0.0)
    gs = np.array(base.gs_mw)
    gs[[5, 17]] = [0.01, 0.02]
    return dataclasses.replace(base, gens=Generators(**extra), gs_mw=gs)


def shunt_net():
    """ieee118 with a shunt conductance at two buses, every unit alone at its bus: the
    compiled units' pass with the balance's shunt term added apart."""
    base = load_case("ieee118")
    gs = np.array(base.gs_mw)
    gs[[5, 17]] = [0.01, 0.02]
    return dataclasses.replace(base, gs_mw=gs)


def points(net, rng, b):
    scale = rng.uniform(0.4, 1.4, size=(b, 1)) * rng.uniform(0.9, 1.1, size=(b, net.n_bus))
    on = rng.uniform(size=(b, net.n_gen)) > 0.15
    return solve_batch(net, p_load_mw=net.p_load_mw * scale, q_load_mvar=net.q_load_mvar * scale,
                       gen_in_service=on)


@pytest.mark.parametrize("case", ["ieee33", "ieee118", "shared", "shunt"])
@pytest.mark.parametrize("b", [1, 5])
def test_one_pass_gives_each_quantity_bit_for_bit(case, b):
    net = {"shared": shared_bus_net, "shunt": shunt_net}.get(case, lambda: load_case(case))()
    assert net._shared_gen_buses == (case == "shared")
    assert net._has_shunt_conductance == (case in ("shared", "shunt"))
    rng = np.random.default_rng(7)
    res = points(net, rng, b)
    want = plain(res)
    got = res.derive(sorted(DERIVED))
    for name in DERIVED:
        assert same_bits(got[name], want[name]), name
        assert same_bits(getattr(res, name), want[name]), name      # the properties too
    # a subset: only those, in the order asked, the same bits
    sub = ["gen_q_violation", "balance_error_mw", "mismatch_mva"]
    part = res.derive(sub)
    assert list(part) == sub
    assert same_bits(part["gen_q_violation"], want["gen_q_violation"])
    assert same_bits(part["balance_error_mw"], want["balance_error_mw"])
    assert same_bits(part["mismatch_mva"], res.mismatch_mva)


def test_grid_outputs_name_the_ports():
    net = load_case("ieee69")
    res = points(net, np.random.default_rng(3), 3)
    want = plain(res)
    out = grid_outputs(res)
    assert list(out) == list(GRID_RESULTS)
    for port, attr in GRID_RESULTS.items():
        assert same_bits(out[port], want[attr]), port
    graded = grid_outputs(res, GRADED_GRID_PORTS)
    assert list(graded) == list(GRADED_GRID_PORTS)
    with pytest.raises(ValueError, match="batched"):
        res[0].derive(["vm_pu"])
    assert math.isfinite(float(res[0].balance_error_mw))


def _assert_same_result(got, want):
    """Two power-flow results field by field, arrays bit for bit."""
    for f in dataclasses.fields(want):
        x, y = getattr(want, f.name), getattr(got, f.name)
        if isinstance(x, np.ndarray):
            assert same_bits(x, y), f.name
        elif f.name != "net":
            assert x == y, f.name


@pytest.mark.parametrize("case,method,enforce", [("ieee33", "radial", False),
                                                 ("ieee118", "auto", True),
                                                 ("ieee69", "newton", False)])
def test_prepared_rows_solve_as_the_general_path_bit_for_bit(case, method, enforce):
    net = load_case(case)
    rng = np.random.default_rng(11)
    b = 4
    scale = rng.uniform(0.4, 1.4, size=(b, 1))
    args = dict(p_load_mw=net.p_load_mw * scale, q_load_mvar=net.q_load_mvar * scale,
                gen_p_mw=rng.uniform(net.gens.p_min_mw, net.gens.p_max_mw, (b, net.n_gen)),
                gen_vm_pu=np.broadcast_to(net.gens.vm_set_pu, (b, net.n_gen)).copy(),
                gen_in_service=rng.uniform(size=(b, net.n_gen)) > 0.1,
                v_init=np.ones((b, net.n_bus), complex) * (1 - 0.01j))
    options = dict(method=method, tol_mva=1e-8, max_iter=20, enforce_q_limits=enforce)
    # the network's own reactive setpoints and control given: solve_batch's general path
    want = solve_batch(net, **args, **options, gen_q_mvar=net.gens.q_set_mvar,
                       voltage_control=net.gens.voltage_control)
    flow = PreparedRows(net, b, **options)
    for _ in range(2):                                   # and again: nothing carried over
        _assert_same_result(flow.solve(**args), want)
    # solve_batch given only the hour's arguments, and the hour's function, take that path
    assert same_bits(solve_batch(net, **args, **options).v, want.v)
    hour = solve_hour(net, p_load_mw=args["p_load_mw"], q_load_mvar=args["q_load_mvar"],
                      gen_p_mw=args["gen_p_mw"], gen_vm_pu=args["gen_vm_pu"],
                      gen_in_service=args["gen_in_service"], v_start=args["v_init"],
                      options=options)
    assert same_bits(hour.v, want.v) and same_bits(hour.iterations, want.iterations)
    bad = dict(args, gen_vm_pu=np.where(np.arange(net.n_gen) == 2, np.nan, args["gen_vm_pu"]))
    with pytest.raises(ValueError, match=r"gen_vm_pu: not a finite number at row 0, column 2"):
        flow.solve(**bad)
    with pytest.raises(ValueError, match=r"p_load_mw: expected shape"):
        flow.solve(**dict(args, p_load_mw=args["p_load_mw"][:, :3]))


@pytest.mark.parametrize("case,method", [("ieee33", "radial"), ("ieee118", "auto"),
                                         ("ieee69", "newton")])
def test_prepared_rows_hold_every_units_q_as_the_general_path_bit_for_bit(case, method):
    """solve_pq: solve_batch with the units' q given and no unit holding a voltage (what the
    reactive mapping solves every hour), field by field; a bad q is named."""
    net = load_case(case)
    rng = np.random.default_rng(12)
    b = 3
    scale = rng.uniform(0.4, 1.4, size=(b, 1))
    args = dict(p_load_mw=net.p_load_mw * scale, q_load_mvar=net.q_load_mvar * scale,
                gen_p_mw=rng.uniform(net.gens.p_min_mw, net.gens.p_max_mw, (b, net.n_gen)),
                gen_q_mvar=rng.uniform(-0.2, 0.2, (b, net.n_gen)),
                gen_in_service=rng.uniform(size=(b, net.n_gen)) > 0.1,
                v_init=np.ones((b, net.n_bus), complex) * (1 - 0.01j))
    options = dict(method=method, tol_mva=1e-8, max_iter=20)
    want = solve_batch(net, **args, **options, voltage_control=np.zeros((b, net.n_gen), bool))
    flow = PreparedRows(net, b, **options)
    for _ in range(2):                                   # and again: nothing carried over
        _assert_same_result(flow.solve_pq(**args), want)
    bad = dict(args, gen_q_mvar=np.where(np.arange(net.n_gen) == 1, np.inf, args["gen_q_mvar"]))
    with pytest.raises(ValueError, match=r"gen_q_mvar: not a finite number at row 0, column 1"):
        flow.solve_pq(**bad)


def test_one_pass_at_the_capability_circle_an_unrated_branch_and_shared_inputs():
    """The compiled parts of the pass (twin.grid._derived._flow_rows, _unit_rows) where their
    rules bite: inverter units at and beyond their rating (the circle clipped to 0), an unrated
    branch (inf: loading 0), and inputs broadcast to the rows (read-only views), bit for bit."""
    base = load_case("ieee33")
    rate = np.array(base.rate_mva)
    rate[3] = np.inf
    net = dataclasses.replace(base, rate_mva=rate)
    g = net.gens
    inverter = np.isfinite(g.s_max_mva)
    rng = np.random.default_rng(11)
    b = 4
    p = np.where(inverter, rng.uniform(0.0, 1.5, size=(b, net.n_gen)) * np.where(
        inverter, g.s_max_mva, 0.0), g.p_set_mw)
    p[0, inverter] = g.s_max_mva[inverter]                 # exactly at the rating: circle 0
    on = np.ones(net.n_gen, bool)
    on[-1] = False                                          # (n_gen,): broadcast to the rows
    res = solve_batch(net, p_load_mw=net.p_load_mw, q_load_mvar=net.q_load_mvar, gen_p_mw=p,
                      gen_in_service=on, v_init=np.ones((b, net.n_bus), complex))
    want = plain(res)
    got = res.derive(sorted(DERIVED))
    for name in DERIVED:
        assert same_bits(got[name], want[name]), name
    assert (got["loading_percent"][:, 3] == 0.0).all() and not got["branch_overload"][:, 3].any()
    assert got["gen_q_violation"].any() and not got["gen_q_violation"][:, -1].any()


@pytest.mark.parametrize("name,bad", [("p_load_mw", np.nan), ("q_load_mvar", np.inf),
                                      ("gen_p_mw", -np.inf), ("gen_vm_pu", np.nan),
                                      ("v_init", complex(1.0, np.nan)),
                                      ("v_init", complex(np.inf, 0.0))])
def test_the_hours_rows_checked_in_one_call_name_the_first_bad_number(name, bad):
    """PreparedRows checks the five arrays of numbers in one compiled call; a NaN or an
    infinity anywhere (a complex start's either part) is named with its row and column, as the
    one-by-one check names it, and the arguments before it (finite) are not blamed."""
    net = load_case("ieee33")
    b = 3
    args = dict(p_load_mw=np.tile(net.p_load_mw, (b, 1)), q_load_mvar=np.tile(net.q_load_mvar, (b, 1)),
                gen_p_mw=np.tile(net.gens.p_set_mw, (b, 1)),
                gen_vm_pu=np.tile(net.gens.vm_set_pu, (b, 1)),
                gen_in_service=np.ones((b, net.n_gen), bool),
                v_init=np.ones((b, net.n_bus), complex))
    flow = PreparedRows(net, b)
    ok = flow.solve(**args)
    assert ok.converged.all()
    a = np.array(args[name])
    a[2, 1] = bad
    a[2, 3] = bad                                         # the first one is named
    with pytest.raises(ValueError, match=rf"^{name}: not a finite number at row 2, column 1$"):
        flow.solve(**dict(args, **{name: a}))


def test_derive_keys_name_the_returned_entries():
    """derive(names, keys): the same arrays under the keys given, in the names' order; a count
    that does not match is refused."""
    net = load_case("ieee33")
    res = solve_batch(net, p_load_mw=np.tile(net.p_load_mw, (2, 1)))
    names = ("p_from_mw", "vm_pu", "gen_q_mvar")
    plain_got = res.derive(names)
    keyed = res.derive(names, ("a", "b", "c"))
    assert list(keyed) == ["a", "b", "c"]
    for n, k in zip(names, ("a", "b", "c")):
        assert same_bits(plain_got[n], keyed[k])
    with pytest.raises(ValueError, match="2 keys for 3 names"):
        res.derive(names, ("a", "b"))
