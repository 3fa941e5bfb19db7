"""The learning controller's policies that ship in twin/data/policies: present, loadable,
recorded, and (118 buses) within 1 % of ``lqp`` under the evaluation protocol."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from twin.controllers.ddpg import policyfile  # noqa: E402
from twin.controllers.ddpg.controller import DDPGController  # noqa: E402
from twin.controllers.ddpg.policyfile import (CheckpointError, load_checkpoint,  # noqa: E402
                                         resolve_policy, shipped_policies)
from twin.grid import load_case  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

SCENARIOS = Path(__file__).parents[1] / "scenarios"
NETWORKS = ("ieee33", "ieee69", "ieee118")


@pytest.mark.parametrize("name", NETWORKS)
def test_a_policy_ships_for_each_system_with_its_training_record(name):
    assert name in shipped_policies()
    path = resolve_policy(name)
    assert path.is_file() and path.stat().st_size <= 20e6
    policy = load_checkpoint(path, net=load_case(name))
    meta = policy.meta
    assert meta["network"] == name
    assert meta["command"].startswith("python -m twin.train scenarios/year_")
    assert isinstance(meta["seed"], int) and meta["stages"][0] == "clone"
    assert meta["action_mode"] == "q" and policy.hour is not None      # q actions, Z_t read
    assert meta["clone"]["teacher"] == "qsens" and meta["clone"]["val_mse"] < 0.05
    record = (path.parent / f"{name}.md").read_text(encoding="utf-8")
    assert meta["command"] in record and "wall time" in record
    log = (path.parent / f"{name}_clone_log.csv").read_text().splitlines()
    assert log[0].startswith("epoch,train_mse,val_mse") and len(log) - 1 == meta["clone"]["epochs"]
    assert (path.parent / f"{name}_clone_loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_shipped_118_bus_policy_is_within_one_percent_of_lqp():
    """On 5 evaluation episodes of 100 h (the scenario's evaluation seed, 7): SCORE within 1 %
    of lqp's, at most 2 % of the hours with a violated constraint; twin.compare's 20 and the
    protocol's 100 episodes are in the policy's record, ieee118.md."""
    from twin.run import evaluate_protocol

    sc = load_scenario(SCENARIOS / "year_118.yaml")
    sc = sc.replace(evaluation=dataclasses.replace(sc.evaluation, episodes=5))
    lqp = evaluate_protocol(sc, controller="lqp")
    learned = evaluate_protocol(sc, controller="ddpg")
    assert learned["non_converged_hours"] == 0
    assert learned["score"] > 0.99 * lqp["score"], (learned["score"], lqp["score"])
    violated = 100 * learned["episode_hours_with_violations"] / (5 * sc.evaluation.episode_hours)
    assert violated <= 2.0, violated


def test_a_policy_is_named_or_given_by_path(tmp_path, monkeypatch):
    assert resolve_policy("ieee33") == policyfile.POLICY_DIR / "ieee33.safetensors"
    assert resolve_policy(tmp_path / "mine.safetensors") == tmp_path / "mine.safetensors"
    with pytest.raises(CheckpointError, match="neither a file nor a shipped policy .shipped: "
                                               "ieee118, ieee33, ieee69"):
        resolve_policy("ieee34")
    # the controller defaults to the network's shipped policy; without one it says what to give
    ctrl = DDPGController(load_case("ieee69"))
    assert ctrl.checkpoint == str(policyfile.POLICY_DIR / "ieee69.safetensors")
    monkeypatch.setattr(policyfile, "POLICY_DIR", tmp_path)
    with pytest.raises(ValueError, match="no policy ships for network 'ieee69'.*checkpoint: PATH"):
        DDPGController(load_case("ieee69"))


def test_the_main_scenario_runs_the_shipped_118_bus_policy():
    sc = load_scenario(SCENARIOS / "year_118.yaml")
    assert sc.controller.name == "ddpg" and dict(sc.controller.params) == {"checkpoint": "ieee118"}
    from twin.build import build

    tw = build(sc.replace(hours=3))
    tw.setup()
    tw.run(3)
    assert isinstance(tw.controller, DDPGController)
    assert np.all(np.abs(tw.controller.last_action) <= 1.0)
    json.dumps(load_checkpoint(resolve_policy("ieee118")).meta)      # plain metadata
