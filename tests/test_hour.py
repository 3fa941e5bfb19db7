"""The hour model scores candidates as the run records them; controllers' messages reach the log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from twin.controllers.nominal import NominalController
from twin.build import build
from twin.components.reward import OUTPUTS
from twin.hour import HourModel
from twin.scenario import load_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"


@pytest.fixture(scope="module")
def recorded():
    """Two scenarios of short_33 (a thermal outage and its repair, a wind outage), hour by hour."""
    sc = load_scenario(SCENARIOS / "short_33.yaml")
    tw = build(sc, seeds=[3, 4])
    tw.setup()
    stage = tw.components["controller"]
    hours = []

    def keep(t_h, out):
        hours.append((t_h, stage.last_observation, dict(out["controller"]), dict(out["metrics"])))
    tw.run(24, [keep])
    return tw, hours


def test_candidates_score_what_the_run_records(recorded):
    tw, hours = recorded
    model = tw.controller.model
    assert model.w_gen == tw.scenario.reward.w_gen
    assert model.pf_options["tol_mva"] == tw.scenario.power_flow.tol_mva
    for t_h, obs, ctrl, met in hours:
        for b in range(2):
            got = model.evaluate(obs, ctrl["gen_p_mw"][b:b + 1], ctrl["gen_vm_pu"][b:b + 1],
                                 ctrl["commit_request"][b], scenario=b)
            for k in OUTPUTS:
                # bit for bit: the model's power flow starts where the grid's does (hours that
                # do not converge, and wild actions: tests/test_plant.py)
                np.testing.assert_array_equal(got[k][0], met[k][b], err_msg=f"{k} at {t_h} h")
    # the outage and the repair hour are among them: the unit rules were predicted too
    assert {10.0, 16.0} <= {t for t, *_ in hours}


def test_a_population_is_one_batch_and_rows_are_independent(recorded):
    tw, hours = recorded
    model = HourModel(tw.net)                  # Table defaults, same as the scenario's
    t_h, obs, ctrl, met = hours[5]
    rng = np.random.default_rng(0)
    gens = tw.net.gens
    p = rng.uniform(obs.p_lo_mw[0], obs.p_hi_mw[0], size=(6, tw.net.n_gen))
    v = rng.uniform(gens.vm_min_pu, gens.vm_max_pu, size=(6, tw.net.n_gen))
    n0 = model.n_evaluations
    together = model.evaluate(obs, p, v, scenario=[0, 1, 0, 1, 0, 1])
    assert model.n_evaluations - n0 == 6
    for i in range(6):
        alone = model.evaluate(obs, p[i], v[i], scenario=i % 2)
        assert alone["reward"][0] == together["reward"][i]
    # setpoints outside the bounds are held inside them, as the stage does
    wild = model.evaluate(obs, p[:1] + 100.0, v[:1] + 1.0, scenario=0)
    edge = model.evaluate(obs, obs.p_hi_mw[:1], np.broadcast_to(gens.vm_max_pu, (1, tw.net.n_gen)),
                          scenario=0)
    assert wild["reward"][0] == edge["reward"][0]
    with pytest.raises(ValueError, match="expected"):
        model.evaluate(obs, p[:, :3], v, scenario=0)


def test_unit_output_reads_the_rows_in_place_as_the_gathered_rows(recorded):
    """``unit_output`` takes every observation row as it is (ALL_ROWS, views): what the thermal
    rules give for the rows gathered one by one, bit for bit, through the outage and repair
    hours, with the commitment kept, all asked off, and one per row."""
    from twin.hour import ALL_ROWS

    tw, hours = recorded
    model = tw.controller.model
    th = model.index["thermal"]
    rng = np.random.default_rng(1)
    for t_h, obs, ctrl, met in hours:
        p = rng.uniform(obs.p_lo_mw - 5.0, obs.p_hi_mw + 5.0)
        for commit in (None, np.zeros(th.size, bool), rng.random((2, th.size)) < 0.5):
            p_all, on_all = model.unit_output(obs, p, commit)
            for b in range(2):
                row = None if commit is None else commit if commit.ndim == 1 else commit[b:b + 1]
                got, on = model.thermal_output(obs, [b], p[b:b + 1, th], row)
                np.testing.assert_array_equal(p_all[b:b + 1, th], got, err_msg=f"{t_h} h")
                np.testing.assert_array_equal(on_all[b:b + 1, th], on)
            whole = model.thermal_output(obs, ALL_ROWS, p[:, th], commit)
            gathered = model.thermal_output(obs, np.arange(2), p[:, th], commit)
            for a, b_ in zip(whole, gathered):
                np.testing.assert_array_equal(a, b_)


class Chatty(NominalController):
    def act(self, obs):
        if obs.t_h == 3:
            self.messages.append("hour 3 could not be served")
        return super().act(obs)


def test_controller_messages_reach_the_event_log():
    import tests.test_hour as me
    me.Chatty = Chatty
    sc = load_scenario(SCENARIOS / "short_33.yaml")
    tw = build(sc, controller="tests.test_hour:Chatty")
    tw.setup()
    tw.run(6)
    assert (3.0, "controller: hour 3 could not be served") in tw.scheduler.event_log
