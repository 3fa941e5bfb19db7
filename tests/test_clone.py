"""Behaviour cloning: the teacher's hours, their normalised targets, the fit and the policy it ships."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from twin.controllers.ddpg.controller import DDPGController  # noqa: E402
from twin.controllers.ddpg.policyfile import CheckpointError, load_checkpoint  # noqa: E402
from twin.build import build  # noqa: E402
from twin.clone import CloneOptions, clone_policy, collect  # noqa: E402
from twin.env import ExternalController  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

TINY = dict(n_blocks=1, cheb_filters=2, time_filters=2, node_dim=2, out_dim=8)


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("scenarios/year_33.yaml")


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_targets_map_back_onto_what_the_teacher_did(scenario):
    """The normalised target of an hour, mapped as the environment maps actions, gives the
    teacher's p and q of that hour again: the clone learns the teacher's actions, not a
    distorted copy of them."""
    data = collect(scenario, teacher="nominal", rows=2, hours=3, seed=1)
    g = 12                                                  # ieee33: 2 thermal, 5 wind, 5 PV
    assert data.target.shape == (2, 3, 2 * g) and data.hour.shape[:2] == (2, 3)
    assert np.isfinite(data.target[:, :, :g]).any() and np.isfinite(data.target[:, :, g:]).mean() > 0.8
    # replay the last decision hour and compare the mapping of the target with the grid's output
    twin = build(scenario, seeds=list(data.weather_seeds), start_hours=list(data.start_hours),
                 controller="nominal")
    twin.setup()
    last = {}
    twin.run(data.history.shape[1], [lambda t, out: last.update(grid=dict(out["grid"]))])
    obs = twin.components["controller"].last_observation
    mapping = ExternalController(twin.net, action_mode="q")
    a = np.nan_to_num(data.target[:, -1].astype(float))
    act = mapping.from_normalised(obs, a, None)
    on = last["grid"]["gen_in_service"]
    np.testing.assert_allclose(act.p_mw[on], last["grid"]["gen_p_mw"][on], atol=2e-5)
    # q where the teacher kept it inside the window (nominal's v setpoints break some limits:
    # those targets sit at +-1, the edge of what an action can ask)
    inside = on & (np.abs(data.target[:, -1, g:]) < 0.999)
    assert inside.sum() >= 10
    np.testing.assert_allclose(mapping.last_q_mvar[inside], last["grid"]["gen_q_mvar"][inside],
                               atol=2e-5)


def test_cloning_fits_held_out_years_and_ships_a_policy_the_controller_runs(scenario, tmp_path):
    opts = CloneOptions(teacher="nominal", rows=3, hours=40, epochs=4, batch_size=32,
                        val_rows=1)
    done = clone_policy(scenario, tmp_path, opts, seed=0, encoder=TINY, progress=False,
                        log=lambda *a: None)
    assert (tmp_path / "clone_log.csv").is_file() and (tmp_path / "clone_loss.png").is_file()
    import csv

    rows = list(csv.DictReader(open(tmp_path / "clone_log.csv")))
    first, last = float(rows[0]["val_mse"]), float(rows[-1]["val_mse"])
    assert last < 0.5 * first, (first, last)         # it learns what generalises to a new year
    policy = load_checkpoint(done["policy"])
    assert policy.hour is not None and policy.meta["action_mode"] == "q"
    assert policy.meta["clone"]["teacher"] == "nominal"
    twin = build(scenario, seeds=[5, 6], controller="ddpg",
                 controller_params={"checkpoint": done["policy"]})
    twin.setup()
    seen = []
    twin.run(6, [lambda t, out: seen.append(out["grid"]["converged"].copy())])
    assert np.all(seen)
    with pytest.raises(CheckpointError, match="action_mode 'q', not 'v'"):
        DDPGController(twin.net, checkpoint=done["policy"], action_mode="v")


def test_hinge_reward_replaces_the_steps_it_names_and_no_others():
    from twin.train import hinge_reward

    base = dict(branch_loading_max_percent=101.5, vm_dev_max_pu=0.01, penalty=-20.0,
                n_violated=2, load_voltage=0.0, branch_rating=1.0, gen_q=1.0)
    # the branch step (-10) comes off, the reactive-limit step stays, the hinge is 1.5 x W
    assert hinge_reward(50.0, base, 4.0) == pytest.approx(50.0 + 10.0 - 4.0 * 1.5)
    inside = {**base, "branch_loading_max_percent": 96.0, "penalty": -10.0, "n_violated": 1,
              "branch_rating": 0.0}
    assert hinge_reward(50.0, inside, 4.0) == 50.0
    assert hinge_reward(50.0, base, 0.0) == 50.0


def test_fine_tuning_starts_from_the_cloned_policy_and_resumes(scenario, tmp_path):
    from twin.train import TrainOptions, train

    opts = CloneOptions(teacher="nominal", rows=2, hours=30, epochs=1, batch_size=32, val_rows=1)
    cloned = clone_policy(scenario, tmp_path / "clone", opts, seed=0, encoder=TINY,
                          progress=False, log=lambda *a: None)["policy"]
    train_opts = dict(episodes=1, episode_hours=12, eval_every=0, checkpoint_every=1,
                      init=cloned, hinge=2.0, ddpg=dict(batch_size=8, warmup=8))
    train(scenario, out=tmp_path / "ft", options=TrainOptions(**train_opts), progress=False,
          log=lambda *a: None)
    start, tuned = load_checkpoint(cloned), load_checkpoint(tmp_path / "ft" / "policy.safetensors")
    assert tuned.meta["ddpg"]["anchor"] == "policy" and tuned.hour is not None
    assert not torch.equal(start.actor.net[0].weight, tuned.actor.net[0].weight)  # it learned
    np.testing.assert_array_equal(start.hour.mean.numpy(), tuned.hour.mean.numpy())
    summary = train(scenario, out=tmp_path / "ft", resume=True, progress=False,
                    options=TrainOptions(**{**train_opts, "episodes": 2}), log=lambda *a: None)
    assert summary["episodes"] == 2


def test_a_wrong_teacher_or_a_policy_of_another_network_is_named(tmp_path, capsys):
    from twin.train import main

    assert main(["scenarios/year_33.yaml", "--clone", "qsns", "--out", str(tmp_path / "a"),
                 "--quiet"]) == 2
    assert "--clone: unknown controller 'qsns' (did you mean 'qsens'?)" in capsys.readouterr().err
    assert main(["scenarios/year_69.yaml", "--init", "twin/data/policies/ieee33.safetensors",
                 "--episodes", "1", "--eval-every", "0", "--out", str(tmp_path / "b"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "ieee33.safetensors: trained on network 'ieee33'" in err and "not 'ieee69'" in err
