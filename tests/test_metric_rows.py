"""The metrics component's compiled grading against the numpy statement of the same numbers.

:meth:`twin.components.reward.HourlyMetrics.grade` runs two compiled passes over the rows
(:func:`twin.arrays.metric_rows`); here the same outputs are computed with numpy from
:func:`twin.metrics.hourly_metrics` and :func:`twin.metrics.mismatch_costs`, as the
component computed them before, and every output must be equal bit for bit: unconverged
rows, NaN voltages, units with nothing available, curtailment and a batch included.
"""

from __future__ import annotations

import numpy as np
import pytest

from twin import metrics
from twin.components.reward import OUTPUTS, HourlyMetrics
from twin.grid import load_case


def _numpy_grade(m: HourlyMetrics, inp: dict) -> dict[str, np.ndarray]:
    """The outputs as numpy states them (the component's code before the compiled passes)."""
    ok = np.asarray(inp["converged"], bool)
    ren, th, lb = m.renewable, m.thermal, m.load_bus
    gen_p = inp["gen_p_mw"]
    p_ren, a_ren = gen_p[:, ren], inp["p_avail_mw"][:, ren]
    n_w = inp["wind_p_quantiles_mw"].shape[1]
    r_w, p_w = metrics.mismatch_costs(p_ren[:, :n_w], inp["wind_p_quantiles_mw"])
    r_s, p_s = metrics.mismatch_costs(p_ren[:, n_w:], inp["solar_p_quantiles_mw"])
    reserve, pen = np.concatenate([r_w, r_s], axis=1), np.concatenate([p_w, p_s], axis=1)
    vm_bad = np.asarray(inp["vm_violation"], bool)[:, lb]
    q_bad, br_bad = inp["gen_q_violation"], inp["branch_overload"]
    vm_load = inp["vm_pu"][:, lb]
    violations = {"load_voltage": ok & vm_bad.any(axis=1), "gen_q": ok & q_bad.any(axis=1),
                  "branch_rating": ok & br_bad.any(axis=1), "power_balance": ~ok}
    h = metrics.hourly_metrics(vm_load_pu=vm_load, p_act_ren_mw=np.minimum(p_ren, a_ren),
                               p_avail_ren_mw=a_ren, thermal_cost=inp["thermal_cost_per_h"],
                               ren_cost=reserve + pen, violations=violations, **m.weights)
    s = lambda x: np.add.reduce(np.ascontiguousarray(x), axis=-1)  # noqa: E731
    out = {k: h[k] for k in ("reward", "r_vol", "r_rer", "r_gen", "penalty", "n_violated",
                             "j_vol", "j_rer", "j_gen", "objective")}
    out["reward"] = np.where(ok, h["reward"], h["reward"] - h["r_vol"])
    out["r_vol"] = np.where(ok, h["r_vol"], 0.0)
    out["j_vol"] = np.where(ok, h["j_vol"], np.nan)
    out.update(violations)
    out.update(n_vm_violations=(vm_bad & ok[:, None]).sum(axis=1),
               n_gen_q_violations=(q_bad & ok[:, None]).sum(axis=1),
               n_branch_overloads=(br_bad & ok[:, None]).sum(axis=1),
               p_load_mw=s(inp["p_load_mw"]), p_renewable_avail_mw=s(a_ren),
               p_renewable_mw=s(p_ren), p_curtailed_mw=s(np.maximum(a_ren - p_ren, 0.0)),
               p_thermal_mw=s(gen_p[:, th]), p_slack_mw=inp["slack_p_mw"],
               p_loss_mw=inp["p_loss_mw"], balance_error_mw=inp["balance_error_mw"],
               thermal_cost=s(inp["thermal_cost_per_h"]), renewable_cost=s(reserve + pen),
               vm_min_pu=np.where(ok, vm_load.min(axis=1), np.nan),
               vm_max_pu=np.where(ok, vm_load.max(axis=1), np.nan))
    return out


def _inputs(m: HourlyMetrics, b: int, seed: int) -> dict:
    """A random hour of ``b`` rows: some unconverged, a NaN voltage, curtailment, calm units."""
    net = m.net
    rng = np.random.default_rng(seed)
    g, n_bus, n_br = net.n_gen, net.n_bus, net.n_branch
    n_w, n_s = m.wind.size, m.pv.size
    avail = rng.uniform(0.0, 5.0, (b, g))
    avail[:, m.renewable[::3]] = 0.0                     # nothing available (night PV, calm)
    gen_p = avail * rng.uniform(0.3, 1.2, (b, g))        # curtailed and over the availability
    vm = rng.uniform(0.92, 1.08, (b, n_bus))
    vm[0, 3] = np.nan
    return {"converged": rng.random(b) < 0.7, "vm_pu": vm,
            "vm_violation": rng.random((b, n_bus)) < 0.05,
            "gen_q_violation": rng.random((b, g)) < 0.1,
            "branch_overload": rng.random((b, n_br)) < 0.05, "gen_p_mw": gen_p,
            "p_avail_mw": avail,
            "wind_p_quantiles_mw": np.sort(rng.uniform(0, 5, (b, n_w, 32)), axis=-1),
            "solar_p_quantiles_mw": np.sort(rng.uniform(0, 5, (b, n_s, 16)), axis=-1),
            "thermal_cost_per_h": metrics.thermal_cost(rng.uniform(0, 50, (b, m.thermal.size))),
            "p_load_mw": rng.uniform(0, 10, (b, n_bus)), "p_loss_mw": rng.uniform(0, 1, b),
            "slack_p_mw": rng.normal(0, 20, b), "balance_error_mw": rng.normal(0, 1e-9, b)}


@pytest.mark.parametrize("system", ["ieee33", "ieee118"])
@pytest.mark.parametrize("b", [1, 7])
def test_grade_equals_numpy_bit_for_bit(system, b):
    m = HourlyMetrics("metrics", load_case(system), w_gen=0.02, penalty=-7.0)
    for seed in range(4):
        inp = _inputs(m, b, seed)
        got, want = m.grade(inp), _numpy_grade(m, inp)
        assert list(got) == list(OUTPUTS)
        for k in OUTPUTS:
            a, e = np.asarray(got[k]), np.asarray(want[k])
            assert a.dtype == e.dtype and a.shape == (b,), k
            assert a.tobytes() == e.tobytes(), f"{k}: {a} != {e}"


def test_a_row_of_a_batch_is_the_row_alone():
    m = HourlyMetrics("metrics", load_case("ieee33"))
    inp = _inputs(m, 5, seed=11)
    whole = m.grade(inp)
    for i in range(5):
        alone = m.grade({k: np.asarray(v)[i:i + 1] for k, v in inp.items()})
        for k in OUTPUTS:
            assert np.asarray(whole[k])[i:i + 1].tobytes() == np.asarray(alone[k]).tobytes(), k


def test_terms_of_one_quantile_array_equal_its_parts():
    """The screen hands the quantiles as one (B, N_R, Q) array: the same numbers as parts."""
    m = HourlyMetrics("metrics", load_case("ieee33"))
    inp = _inputs(m, 3, seed=5)
    inp["solar_p_quantiles_mw"] = inp["solar_p_quantiles_mw"][:, :, :8].repeat(4, axis=2)
    gen_p, ren, lb = inp["gen_p_mw"], m.renewable, m.load_bus
    args = (inp["converged"], gen_p[:, ren], inp["p_avail_mw"][:, ren])
    rest = (inp["thermal_cost_per_h"], inp["vm_violation"][:, lb], inp["gen_q_violation"],
            inp["branch_overload"], inp["vm_pu"][:, lb])
    parts = m.terms(*args, (inp["wind_p_quantiles_mw"], inp["solar_p_quantiles_mw"]), *rest)
    whole = m.terms(*args, np.concatenate([inp["wind_p_quantiles_mw"],
                                           inp["solar_p_quantiles_mw"]], axis=1), *rest)
    for k in parts[0]:
        assert parts[0][k].tobytes() == whole[0][k].tobytes(), k
    assert parts[2].tobytes() == whole[2].tobytes() and parts[3].tobytes() == whole[3].tobytes()


def test_bad_shapes_are_refused_by_name():
    m = HourlyMetrics("metrics", load_case("ieee33"))
    inp = _inputs(m, 2, seed=1)
    inp["wind_p_quantiles_mw"] = inp["wind_p_quantiles_mw"][:, :-1]
    with pytest.raises(ValueError, match="quant"):
        m.grade(inp)


@pytest.mark.parametrize("system", ["ieee33", "ieee118"])
@pytest.mark.parametrize("n_q", [1, 5, 8, 13, 32, 200])
def test_the_screens_reward_passes_give_the_components_reward_bit_for_bit(system, n_q):
    """:func:`twin.arrays.reward_args` and :func:`~twin.arrays.reward_from_exp` (the
    metaheuristics' screen) read the whole rows the grid gives and compute the reward alone:
    the component's own reward, bit for bit, for quantile counts on every path of the sum
    (under 8, one block with and without a tail, several blocks), unconverged rows and a NaN."""
    from twin.arrays import reward_args, reward_from_exp
    m = HourlyMetrics("metrics", load_case(system), w_gen=0.02, penalty=-7.0)
    b = 9
    for seed in range(3):
        inp = _inputs(m, b, seed)
        rng = np.random.default_rng(seed)
        quant = np.sort(rng.uniform(0, 5, (b, m.renewable.size, n_q)), axis=-1)
        inp["wind_p_quantiles_mw"] = quant[:, :m.wind.size]
        inp["solar_p_quantiles_mw"] = quant[:, m.wind.size:]
        inp["gen_p_mw"][1, m.renewable[:4]] = quant[1, :4, min(2, n_q - 1)]   # ties
        want = m.grade(inp)["reward"]
        nl, nr, nt = m.load_bus.size, m.renewable.size, m.thermal.size
        args = np.empty((b, nl + 2 * nr + nt))
        n_violated = np.empty(b, np.int64)
        ok = np.asarray(inp["converged"], bool)
        reward_args(ok, inp["vm_pu"], m.load_bus.astype(np.int64), inp["gen_p_mw"],
                    m.renewable.astype(np.int64),
                    np.ascontiguousarray(inp["p_avail_mw"][:, m.renewable]), quant,
                    inp["thermal_cost_per_h"], inp["vm_violation"], inp["gen_q_violation"],
                    inp["branch_overload"], *m.c_mismatch, args, n_violated)
        got = np.empty(b)
        w = m.weights
        reward_from_exp(np.exp(args), n_violated, ok, nl, nr, nt, w["w_vol"], w["w_rer"],
                        w["w_gen"], w["penalty"], got)
        assert got.tobytes() == want.tobytes(), (got, want)
        assert not np.array_equal(n_violated, np.ones(b))       # the classes differ by row
