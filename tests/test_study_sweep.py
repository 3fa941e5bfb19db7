"""The sweep engine (twin.study.sweep): local Ray against serial, a killed worker, a restart.

One local Ray of 2 CPUs serves the whole module (starting one takes seconds); the sweeps find
it initialised and leave it running.
"""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pandas as pd
import pytest

from twin.build import build
from twin.recorder import Recorder
from twin.scenario import load_scenario
from twin.study.sweep import RUNS_FILE, Run, SweepError, SweepOptions, sweep

ray = pytest.importorskip("ray")

SCENARIO = load_scenario("short_33")


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level="ERROR", object_store_memory=100 * 2 ** 20)
    yield
    ray.shutdown()


def day(run: Run) -> dict:
    """A 24-hour run of short_33 (its thermal fault included) with the run's seed."""
    sc = SCENARIO.replace(hours=24, seed=run.params["seed"])
    with build(sc) as tw:
        tw.setup()
        rec = Recorder(tw, ["metrics"], sc.hours)
        tw.run(sc.hours, [rec])
    a = {k[1]: v[:, 0] for k, v in rec.arrays.items() if k[0] == "metrics"}
    return {"seed": run.params["seed"], "reward": float(a["reward"].sum()),
            "vm_min_pu": float(np.nanmin(a["vm_min_pu"])),
            "violated": int((a["n_violated"] > 0).sum())}


def day_killed_once(run: Run) -> dict:
    """:func:`day`, but the run ``seed=3``'s worker process kills itself on its first attempt
    (a marker file in the output folder says the attempt happened)."""
    marker = os.path.join(run.params["out"], f"killed-{run.params['seed']}")
    if run.params["seed"] == 3 and not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return day(run)


def never(run: Run) -> dict:
    raise AssertionError(f"{run.key} ran again")


def runs(n: int = 8, **extra) -> list[Run]:
    return [Run(f"seed={s}", {"seed": s, **extra}) for s in range(n)]


def test_an_unreachable_address_is_named_at_once(tmp_path):
    # before the module's Ray starts: with one running, a sweep uses it
    assert not ray.is_initialized()
    with pytest.raises(SweepError, match="127.0.0.1:9: nothing answers"):
        sweep(runs(1), never, tmp_path, SweepOptions(address="127.0.0.1:9", progress=False))


def test_local_ray_gives_the_serial_table(local_ray, tmp_path):
    on_ray = sweep(runs(), day, tmp_path / "ray", SweepOptions(progress=False), log=print)
    serial = sweep(runs(), day, tmp_path / "serial", SweepOptions(serial=True, progress=False))
    assert len(on_ray) == 8 and (on_ray["status"] == "ok").all()
    assert on_ray["seed"].tolist() == list(range(8))          # the order of the runs
    pd.testing.assert_frame_equal(on_ray, serial)
    assert on_ray["reward"].nunique() == 8                    # the seeds made eight runs


def test_a_killed_worker_is_retried_and_a_restart_runs_nothing(local_ray, tmp_path):
    out = tmp_path / "sweep"
    out.mkdir()
    specs = runs(out=str(out))
    table = sweep(specs, day_killed_once, out, SweepOptions(progress=False, retries=1))
    assert (out / "killed-3").exists()                         # the kill did happen
    assert (table["status"] == "ok").all() and len(table) == 8
    assert table.set_index("run").loc["seed=3", "attempts"] == 2
    assert (table[table["run"] != "seed=3"]["attempts"] == 1).all()
    lines = (out / RUNS_FILE).read_text().splitlines()
    assert sorted(json.loads(x)["key"] for x in lines) == sorted(r.key for r in specs)
    serial = sweep(runs(out=str(out)), day, tmp_path / "serial",
                   SweepOptions(serial=True, progress=False))
    pd.testing.assert_frame_equal(table.drop(columns="attempts"),
                                  serial.drop(columns="attempts"))
    again = sweep(specs, never, out, SweepOptions(progress=False))
    pd.testing.assert_frame_equal(again, table)
    assert (out / RUNS_FILE).read_text().splitlines() == lines


def test_a_failing_run_is_recorded_and_the_others_go_on(tmp_path):
    def flaky(run: Run) -> dict:
        if run.params["seed"] == 1:
            raise ValueError("no such weather")
        return {"seed": run.params["seed"]}

    table = sweep(runs(3), flaky, tmp_path, SweepOptions(serial=True, progress=False,
                                                         retries=2))
    bad = table.set_index("run").loc["seed=1"]
    assert bad["status"] == "failed" and bad["attempts"] == 3
    assert "ValueError: no such weather" in bad["error"]
    assert table.set_index("run").loc[["seed=0", "seed=2"], "status"].tolist() == ["ok", "ok"]
    # started again, only the failed run is tried again
    tried = []

    def record(run: Run) -> dict:
        tried.append(run.key)
        return {"seed": run.params["seed"]}

    table = sweep(runs(3), record, tmp_path, SweepOptions(serial=True, progress=False))
    assert tried == ["seed=1"] and (table["status"] == "ok").all()


def test_an_interrupted_sweep_keeps_what_finished(tmp_path):
    def interrupted(run: Run) -> dict:
        if run.params["seed"] == 2:
            raise KeyboardInterrupt
        return {"seed": run.params["seed"]}

    with pytest.raises(KeyboardInterrupt):
        sweep(runs(4), interrupted, tmp_path, SweepOptions(serial=True, progress=False))
    tried = []

    def record(run: Run) -> dict:
        tried.append(run.key)
        return {"seed": run.params["seed"]}

    table = sweep(runs(4), record, tmp_path, SweepOptions(serial=True, progress=False))
    assert tried == ["seed=2", "seed=3"] and table["seed"].tolist() == [0, 1, 2, 3]


def test_changed_params_are_run_again_and_keys_must_be_unique(tmp_path):
    sweep([Run("a", {"seed": 1})], lambda r: {"x": r.params["seed"]}, tmp_path,
          SweepOptions(serial=True, progress=False))
    table = sweep([Run("a", {"seed": 2})], lambda r: {"x": r.params["seed"]}, tmp_path,
                  SweepOptions(serial=True, progress=False))
    assert table["x"].tolist() == [2]
    with pytest.raises(SweepError, match="unique"):
        sweep([Run("a"), Run("a")], never, tmp_path, SweepOptions(serial=True))
