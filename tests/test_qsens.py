"""LinDistFlow sensitivities, the correction step and the ``qsens`` controller.

What is checked: the sensitivities against the AC power flow's response; ``qsens`` against
``nominal`` on short runs (no reactive-limit violation where nominal has many, a higher
reward, no violated hour); the correction step leaves an action inside the limits untouched
and pulls a noisy one back inside; a batch equals its rows run alone, bit for bit; parameter
checks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from twin.controllers.qsens import ReactiveSensitivityController
from twin.build import build
from twin.control import resolve_controller
from twin.reactive import q_window, v_setpoints
from twin.recorder import Recorder
from twin.scenario import load_scenario
from twin.sensitivity import Limits, correct, observation_rows, rowmat, sensitivities, state_of

SCENARIOS = Path(__file__).parents[1] / "scenarios"
STARTS = [50, 2000, 4100, 6200]


def short_run(system: str, controller: str, hours: int):
    tw = build(load_scenario(SCENARIOS / f"year_{system}.yaml"), seeds=[1, 2, 3, 4],
               start_hours=STARTS, controller=controller)
    tw.setup()
    rec = Recorder(tw, ["metrics"], hours)
    tw.run(hours, [rec])
    return {k: rec.arrays[("metrics", k)] for k in ("reward", "n_violated", "gen_q")}


@pytest.fixture(scope="module")
def teacher_hours():
    """Every hour of a 4-scenario 69-bus day under qsens: (model, observation, action)."""
    tw = build(load_scenario(SCENARIOS / "year_69.yaml"), seeds=[1, 2, 3, 4],
               start_hours=STARTS, controller="qsens")
    tw.setup()
    ctrl, seen = tw.controller, []
    act = ctrl.act

    def keep(obs):
        a = act(obs)
        seen.append((obs, a, ctrl.last_q_mvar))
        return a

    ctrl.act = keep
    tw.run(24)
    return tw, seen


@pytest.mark.parametrize("system", ["33", "69", "118"])
def test_qsens_keeps_every_limit_where_nominal_breaks_the_reactive_ones(system):
    nominal = short_run(system, "nominal", 24)
    qsens = short_run(system, "qsens", 24)
    assert nominal["gen_q"].sum() >= 20          # 4 x 24 hours: nominal breaks them most hours
    assert qsens["gen_q"].sum() == 0
    assert (qsens["n_violated"] > 0).sum() == 0
    assert qsens["reward"].mean() > nominal["reward"].mean() + 5.0


def test_sensitivities_predict_the_ac_response(teacher_hours):
    tw, seen = teacher_hours
    model, net = tw.controller.model, tw.net
    sens = sensitivities(net)
    obs, act, q = seen[12]
    base = v_setpoints(model, obs, act.p_mw, q, act.commit)
    lo, hi = q_window(net, base.p_mw)
    dq = np.where(base.in_service, 0.05 * (hi - lo), 0.0)
    moved = v_setpoints(model, obs, act.p_mw, q + dq, act.commit)
    s0, s1 = state_of(sens, base.result), state_of(sens, moved.result)
    actual = s1.vm_pu - s0.vm_pu
    predicted = rowmat(moved.q_mvar - base.q_mvar, sens.vm_per_q)
    assert np.abs(actual).max() > 1e-3
    assert np.abs(predicted - actual).max() < 0.1 * np.abs(actual).max()


def test_correction_leaves_an_action_inside_the_limits_as_it_is(teacher_hours):
    tw, seen = teacher_hours
    model = tw.controller.model
    n_same = 0
    for obs, act, q in seen:
        out = correct(model, obs, act.p_mw, q, act.commit)
        same = ~out.changed
        assert np.array_equal(out.q_mvar[same], q[same])
        assert np.array_equal(out.p_mw[same], act.p_mw[same])
        assert np.array_equal(out.vm_pu[same], act.vm_pu[same])
        assert out.n_power_flows == q.shape[0] + int(out.changed.sum())
        n_same += int(same.sum())
    assert n_same == 4 * len(seen)       # the teacher keeps its margins: nothing to correct


def test_correction_pulls_a_noisy_action_back_inside(teacher_hours):
    tw, seen = teacher_hours
    model, net = tw.controller.model, tw.net
    rng = np.random.default_rng(0)
    before = after = 0
    for obs, act, q in seen:
        p, on = model.unit_output(obs, act.p_mw, act.commit)
        lo, hi = q_window(net, p)
        noisy = np.where(on, q + 0.2 * (hi - lo) * rng.standard_normal(q.shape), 0.0)
        raw = v_setpoints(model, obs, act.p_mw, noisy, act.commit)
        rows = np.arange(q.shape[0])
        before += int((model.evaluate(obs, act.p_mw, raw.vm_pu, act.commit,
                                      scenario=rows)["n_violated"] > 0).sum())
        out = correct(model, obs, act.p_mw, noisy, act.commit)
        graded = model.evaluate(obs, out.p_mw, out.vm_pu, act.commit, scenario=rows)
        after += int((graded["n_violated"] > 0).sum())
        assert np.all(graded["n_gen_q_violations"] == 0)
        # inside its window shrunk by the margin wherever the step acted
        w = hi - lo
        m = Limits().q_margin
        ch = out.changed[:, None] & on
        assert np.all(out.q_mvar[ch] >= (lo + m * w)[ch] - 1e-9)
        assert np.all(out.q_mvar[ch] <= (hi - m * w)[ch] + 1e-9)
    assert before >= 10                  # of 96 scenario-hours
    assert after <= before // 10


def test_correction_given_the_units_output_is_the_same_bit_for_bit(teacher_hours):
    # the ddpg controller hands correct() the units' output it computed for the q window:
    # the step must come out exactly as when correct() derives it, passes and all
    tw, seen = teacher_hours
    model, net = tw.controller.model, tw.net
    rng = np.random.default_rng(1)
    passes = 0
    for obs, act, q in seen:
        units = model.unit_output(obs, act.p_mw, act.commit)
        lo, hi = q_window(net, units[0])
        noisy = np.where(units[1], q + 0.2 * (hi - lo) * rng.standard_normal(q.shape), 0.0)
        alone = correct(model, obs, act.p_mw, noisy, act.commit)
        given = correct(model, obs, act.p_mw, noisy, act.commit, units=units)
        for name in ("p_mw", "q_mvar", "vm_pu", "changed", "inside"):
            assert np.array_equal(getattr(alone, name), getattr(given, name)), name
        assert alone.n_power_flows == given.n_power_flows
        passes += int(alone.changed.sum())
    assert passes >= 10                 # the Newton passes ran, not only the first power flow


def test_a_batch_equals_its_rows_alone_bit_for_bit(teacher_hours):
    tw, seen = teacher_hours
    net, model = tw.net, tw.controller.model
    alone = ReactiveSensitivityController(net)
    alone.bind(model)
    batch = ReactiveSensitivityController(net)
    batch.bind(model)
    for obs, _, _ in seen[10:14]:
        whole = batch.act(obs)
        for b in range(obs.p_load_mw.shape[0]):
            one = alone.act(observation_rows(obs, np.array([b])))
            assert np.array_equal(one.p_mw[0], whole.p_mw[b])
            assert np.array_equal(one.vm_pu[0], whole.vm_pu[b])
            assert np.array_equal(one.commit[0], whole.commit[b])


def test_qsens_is_a_builtin_and_checks_its_parameters():
    assert resolve_controller("qsens") is ReactiveSensitivityController
    net = build(load_scenario(SCENARIOS / "year_33.yaml"), seeds=[1]).net
    for name, bad in (("vm_margin_pu", -0.01), ("rating_margin", 0.7), ("q_margin", "x"),
                      ("rho", 0.0), ("iterations", 2.5), ("passes", 0),
                      ("curtail_weight", float("nan")), ("reserve_margin", -1)):
        with pytest.raises(ValueError, match=f"qsens: {name} must be"):
            ReactiveSensitivityController(net, **{name: bad})
    with pytest.raises(TypeError):
        ReactiveSensitivityController(net, margin=0.1)


def test_correct_checks_its_parameters(teacher_hours):
    tw, seen = teacher_hours
    obs, act, q = seen[0]
    model = tw.controller.model
    with pytest.raises(ValueError, match="correct: q_margin must be"):
        correct(model, obs, act.p_mw, q, act.commit, limits=Limits(q_margin=0.6))
    with pytest.raises(ValueError, match="correct: iterations must be"):
        correct(model, obs, act.p_mw, q, act.commit, iterations=0)
