"""``python -m twin.study drl`` and ``attention``: a tiny study (one seed, one short episode per
run, 33 buses) writes every file, skips finished runs, resumes an interrupted one; the
attention plots of its STA policy."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from twin.study.__main__ import main  # noqa: E402
from twin.study.drl import RESULT_FILE, RunSpec, StudyOptions, run_one, study_specs  # noqa: E402
from twin.study.drl_report import REPORT_FILES, mean_ci  # noqa: E402

SCENARIO = str(Path(__file__).parents[1] / "scenarios" / "year_33.yaml")
TINY = ["--seeds", "1", "--episodes", "1", "--episode-hours", "4", "--batch-size", "4",
        "--eval-episodes", "1", "--eval-hours", "3", "--encoders", "sta,cs",
        "--checkpoint-every", "1"]
GROUPS = ["ddpg-sta", "ddpg-cs", "ppo-sta", "sac-sta", "a2c-sta"]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("drl")
    before = torch.get_num_threads()
    code = main(["drl", SCENARIO, *TINY, "--out", str(out)])
    torch.set_num_threads(before)
    return code, out


def test_a_tiny_study_writes_every_file(study):
    code, out = study
    assert code == 0
    for name in REPORT_FILES:
        assert (out / name).stat().st_size > 0, name
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "scores.csv", newline="") as fh:
        rows = {r["group"]: r for r in csv.DictReader(fh)}
    assert sorted(rows) == sorted(GROUPS)
    for r in rows.values():
        assert r["seeds"] == "1" and np.isfinite(float(r["score"]))
        assert 0.0 <= float(r["violated_hours"]) <= 100.0
    md = (out / "time_per_episode.md").read_text()
    assert all(f"| {g} |" in md for g in GROUPS)
    for g in GROUPS:
        res = json.loads((out / "runs" / f"{g}-s0" / RESULT_FILE).read_text())
        assert res["episodes"] == 1 and res["eval_hours"] == 3 and res["s_per_episode"] > 0
        with open(out / "runs" / f"{g}-s0" / "eval_hourly.csv") as fh:
            assert len(fh.read().splitlines()) == 1 + 3
    record = json.loads((out / "study.json").read_text())
    assert [r["name"] for r in record["runs"]] == [f"{g}-s0" for g in GROUPS]


def test_finished_runs_are_skipped_and_an_interrupted_one_resumes(study, capsys):
    _, out = study
    results = {g: (out / "runs" / f"{g}-s0" / RESULT_FILE).read_text() for g in GROUPS}
    assert main(["drl", SCENARIO, *TINY, "--out", str(out)]) == 0     # nothing retrained
    assert {g: (out / "runs" / f"{g}-s0" / RESULT_FILE).read_text() for g in GROUPS} == results
    # a run interrupted after its first checkpoint: its state is there, its result is not
    spec = RunSpec("ddpg", "sta", 0)
    (out / "runs" / spec.name / RESULT_FILE).unlink()
    opts = StudyOptions(episodes=2, episode_hours=4, eval_episodes=1, eval_hours=3,
                        batch_size=4, checkpoint_every=1)
    logged = []
    r = run_one(spec, SCENARIO, out, opts, log=logged.append)
    assert logged == ["ddpg-sta-s0: resuming from its training state"]
    assert r["episodes"] == 2


def test_specs_give_every_variant_and_algorithm_seed_major():
    specs = study_specs(2, ("sta", "mlp"), ("ddpg", "sac"))
    assert [s.name for s in specs] == ["ddpg-sta-s0", "ddpg-mlp-s0", "sac-sta-s0",
                                       "ddpg-sta-s1", "ddpg-mlp-s1", "sac-sta-s1"]


def test_bad_options_are_refused_naming_them(capsys):
    assert main(["drl", SCENARIO, "--encoders", "sta,gcn"]) == 2
    assert "gcn not among sta, conv, cs, js, mlp" in capsys.readouterr().err


def test_the_interval_is_students_t_over_seeds():
    m, h = mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and h == pytest.approx(4.302653 * 1.0 / 3 ** 0.5, rel=1e-6)
    assert np.isnan(mean_ci([5.0])[1])


def test_attention_plots_of_the_studys_sta_policy(study, tmp_path, capsys):
    _, out = study
    policy = out / "runs" / "ddpg-sta-s0" / "policy.safetensors"
    assert main(["attention", str(policy), "--scenario", SCENARIO, "--samples", "1",
                 "--bus", "18", "--out", str(tmp_path)]) == 0
    for name in ("spatial_attention.png", "temporal_attention.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    info = json.loads((tmp_path / "attention.json").read_text())
    s, e = np.array(info["spatial"]), np.array(info["temporal"])
    assert info["bus"] == 18 and 18 in info["subgraph"] and info["generator_buses"]
    assert e.shape == (32, 32)
    np.testing.assert_allclose(e.sum(axis=0), 1.0, atol=1e-4)           # columns sum to 1
    # the rows of S on the sub-graph: the row of bus 18 holds its whole ball
    row = info["subgraph"].index(18)
    assert s[row].sum() == pytest.approx(1.0, abs=1e-4)
    cs = out / "runs" / "ddpg-cs-s0" / "policy.safetensors"
    assert main(["attention", str(cs), "--scenario", SCENARIO, "--samples", "1",
                 "--out", str(tmp_path / "cs")]) == 2
    assert "no learned attention" in capsys.readouterr().err
