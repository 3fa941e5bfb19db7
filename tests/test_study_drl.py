"""``python -m twin.study drl`` and ``attention``: a tiny study (one seed, one short episode per
run, 33 buses) writes every file, skips finished runs, resumes an interrupted one; runs from
the cloned policy start near the teacher; the same study on a local Ray gives the serial
scores; the attention plots of its STA policy."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from twin.study.__main__ import main  # noqa: E402
from twin.study.drl import (RESULT_FILE, RunSpec, StudyOptions, run_one, study_specs,  # noqa: E402
                            teacher_error)
from twin.study.drl_report import REPORT_FILES, mean_ci  # noqa: E402

SCENARIO = str(Path(__file__).parents[1] / "scenarios" / "year_33.yaml")
TINY = ["--seeds", "1", "--episodes", "1", "--episode-hours", "4", "--batch-size", "4",
        "--eval-episodes", "1", "--eval-hours", "3", "--encoders", "sta,cs",
        "--checkpoint-every", "1", "--quiet"]
GROUPS = ["ddpg-sta", "ddpg-cs", "ppo-sta", "sac-sta", "a2c-sta"]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("drl")
    before = torch.get_num_threads()
    code = main(["drl", SCENARIO, *TINY, "--serial", "--out", str(out)])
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
    assert "| CPU s per episode (95 % CI) | wall s per episode (95 % CI) |" in md
    assert all(f"| {g} |" in md for g in GROUPS)
    for g in GROUPS:
        res = json.loads((out / "runs" / f"{g}-s0" / RESULT_FILE).read_text())
        assert res["episodes"] == 1 and res["eval_hours"] == 3 and res["s_per_episode"] > 0
        assert res["cpu_s_per_episode"] > 0 and res["start"] == "scratch"
        with open(out / "runs" / f"{g}-s0" / "eval_hourly.csv") as fh:
            assert len(fh.read().splitlines()) == 1 + 3
    record = json.loads((out / "study.json").read_text())
    assert [r["name"] for r in record["runs"]] == [f"{g}-s0" for g in GROUPS]


def test_finished_runs_are_skipped_and_an_interrupted_one_resumes(study, capsys):
    _, out = study
    results = {g: (out / "runs" / f"{g}-s0" / RESULT_FILE).read_text() for g in GROUPS}
    assert main(["drl", SCENARIO, *TINY, "--serial", "--out", str(out)]) == 0   # nothing retrained
    assert {g: (out / "runs" / f"{g}-s0" / RESULT_FILE).read_text() for g in GROUPS} == results
    # another budget into the same folder: one error before anything runs or is recorded
    lines = (out / "runs.jsonl").read_text()
    capsys.readouterr()
    assert main(["drl", SCENARIO, *TINY, "--episodes", "2", "--serial", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "holds runs of another budget" in err and "episodes (1 there, 2 now)" in err
    assert err.count("trained differently") == len(GROUPS)
    assert (out / "runs.jsonl").read_text() == lines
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
    specs = study_specs(1, ("sta",), ("ddpg", "ppo"), starts=("scratch", "clone"))
    assert [s.name for s in specs] == ["ddpg-sta-s0", "ppo-sta-s0", "ddpg-sta-clone-s0",
                                       "ppo-sta-clone-s0"]
    assert specs[2].group == "ddpg-sta-clone"


CLONE = ["--algorithms", "ddpg,ppo,sac", "--encoders", "sta", "--starts", "clone",
         "--clone-rows", "3", "--clone-hours", "8", "--clone-epochs", "20"]


@pytest.fixture(scope="module")
def cloned(tmp_path_factory):
    out = tmp_path_factory.mktemp("drl-clone")
    before = torch.get_num_threads()
    code = main(["drl", SCENARIO, *TINY, *CLONE, "--serial", "--out", str(out)])
    torch.set_num_threads(before)
    return code, out


def _result(out: Path, name: str) -> dict:
    return json.loads((out / "runs" / name / RESULT_FILE).read_text())


def test_a_cloned_start_acts_near_the_teacher(study, cloned):
    from twin.clone import collect
    from twin.controllers.ddpg.policyfile import load_checkpoint
    from twin.scenario import load_scenario

    code, out = cloned
    assert code == 0
    scratch = study[1]
    # SB3: the actor's error on the teacher's hours before (the scratch start, same seed) and
    # after the fit
    for alg in ("ppo", "sac"):
        r = _result(out, f"{alg}-sta-clone-s0")
        assert r["start"] == "clone" and r["clone_cpu_s"] > 0
        assert r["clone_mse"] < 0.2 * r["clone_start_mse"], alg
    # DDPG: the cloning stage's policy against the scratch run's, on the same teacher hours
    data = collect(load_scenario(SCENARIO), teacher="qsens", rows=3, hours=8, seed=0,
                   action_mode="q")
    cloned_err = teacher_error(load_checkpoint(
        out / "runs" / "ddpg-sta-clone-s0" / "clone" / "policy.safetensors"), data)
    scratch_err = teacher_error(load_checkpoint(
        scratch / "runs" / "ddpg-sta-s0" / "policy.safetensors"), data)
    assert cloned_err < 0.5 * scratch_err             # the scratch actor starts at nominal's mean
    # and the evaluation of each cloned run is not the scratch run's
    for g in ("ddpg-sta", "ppo-sta", "sac-sta"):
        a = np.loadtxt(scratch / "runs" / f"{g}-s0" / "eval_hourly.csv", delimiter=",",
                       skiprows=1)
        b = np.loadtxt(out / "runs" / f"{g}-clone-s0" / "eval_hourly.csv", delimiter=",",
                       skiprows=1)
        assert a.shape == b.shape and not np.array_equal(a, b), g
    with open(out / "time_per_episode.csv", newline="") as fh:
        rows = {r["group"]: r for r in csv.DictReader(fh)}
    assert sorted(rows) == ["ddpg-sta-clone", "ppo-sta-clone", "sac-sta-clone"]
    assert all(float(r["clone_cpu_s"]) > 0 and r["start"] == "clone" for r in rows.values())


def test_a_local_ray_gives_the_serial_scores(study, tmp_path):
    pytest.importorskip("ray")
    _, serial = study
    out = tmp_path / "ray"
    before = torch.get_num_threads()
    code = main(["drl", SCENARIO, *TINY, "--algorithms", "ddpg,ppo", "--encoders", "sta",
                 "--cpus", "2", "--out", str(out)])
    torch.set_num_threads(before)
    assert code == 0
    assert json.loads((out / "study.json").read_text())["ran_on"] == "ray local, 2 CPUs"
    lines = (out / "runs.jsonl").read_text().splitlines()
    assert sorted(json.loads(x)["key"] for x in lines) == ["ddpg-sta-s0", "ppo-sta-s0"]

    def scores(folder: Path) -> dict:
        with open(folder / "scores.csv", newline="") as fh:
            return {r["group"]: r for r in csv.DictReader(fh)}
    on_ray, in_process = scores(out), scores(serial)
    assert sorted(on_ray) == ["ddpg-sta", "ppo-sta"]
    for g, row in on_ray.items():
        assert row == in_process[g], g
    # --report-only reads what the engine recorded, and trains nothing
    (out / "scores.csv").unlink()
    assert main(["drl", SCENARIO, *TINY, "--algorithms", "ddpg,ppo", "--encoders", "sta",
                 "--report-only", "--out", str(out)]) == 0
    assert scores(out) == on_ray
    assert (out / "runs.jsonl").read_text().splitlines() == lines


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
