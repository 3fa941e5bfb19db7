"""Each study kind end to end on a tiny budget, every file it promises; and what a new user meets
first: more faults than units, a weight that is not a number, an address nobody answers."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from twin.study.__main__ import main

COMMON = ["--serial", "--quiet"]


def files(folder) -> set[str]:
    return {p.name for p in folder.iterdir() if not p.name.startswith(".")}


def test_faults_end_to_end(tmp_path):
    out = tmp_path / "faults"
    rc = main(["faults", "short_33", "--controllers", "nominal,lqp", "--max-faults", "2",
               "--draws", "2", "--warmup-h", "4", "--horizon-h", "6", "--duration-h", "2",
               "--out", str(out), *COMMON])
    assert rc == 0
    assert {"runs.csv", "runs.md", "runs.jsonl", "response.csv", "response.md", "response.png",
            "case.csv", "case.md", "case.png", "study.json"} <= files(out)
    runs = pd.read_csv(out / "runs.csv")
    assert len(runs) == 8 and (runs["status"] == "ok").all()
    # every controller met the same faults: k + 1 faults are the k faults and one more
    for d in (0, 1):
        units = runs[(runs["draw"] == d)].groupby("n_faults")["units"].unique()
        assert all(len(u) == 1 for u in units)
        assert units[2][0].startswith(units[1][0] + " ")
    resp = pd.read_csv(out / "response.csv")
    assert set(resp["controller"]) == {"nominal", "lqp"} and set(resp["n_faults"]) == {1, 2}
    assert ((resp["never_recovered_percent"] >= 0) & (resp["never_recovered_percent"] <= 100)).all()
    record = json.loads((out / "study.json").read_text())
    assert record["ran_on"] == "serial" and record["kind"] == "faults"
    assert "numpy" in record["versions"] and len(record["draws_drawn"]) == 2
    case = pd.read_csv(out / "case.csv")
    assert list(case["hours_from_fault"]) == list(range(-4, 6))
    assert {"deviation_pu_nominal", "deviation_pu_lqp", "p_mw_T1", "vm_set_pu_T1"} <= set(case)


def test_weights_end_to_end(tmp_path):
    out = tmp_path / "weights"
    rc = main(["weights", "short_33", "--controllers", "lqp,nominal", "--w-vol", "1,3",
               "--w-rer", "2", "--grid", "0.5:0.5:0.01", "--profile", "1:1,3:1",
               "--episodes", "2", "--episode-hours", "4", "--bus", "18", "--out", str(out),
               *COMMON])
    assert rc == 0
    assert {"runs.csv", "weights.md", "table_weights.csv", "table_vol_weight.csv",
            "table_rer_weight.csv", "table_weight_searching.csv", "voltage.csv", "voltage.png",
            "study.json"} <= files(out)
    runs = pd.read_csv(out / "runs.csv")
    assert len(runs) == 2 * 4                      # (1,1), (3,1), (1,2), (0.5,0.5), per controller
    nominal = runs[(runs["controller"] == "nominal") & (runs["w_rer"] == 1)].set_index("w_vol")
    # nominal does not optimise: its operation, and so alpha_vol, are those of every weight;
    # SCORE is the weighted reward, so it moves with w_vol
    assert runs[runs["controller"] == "nominal"]["alpha_vol_percent"].nunique() == 1
    assert nominal.loc[3.0, "score"] > nominal.loc[1.0, "score"]
    volt = pd.read_csv(out / "voltage.csv")
    assert len(volt) == 4 and "vm_pu_lqp_w_vol=3_w_rer=1" in volt
    assert "Table weight_searching" in (out / "weights.md").read_text()


def test_montecarlo_end_to_end_and_grouping_changes_nothing(tmp_path):
    one = tmp_path / "one"
    rc = main(["montecarlo", "short_33", "--years", "3", "--hours", "12", "--out", str(one),
               *COMMON])
    assert rc == 0
    assert {"years.csv", "years.md", "distribution.csv", "distribution.md", "histograms.png",
            "study.json"} <= files(one)
    rc = main(["montecarlo", "short_33", "--years", "3", "--hours", "12", "--batch", "1",
               "--out", str(tmp_path / "each"), *COMMON])
    assert rc == 0
    batched = pd.read_csv(one / "years.csv").drop(columns="run")
    each = pd.read_csv(tmp_path / "each" / "years.csv").drop(columns="run")
    pd.testing.assert_frame_equal(batched, each)          # a batch of B equals B runs
    assert batched["seed"].tolist() == [3, 4, 5] and batched["score"].nunique() == 3
    dist = pd.read_csv(one / "distribution.csv").set_index("metric")
    assert dist.loc["score", "mean"] == pytest.approx(batched["score"].mean())


@pytest.mark.parametrize("argv, message", [
    (["faults", "short_33", "--max-faults", "13"], "--max-faults: 13 faults but ieee33 has only 12"),
    (["faults", "short_33", "--kinds", "nuclear"], "--kinds: 'nuclear' is not one of"),
    (["weights", "short_33", "--w-vol", "1,two"], "--w-vol: 'two' is not a number"),
    (["weights", "short_33", "--grid", "1:1"], "--grid: '1:1' must be 3 numbers"),
    (["montecarlo", "short_33", "--years", "0"], "--years: must be >= 1"),
    (["montecarlo", "short_33", "--address", "127.0.0.1:9", "--years", "1"],
     "Ray address 127.0.0.1:9: nothing answers there"),
])
def test_a_bad_option_is_one_clear_message(argv, message, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert message in capsys.readouterr().err


def test_weights_trains_one_ddpg_policy_per_weight(tmp_path):
    pytest.importorskip("torch")
    out = tmp_path / "ddpg"
    rc = main(["weights", "short_33", "--controllers", "ddpg", "--w-vol", "2", "--w-rer", "",
               "--grid", "", "--profile", "1:1,2:1", "--episodes", "1", "--episode-hours", "3",
               "--train-episodes", "2", "--train-hours", "3",
               "--train-ddpg", "warmup=4,batch_size=4", "--out", str(out), *COMMON])
    assert rc == 0
    runs = pd.read_csv(out / "runs.csv").set_index("w_vol")
    assert (runs["train_updates"] > 0).all()
    assert list(runs.index) == [2.0, 1.0]             # the profile's (1, 1) added
    for w in (1.0, 2.0):
        policy = runs.loc[w, "policy"]
        assert policy.startswith(str(out.resolve() / "policies")) and runs.loc[w, "train_s"] > 0
        assert (out / "policies").is_dir()
    assert runs.loc[1.0, "policy"] != runs.loc[2.0, "policy"]


@pytest.mark.slow                   # a second training; the message is what it shows
def test_a_training_budget_that_makes_no_update_is_an_error_not_a_result(tmp_path, capsys):
    pytest.importorskip("torch")
    rc = main(["weights", "short_33", "--controllers", "ddpg", "--w-vol", "1", "--w-rer", "",
               "--grid", "", "--profile", "1:1,1:1", "--episodes", "1", "--episode-hours", "2",
               "--train-episodes", "1", "--train-hours", "2", "--retries", "0",
               "--out", str(tmp_path), *COMMON])
    assert rc == 1
    runs = pd.read_csv(tmp_path / "runs.csv")
    assert runs["status"].tolist() == ["failed"]
    assert "made no update" in runs["error"][0]
