"""q actions: the v setpoints from one PQ power flow reproduce the chosen reactive output."""

import numpy as np
import pytest

from twin.build import build
from twin.reactive import q_window, v_setpoints
from twin.scenario import load_scenario


@pytest.fixture(scope="module", params=["year_33", "year_69"])
def hour(request):
    twin = build(load_scenario(f"scenarios/{request.param}.yaml"), seeds=[1, 2, 3],
                 controller="nominal")
    twin.setup()
    twin.run(30)
    obs = twin.components["controller"].observe(30.0)
    act = twin.controller.act(obs)
    return twin, obs, act


def test_v_setpoints_give_the_chosen_q_in_the_run_power_flow(hour):
    twin, obs, act = hour
    model = twin.controller.model
    lo, hi = q_window(twin.net, act.p_mw)
    rng = np.random.default_rng(0)
    for share in (np.zeros_like(lo) + 0.5, rng.uniform(0.35, 0.65, lo.shape)):
        q = lo + share * (hi - lo)
        qs = v_setpoints(model, obs, act.p_mw, q, act.commit)
        assert qs.converged.all()
        scored = model.evaluate(obs, act.p_mw, qs.vm_pu, act.commit, scenario=np.arange(3))
        on = qs.in_service
        assert np.abs(scored["gen_q_mvar"] - qs.q_mvar)[on].max() < 1e-6
        assert np.all(scored["n_gen_q_violations"] == 0)


def test_q_outside_the_window_is_held_at_its_edge(hour):
    twin, obs, act = hour
    model = twin.controller.model
    lo, hi = q_window(twin.net, act.p_mw)
    qs = v_setpoints(model, obs, act.p_mw, hi + 50.0, act.commit)
    _, hi_out = q_window(twin.net, qs.p_mw)
    assert np.array_equal(qs.q_mvar[qs.in_service], hi_out[qs.in_service])
