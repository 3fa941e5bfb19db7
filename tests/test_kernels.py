"""The power flow's kernels are made ready once, before the first hour, and their time is
reported apart from the hours' work (twin.grid.kernels)."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import subprocess
import sys
import time

import pandas as pd
import pytest

from twin import run as twin_run
from twin.grid import kernels, load_case
from twin.scenario import load_scenario


def test_a_second_prepare_of_the_same_path_does_nothing():
    net = load_case("ieee33")
    kernels.prepare(net)
    again = kernels.prepare(net)
    assert again.seconds == 0.0 and not again.compiled


def test_a_long_prepare_says_why_the_user_waits(monkeypatch):
    net = load_case("ieee33")
    real = kernels.solve_batch

    def slow(*args, **kwargs):          # stands in for a compile: longer than the notice's wait
        time.sleep(0.3)
        return real(*args, **kwargs)

    monkeypatch.setattr(kernels, "_READY", set())
    monkeypatch.setattr(kernels, "NOTICE_AFTER_S", 0.05)
    monkeypatch.setattr(kernels, "solve_batch", slow)
    said = io.StringIO()
    prep = kernels.prepare(net, stream=said)
    assert prep.seconds >= 0.3
    assert said.getvalue().startswith("twin: compiling the power-flow kernels")
    assert said.getvalue().count("\n") == 1                      # one line
    quiet = io.StringIO()
    monkeypatch.setattr(kernels, "_READY", set())
    kernels.prepare(net, stream=quiet, notice=False)
    assert quiet.getvalue() == ""


def test_the_run_reports_kernel_time_apart_from_the_hours(tmp_path):
    short33 = load_scenario("short_33")
    sc = short33.replace(hours=3, outputs=dataclasses.replace(short33.outputs, format="csv",
                                                              tables=("metrics",)))
    summary = twin_run.run_scenario(sc, tmp_path, progress=False, evaluate=False, plots=False,
                                    log=lambda s: None)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["times_s"]["compile"] == summary["times_s"]["compile"] >= 0.0
    assert isinstance(on_disk["kernels"]["compiled"], bool)
    timing = pd.read_csv(tmp_path / "timing.csv")
    assert timing.compile_s.iloc[0] == pytest.approx(summary["times_s"]["compile"])
    assert (timing.compile_s.iloc[1:] == 0.0).all()


@pytest.mark.slow
def test_a_cold_cache_compiles_visibly_and_a_warm_one_loads(tmp_path):
    """In fresh processes with an empty numba cache: the first compiles (and says so), the
    second loads what the first cached."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    code = ("from twin.grid import load_case; from twin.grid.kernels import prepare; "
            "p = prepare(load_case('ieee33')); print(p.compiled, p.seconds)")
    first = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, check=True)
    second = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                            text=True, check=True)
    assert first.stdout.split()[0] == "True"
    assert "twin: compiling the power-flow kernels" in first.stderr
    assert second.stdout.split()[0] == "False"
    assert float(second.stdout.split()[1]) < float(first.stdout.split()[1])
