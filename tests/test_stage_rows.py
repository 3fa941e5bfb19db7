"""The controller stage's and the nominal controller's compiled rows against numpy.

The stage assembles the observation's bounds, counts what it had to hold and derives the
thermal requests in compiled helpers; the nominal controller commits and dispatches its
thermal units in others. Each is compared here, bit for bit, with the numpy statement of
the same numbers (the code before the helpers), on random hours with ties, failed units,
zero and negative residuals and setpoints outside their bounds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from twin import control
from twin.arrays import row_sum
from twin.control import Observation
from twin.grid import load_case
from twin.nominal import NominalController, _dispatch_rows, commitment, residual_load
from twin.plant import bound_setpoints, thermal_request


def _numpy_commitment(obs, thermal, residual, margin):
    p_max = np.asarray(obs.p_avail_mw)[:, thermal]
    rank = (-p_max).argsort(axis=1, kind="stable")
    rows = np.arange(rank.shape[0])[:, None]
    cap = p_max[rows, rank]
    covered_before = np.cumsum(cap, axis=1) - cap
    up = np.asarray(obs.gen_available)[:, thermal][rows, rank]
    want = up & (covered_before < np.asarray(residual)[:, None] * (1.0 + margin))
    commit = np.empty_like(want)
    commit[rows, rank] = want
    return commit


def _numpy_dispatch(ctrl, obs, residual, commit):
    th = ctrl.thermal
    on = np.asarray(obs.thermal_on, bool) & commit
    share = np.where(on, ctrl.p_max_th, 0.0)
    total = row_sum(share)[:, None]
    some = total > 0
    part = np.divide(share, total, out=np.zeros_like(share), where=some)
    target = np.where(some, part * np.maximum(residual, 0.0)[:, None], 0.0)
    return np.minimum(np.maximum(target, obs.p_lo_mw[:, th]), obs.p_hi_mw[:, th])


def _observation(net, b: int, rng) -> Observation:
    """An hour's observation with the fields the nominal controller reads; the others empty."""
    kind = np.array(net.gens.kind)
    th = np.flatnonzero(kind == "thermal")
    g = net.n_gen
    avail = rng.uniform(0.0, 20.0, (b, g))
    up = rng.random((b, g)) < 0.8
    avail[:, th] = np.where(up[:, th], net.gens.p_max_mw[th], 0.0)
    avail[0, th[:2]] = avail[0, th[0]]                   # a tie among the ratings
    lo = np.where(rng.random((b, g)) < 0.3, 0.0, rng.uniform(0.0, 5.0, (b, g)))
    hi = lo + rng.uniform(0.0, 30.0, (b, g))
    load = rng.uniform(0.0, 3.0, (b, net.n_bus)) * rng.choice([0.0, 1.0, 10.0], (b, 1))
    none = np.zeros((b, 0))
    return Observation(
        t_h=0.0, hour_of_year=np.zeros(b, np.int64), p_load_mw=load, q_load_mvar=load,
        p_avail_mw=avail, p_lo_mw=lo, p_hi_mw=hi, p_quantiles_mw=avail[..., None],
        thermal_on=rng.random((b, th.size)) < 0.7, thermal_p_mw=none, can_shut_down=none,
        can_start_up=none, vm_pu=none, va_rad=none, branch_p_mw=none, branch_q_mvar=none,
        gen_available=up, v_start_pu=none)


@pytest.mark.parametrize("system", ["ieee33", "ieee69", "ieee118"])
def test_nominal_commits_and_dispatches_as_numpy(system):
    net = load_case(system)
    ctrl = NominalController(net, reserve_margin=0.15)
    rng = np.random.default_rng(3)
    for _ in range(20):
        obs = _observation(net, 6, rng)
        residual = row_sum(obs.p_load_mw) - row_sum(obs.p_avail_mw[:, ctrl.renewable])
        commit = commitment(obs, ctrl.thermal, residual, 0.15)
        want = _numpy_commitment(obs, ctrl.thermal, residual, 0.15)
        assert commit.dtype == want.dtype and np.array_equal(commit, want)
        act = ctrl.act(obs)
        assert np.array_equal(act.commit, want)
        p_th = act.p_mw[:, ctrl.thermal]
        assert p_th.tobytes() == _numpy_dispatch(ctrl, obs, residual, want).tobytes()
        ren = ctrl.renewable
        assert act.p_mw[:, ren].tobytes() == obs.p_hi_mw[:, ren].tobytes()


def _composed_act(ctrl, obs):
    """The nominal action step by step, the public rules one after another (what act() ran
    before its one-pass kernel): residual_load, commitment, the dispatch."""
    p = np.array(obs.p_hi_mw, dtype=float)
    th = ctrl._th_cols
    residual = residual_load(obs, ctrl._ren_cols)
    commit = commitment(obs, th, residual, ctrl.reserve_margin)
    on = np.asarray(obs.thermal_on, bool) & commit
    _dispatch_rows(p, ctrl._th_index, np.ascontiguousarray(on), ctrl.p_max_th,
                   np.ascontiguousarray(residual, dtype=float),
                   np.ascontiguousarray(obs.p_lo_mw[:, th], dtype=float),
                   np.ascontiguousarray(obs.p_hi_mw[:, th], dtype=float))
    return p, np.full(p.shape, ctrl.vm_pu), commit


@pytest.mark.parametrize("system,b", [("ieee33", 1), ("ieee69", 4), ("ieee118", 1),
                                      ("ieee118", 7)])
def test_nominal_one_pass_gives_the_steps_bits(system, b):
    """act()'s one compiled pass (residual, commitment, dispatch) against the public rules
    run one after another, bit for bit, on random hours; and an observation whose arrays are
    read-only or broadcast (made by hand) takes the same numbers (copies or the steps)."""
    net = load_case(system)
    ctrl = NominalController(net, reserve_margin=0.1)
    rng = np.random.default_rng(17)
    th = ctrl.thermal
    seen_inside = 0
    for k in range(30):
        obs = _observation(net, b, rng)
        # loads from below to above the renewables (residuals of both signs) and the units'
        # windows wide enough for the shares to land inside them
        lo, hi = np.array(obs.p_lo_mw), np.array(obs.p_hi_mw)
        p_max = net.gens.p_max_mw[th]
        lo[:, th] = rng.uniform(0.0, 0.3, (b, th.size)) * p_max
        hi[:, th] = lo[:, th] + rng.uniform(0.3, 0.7, (b, th.size)) * p_max
        ren_mw = obs.p_avail_mw[:, ctrl.renewable].sum(axis=1)
        total = ren_mw + rng.uniform(-0.2, 0.8, b) * net.gens.p_max_mw[th].sum()
        spread = rng.uniform(0.1, 1.0, (b, net.n_bus))
        load = spread / spread.sum(axis=1, keepdims=True) * total[:, None]
        obs = dataclasses.replace(obs, p_lo_mw=lo, p_hi_mw=hi, p_load_mw=load)
        if k % 3 == 1:                                   # read-only arrays: copied for the pass
            for a in (obs.p_load_mw, obs.p_avail_mw, obs.p_lo_mw, obs.thermal_on):
                a.setflags(write=False)
        if k % 3 == 2 and b == 1:                        # a load of one row, broadcast
            obs = dataclasses.replace(obs, p_load_mw=obs.p_load_mw[0])
        act = ctrl.act(obs)
        p, vm, commit = _composed_act(ctrl, obs)
        assert act.p_mw.tobytes() == p.tobytes() and act.vm_pu.tobytes() == vm.tobytes()
        assert act.commit.dtype == commit.dtype and np.array_equal(act.commit, commit)
        inside = (p[:, th] > obs.p_lo_mw[:, th]) & (p[:, th] < obs.p_hi_mw[:, th])
        seen_inside += int(inside.sum())
    assert seen_inside >= 5          # the shares themselves compared, not only the bounds


def stage_limits(net):
    return tuple(np.array(a, float) for a in (net.gens.vm_min_pu, net.gens.vm_max_pu))


def test_stage_holds_and_requests_as_numpy():
    """The bounded setpoints (bound_setpoints' bits), the count of held entries and the
    thermal requests: the numpy expressions' numbers, with setpoints outside their bounds,
    -0.0, ties with the bounds and p_max, a NaN kept."""
    net = load_case("ieee118")
    th = np.flatnonzero(np.array(net.gens.kind) == "thermal")
    p_max = net.gens.p_max_mw[th]
    rng = np.random.default_rng(8)
    b, g = 5, net.n_gen
    lo, hi = rng.uniform(0, 5, (b, g)), rng.uniform(5, 50, (b, g))
    for _ in range(20):
        p = rng.uniform(-10, 60, (b, g))
        p[0, :3] = lo[0, :3]
        p[1, th] = p_max
        p[2, th[:2]] = -0.0
        p[3, :4] = hi[3, :4] * (1 + 1e-12)             # held by less than the tolerance
        v = rng.uniform(0.9, 1.1, (b, g))
        commit = rng.random((b, th.size)) < 0.6
        v[4, :3] = net.gens.vm_max_pu[:3]                  # at a voltage limit: a tie
        v[4, 3] = net.gens.vm_min_pu[3]
        v[4, 4] = -0.0                                     # far below: held at the limit
        p_c, v_c = bound_setpoints(net, lo, hi, p, v)
        got = control._held(p, v, lo, hi, *stage_limits(net), commit, th, p_max)
        assert got[0].tobytes() == p_c.tobytes() and got[1].tobytes() == v_c.tobytes()
        clipped, finite, request = got[2:]
        tol = 1e-9
        want = ((np.abs(p_c - p) > tol * (1 + np.abs(p))).sum(axis=1)
                + (np.abs(v_c - v) > tol).sum(axis=1))
        assert finite and np.array_equal(clipped, want)
        assert request.tobytes() == thermal_request(p[:, th], commit, p_max).tobytes()
    p[4, 7] = np.nan
    got = control._held(p, v, lo, hi, *stage_limits(net), commit, th, p_max)
    assert not got[3] and np.isnan(got[0][4, 7])
    assert got[0].tobytes() == bound_setpoints(net, lo, hi, p, v)[0].tobytes()   # NaN kept


def test_observed_bounds_as_numpy():
    """The observation's bounds and quantiles: copies of the inputs, thermal p_max where up."""
    net = load_case("ieee69")
    kind = np.array(net.gens.kind)
    idx = [np.flatnonzero(kind == k) for k in ("thermal", "wind", "pv")]
    p_max = net.gens.p_max_mw[idx[0]]
    rng = np.random.default_rng(1)
    b, g, q = 3, net.n_gen, 7
    up = rng.random((b, g)) < 0.7
    args = [rng.uniform(0, 9, (b, idx[0].size)), rng.uniform(9, 19, (b, idx[0].size)),
            rng.uniform(0, 9, (b, idx[1].size)), rng.uniform(0, 9, (b, idx[1].size, q)),
            rng.uniform(0, 9, (b, idx[2].size)), rng.uniform(0, 9, (b, idx[2].size, q))]
    p_avail, lo, hi, quant = control._observed_bounds(up, p_max, tuple(idx), *args)
    want_avail, want_lo, want_hi = np.zeros((b, g)), np.zeros((b, g)), np.zeros((b, g))
    want_q = np.zeros((b, g, q))
    want_avail[:, idx[0]] = np.where(up[:, idx[0]], p_max, 0.0)
    want_lo[:, idx[0]], want_hi[:, idx[0]] = args[0], args[1]
    want_q[:, idx[0]] = want_avail[:, idx[0], None]
    for k, (a, qa) in zip(idx[1:], (args[2:4], args[4:6])):
        want_avail[:, k] = want_hi[:, k] = a
        want_q[:, k] = qa
    for got, want in ((p_avail, want_avail), (lo, want_lo), (hi, want_hi), (quant, want_q)):
        assert got.tobytes() == want.tobytes()
