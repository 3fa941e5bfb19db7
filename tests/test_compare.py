"""``python -m twin.compare``: the same episodes for every controller, the table, the files, resume, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from twin.compare import main
from twin.run import evaluate_protocol
from twin.scenario import load_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"


@pytest.fixture()
def scenario_file(tmp_path):
    data = yaml.safe_load((SCENARIOS / "short_33.yaml").read_text())
    data["evaluation"] = {"episodes": 3, "episode_hours": 6, "seed": 2}
    data["comparison"] = {"controllers": [
        "nominal", {"name": "gwo", "params": {"n_pop": 6, "n_iter": 4}}]}
    path = tmp_path / "cmp.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_table_files_and_the_same_episodes_for_everyone(scenario_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(scenario_file), "--out", str(out), "--quiet"]) == 0
    table = pd.read_csv(out / "comparison.csv")
    assert list(table.controller) == ["nominal", "gwo(n_iter=4, n_pop=6)"]
    assert (table.episodes == 3).all() and (table.episode_hours == 6).all()
    assert (out / "eval_rewards.png").stat().st_size > 1000
    assert "| nominal |" in (out / "comparison.md").read_text()
    assert "SCORE" in capsys.readouterr().out
    # the rows are what the evaluation protocol gives for each controller on its own
    sc = load_scenario(scenario_file)
    alone = evaluate_protocol(sc, controller="nominal")
    row = table.iloc[0]
    assert row.score == pytest.approx(alone["score"], rel=1e-12)
    assert row.alpha_vol_percent == pytest.approx(alone["alpha_vol_percent"], rel=1e-12)
    written = json.loads((out / "comparison.json").read_text())
    assert written["versions"]["numpy"] and written["versions"]["highspy"]
    saved = written["results"]
    np.testing.assert_allclose(saved[0]["hourly_reward"], alone["hourly_reward"], rtol=1e-12)
    # an optimizer that starts from the nominal action can only do better on every episode hour
    assert table.score[1] >= table.score[0] - 1e-9


def test_resume_keeps_evaluated_controllers(scenario_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(scenario_file), "--out", str(out), "--quiet", "--controllers",
                 "nominal"]) == 0
    first = json.loads((out / "comparison.json").read_text())["results"][0]
    assert main([str(scenario_file), "--out", str(out), "--quiet", "--resume"]) == 0
    assert "nominal: kept from" in capsys.readouterr().err
    results = json.loads((out / "comparison.json").read_text())["results"]
    assert [r["key"] for r in results] == ["nominal", "gwo(n_iter=4, n_pop=6)"]
    assert results[0] == first
    # other episodes: nothing is kept
    assert main([str(scenario_file), "--out", str(out), "--quiet", "--resume",
                 "--controllers", "nominal", "--episodes", "2"]) == 0
    assert "starting afresh" in capsys.readouterr().err


def test_bad_input_is_named(scenario_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(scenario_file), "--out", str(out), "--controllers", "nominal,gwoo"]) == 2
    assert "did you mean 'gwo'" in capsys.readouterr().err
    assert not out.exists()                                   # nothing ran, nothing written
    assert main([str(scenario_file), "--out", str(out), "--controllers", "nominal,nominal"]) == 2
    assert "named twice" in capsys.readouterr().err
    assert main([str(scenario_file), "--out", str(out), "--episodes", "0"]) == 2
    assert main([str(tmp_path / "missing.yaml")]) == 2
    bad = yaml.safe_load(scenario_file.read_text())
    bad["comparison"] = {"controllers": ["nominal", "hhoo"]}
    scenario_file.write_text(yaml.safe_dump(bad))
    assert main([str(scenario_file), "--out", str(out)]) == 2
    assert "comparison.controllers[1].name" in capsys.readouterr().err


def test_a_failing_controller_keeps_the_rows_before_it(scenario_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(scenario_file), "--out", str(out), "--quiet", "--controllers",
                 "nominal,tests.test_twin:FailsAtHour5"]) == 1
    err = capsys.readouterr().err
    assert "FailsAtHour5" in err and "failed at t = 5 h" in err
    assert list(pd.read_csv(out / "comparison.csv").controller) == ["nominal"]
