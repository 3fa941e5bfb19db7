"""Metrics of twin.metrics against hand-computed values, closed forms and the batching contract."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.metrics import (evaluation_summary, hourly_metrics, mismatch_costs,
                          reward_bounds, thermal_cost)

KEYS = ("j_vol", "j_rer", "j_rer_units", "j_gen", "r_vol", "r_rer", "r_gen",
        "n_violated", "penalty", "reward", "objective")


def _inputs(b: int, n_l: int = 6, n_r: int = 4, n_t: int = 2, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    avail = rng.uniform(0.0, 2.0, (b, n_r))
    avail[:, 0] = 0.0                                   # a unit with nothing available
    return dict(vm_load_pu=rng.uniform(0.93, 1.06, (b, n_l)),
                p_act_ren_mw=avail * rng.uniform(0.5, 1.0, (b, n_r)),
                p_avail_ren_mw=avail,
                thermal_cost=thermal_cost(rng.uniform(0.0, 3.0, (b, n_t))),
                ren_cost=rng.uniform(0.0, 1.0, (b, n_r)),
                violations={"load_voltage": rng.random(b) < 0.5,
                            "branch_rating": rng.random(b) < 0.5})


def test_j_vol_hand_computed():
    vm = np.array([[1.0, 0.97, 1.04, 0.99]])
    out = hourly_metrics(**{**_inputs(1, n_l=4), "vm_load_pu": vm})
    assert out["j_vol"].shape == (1,)
    assert out["j_vol"][0] == pytest.approx(math.sqrt(0.03**2 + 0.04**2 + 0.01**2), rel=1e-12)
    assert out["r_vol"][0] == pytest.approx(
        math.sqrt(1 + math.exp(-0.0009) + math.exp(-0.0016) + math.exp(-0.0001)), rel=1e-12)


def test_j_rer_curtailment_and_zero_availability():
    act = np.array([[0.5, 0.0, 2.0, 0.0]])
    avail = np.array([[1.0, 0.0, 2.0, 4.0]])           # 50 %, nothing available, full, fully curtailed
    base = _inputs(1, n_r=4)
    out = hourly_metrics(**{**base, "p_act_ren_mw": act, "p_avail_ren_mw": avail})
    assert out["j_rer"][0] == pytest.approx(0.5 + 1.0 + 1.0 + 0.0, rel=1e-15)
    assert out["j_rer_units"][0] == 3
    assert out["r_rer"][0] == pytest.approx(math.exp(0.5) + 2 * math.e + 1.0, rel=1e-12)


def test_ideal_point_reaches_reward_bounds():
    n_l, n_w, n_s, n_t = 32, 5, 5, 2
    b = 3
    avail = np.full((b, n_w + n_s), 1.5)
    out = hourly_metrics(vm_load_pu=np.ones((b, n_l)), p_act_ren_mw=avail, p_avail_ren_mw=avail,
                         thermal_cost=np.zeros((b, n_t)), ren_cost=np.zeros((b, n_w + n_s)),
                         violations={"load_voltage": np.zeros(b, bool)})
    bound = reward_bounds(n_l, n_w, n_s, n_t)
    assert bound == pytest.approx(math.sqrt(32) + 10 * math.e + 0.12, rel=1e-15)
    np.testing.assert_allclose(out["reward"], bound, rtol=1e-14)
    np.testing.assert_allclose(out["r_vol"] + out["r_rer"] + out["r_gen"], bound, rtol=1e-14)
    assert np.all(out["j_vol"] == 0.0) and np.all(out["j_gen"] == 0.0)
    np.testing.assert_allclose(out["objective"], -1.0, rtol=1e-15)   # -w_rer/N_R * N_R
    # Any deviation from the ideal point lowers the reward.
    worse = hourly_metrics(**_inputs(b, n_l=n_l, n_r=n_w + n_s, n_t=n_t))
    assert np.all(worse["reward"] < bound)


def test_paper_scores_exceed_the_maximum():
    # Table eval_res "Ours" SCOREs over T_end = 100 hours: above the reward's ceiling.
    for n_l, n_t, n_r, score in ((32, 2, 5, 4015), (68, 3, 10, 7757), (117, 4, 15, 14384)):
        assert 100 * reward_bounds(n_l + 1, n_r, n_r, n_t) < score


def test_penalty_counts_classes_not_buses():
    b = 4
    viol = {"load_voltage": np.array([0, 1, 1, 1], bool),
            "gen_q": np.array([0, 0, 1, 1], bool),
            "branch_rating": np.array([0, 0, 0, 1], bool),
            "power_balance": np.array([0, 0, 0, 1], bool)}
    base = {**_inputs(b), "violations": viol}
    out = hourly_metrics(**base)
    np.testing.assert_array_equal(out["n_violated"], [0, 1, 2, 4])
    np.testing.assert_array_equal(out["penalty"], [0.0, -10.0, -20.0, -40.0])
    clean = hourly_metrics(**{**base, "violations": {}})
    np.testing.assert_array_equal(out["reward"], clean["reward"] + out["penalty"])
    with pytest.raises(ValueError, match="gen_q"):
        hourly_metrics(**{**base, "violations": {"gen_q": np.zeros(b + 1, bool)}})


def test_thermal_cost_and_off_units():
    p = np.array([[0.0, 2.0, 10.0]])
    np.testing.assert_allclose(thermal_cost(p), [[0.0, 0.0175 * 4 + 3.5, 1.75 + 17.5]], rtol=1e-15)
    on = np.array([[True, False, True]])
    np.testing.assert_array_equal(thermal_cost(p, c=5.0, on=on),
                                  [[5.0, 0.0, 0.0175 * 100 + 17.5 + 5.0]])


def test_mismatch_costs_uniform_closed_form():
    q, cap = 20000, 4.0
    w = (np.arange(q) + 0.5) / q * cap                  # midpoint quantiles of U[0, cap]
    p = np.array([[0.5, 1.0, 2.0, 3.5]])
    quant = np.broadcast_to(w, p.shape + (q,))
    reserve, penalty = mismatch_costs(p, quant)
    np.testing.assert_allclose(reserve, 1.5 * p**2 / (2 * cap), rtol=1e-7)
    np.testing.assert_allclose(penalty, 3.0 * (cap - p) ** 2 / (2 * cap), rtol=1e-7)


def test_mismatch_costs_one_sided_and_monotone():
    rng = np.random.default_rng(1)
    quant = np.sort(rng.weibull(2.0, (1, 1, 64)) * 2.0, axis=-1)
    lo, hi = quant.min(), quant.max()
    r, pen = mismatch_costs(np.array([[hi]]), quant)
    assert pen[0, 0] == 0.0 and r[0, 0] > 0.0
    r, pen = mismatch_costs(np.array([[lo]]), quant)
    assert r[0, 0] == 0.0 and pen[0, 0] > 0.0
    p = np.linspace(0.0, hi + 1.0, 50)[None, :]
    r, pen = mismatch_costs(p, np.broadcast_to(quant[0, 0], p.shape + (64,)))
    assert np.all(np.diff(r[0]) >= 0.0) and np.all(np.diff(pen[0]) <= 0.0)
    assert r[0, -1] > r[0, 0] and pen[0, 0] > pen[0, -1]
    with pytest.raises(ValueError, match="p_quantiles_mw"):
        mismatch_costs(np.zeros((2, 3)), np.zeros((2, 4, 5)))


def test_evaluation_summary_hand_example():
    reward = np.array([[1.0, 3.0], [2.0, 5.0], [3.0, 7.0]])   # T = 3 hours, B = 2 episodes
    j_vol = np.full((3, 2), 0.1)
    j_rer = np.array([[8.0, 10.0], [9.0, 10.0], [10.0, 7.0]])
    s = evaluation_summary(reward, j_vol, j_rer, n_load=4, n_ren=10)
    assert s["score"] == 10.5 and s["score_std"] == 4.5
    np.testing.assert_array_equal(s["episode_scores"], [6.0, 15.0])
    assert s["alpha_vol_percent"] == pytest.approx(0.1 / 4 * 100, rel=1e-14)
    assert s["vol_rms_percent"] == pytest.approx(0.1 / 2 * 100, rel=1e-14)
    assert s["alpha_rer_percent"] == pytest.approx(90.0, rel=1e-14)
    assert (s["n_episodes"], s["episode_hours"]) == (2, 3)


@pytest.mark.parametrize("b", [1, 5])
def test_batched_rows_equal_single_rows_bit_for_bit(b):
    batch = _inputs(b, n_l=117, n_r=30, n_t=4, seed=7)
    out = hourly_metrics(**batch)
    for key in KEYS:
        assert out[key].shape == (b,), key
    for i in range(b):
        row = {k: v[i:i + 1] for k, v in batch.items() if k != "violations"}
        row["violations"] = {k: v[i:i + 1] for k, v in batch["violations"].items()}
        one = hourly_metrics(**row)
        for key in KEYS:
            assert np.array_equal(one[key], out[key][i:i + 1]), key
    rng = np.random.default_rng(3)
    p, quant = rng.uniform(0, 2, (b, 30)), np.sort(rng.uniform(0, 2, (b, 30, 101)), axis=-1)
    r, pen = mismatch_costs(p, quant)
    for i in range(b):
        r1, p1 = mismatch_costs(p[i:i + 1], quant[i:i + 1])
        assert np.array_equal(r1, r[i:i + 1]) and np.array_equal(p1, pen[i:i + 1])
    # A (T, B) stack of hours gives the same bits as each hour alone.
    hours = [_inputs(b, seed=s) for s in range(3)]
    stacked = {k: np.stack([h[k] for h in hours]) for k in hours[0] if k != "violations"}
    stacked["violations"] = {k: np.stack([h["violations"][k] for h in hours])
                             for k in hours[0]["violations"]}
    out_t = hourly_metrics(**stacked)
    for t, h in enumerate(hours):
        assert np.array_equal(out_t["reward"][t], hourly_metrics(**h)["reward"])
    # An episode's score does not depend on which other episodes are evaluated with it.
    rew = out_t["reward"]
    s_all = evaluation_summary(rew, out_t["j_vol"], out_t["j_rer"], 6, 4)
    for i in range(b):
        s_i = evaluation_summary(rew[:, i:i + 1], out_t["j_vol"][:, i:i + 1],
                                 out_t["j_rer"][:, i:i + 1], 6, 4)
        assert np.array_equal(s_i["episode_scores"], s_all["episode_scores"][i:i + 1])


def test_alpha_vol_leaves_out_hours_without_an_operating_point():
    from twin.metrics import evaluation_summary
    r = np.array([[1.0, 2.0], [-10.0, 3.0]])
    jv = np.array([[0.2, 0.4], [np.nan, 0.6]])
    jr = np.full((2, 2), 4.0)
    s = evaluation_summary(r, jv, jr, n_load=2, n_ren=5)
    assert s["alpha_vol_percent"] == pytest.approx(0.4 / 2 * 100)
    assert s["score"] == pytest.approx(((1 - 10) + (2 + 3)) / 2)
    assert s["alpha_rer_percent"] == pytest.approx(80.0)


def _mismatch_numpy(p, w, c_r, c_p):
    """The costs as numpy computes them over the (.., Q) array: the numbers the compiled
    rows must give bit for bit."""
    gap = p[..., None] - w
    return (c_r * np.mean(np.maximum(gap, 0.0), axis=-1),
            c_p * np.mean(np.maximum(-gap, 0.0), axis=-1))


@pytest.mark.parametrize("q", [1, 5, 7, 8, 9, 16, 31, 32, 33, 64, 127, 128, 129, 200, 300])
def test_mismatch_costs_equal_numpys_pairwise_mean_bit_for_bit(q):
    rng = np.random.default_rng(q)
    for shape in [(1, 30), (4, 30), (100, 30), (3,)]:
        w = rng.standard_normal(shape + (q,)) * 10.0 ** rng.integers(-6, 6, shape + (q,))
        w[..., : q // 3] = 0.0                           # atoms at 0, as night PV has
        p = np.where(rng.random(shape) < 0.2, 0.0, rng.standard_normal(shape) * 50.0)
        p.flat[0] = w.flat[1] if q > 1 else w.flat[0]  # a tie: the gap is exactly 0
        if q > 2:
            w.flat[2] = np.nan
        got = mismatch_costs(p, w, 1.5, 3.0)
        for g, ref in zip(got, _mismatch_numpy(p, w, 1.5, 3.0)):
            assert np.array_equal(g, ref, equal_nan=True)
            assert np.array_equal(np.signbit(g), np.signbit(ref))


def test_pairwise_sum_adds_in_numpys_order():
    """Every length up to past two halvings, on values of mixed magnitude (where the order
    shows in the last bits)."""
    from twin.arrays import pairwise_sum

    rng = np.random.default_rng(5)
    for n in list(range(0, 300)) + [1000, 4097, 20000]:
        x = rng.standard_normal(n) * 10.0 ** rng.integers(-8, 8, n)
        assert pairwise_sum(x, 0, n) == np.add.reduce(x), n
        if n > 3:
            assert pairwise_sum(x, 3, n - 3) == np.add.reduce(x[3:]), n


def test_columns_is_a_slice_of_a_run_and_the_indices_otherwise():
    from twin.arrays import columns

    x = np.arange(24.0).reshape(2, 12)
    assert columns(np.array([4, 5, 6])) == slice(4, 7)
    for idx in ([4, 5, 6], [0, 2, 3], [3, 2], [7]):
        assert np.array_equal(x[:, columns(np.array(idx))], x[:, idx])
    assert isinstance(columns(np.array([0, 2])), np.ndarray)
