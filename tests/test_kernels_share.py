"""Sharing the kernels' compile with a helper process (twin.kernels.prepare, helper=...).

The tasks here stand in for kernel warm-ups: each writes which process ran it. The run's
process must run every task once, in order, whoever compiled it first; the helper takes a
run of tasks from the back, each once, and only where it is allowed to start.
"""

from __future__ import annotations

import os
import time
from functools import partial
from pathlib import Path

import pytest

import twin.kernels as kernels
from twin.grid import load_case
from twin import machine
from twin.machine import cpus

N_TASKS = 10


class _Task:
    """A part whose ``prepare_kernels`` records (pid, index) in ``log``. In the run's process
    every task after the first waits until the helper has taken one (the helper's first
    claim is the last task), so the helper always gets a share, on any machine's speed."""

    def __init__(self, log: Path, i: int, fail: bool = False) -> None:
        self.log, self.i, self.fail = log, i, fail

    def prepare_kernels(self) -> None:
        with open(self.log, "a", encoding="utf-8") as f:
            f.write(f"{os.getpid()} {self.i}\n")
        if kernels._AS_HELPER is None and self.i > 0:
            deadline = time.monotonic() + 120
            while not (self.log.parent / "helper-took").exists() and time.monotonic() < deadline:
                time.sleep(0.01)
        elif kernels._AS_HELPER is not None:
            (self.log.parent / "helper-took").touch()
            if self.fail:
                raise RuntimeError("a compile failed in the helper")
            time.sleep(0.05)


def _parts(log: Path, fail: bool = False) -> list[_Task]:
    return [_Task(log, i, fail) for i in range(N_TASKS)]


def build_again(log: str, fail: bool = False) -> None:
    """The helper's build: the same parts, through the same prepare."""
    kernels.prepare(load_case("ieee33"), _parts(Path(log), fail), notice=False)


def _runs(log: Path) -> list[tuple[int, int]]:
    return [tuple(map(int, line.split())) for line in log.read_text().splitlines()]


@pytest.fixture
def free_cpu(monkeypatch):
    if cpus() < 2:
        pytest.skip("the helper needs a second CPU")
    monkeypatch.setattr(kernels, "idle_cpus", lambda: 2.0)             # a free second CPU
    calls = iter(range(1, 10 ** 6))
    monkeypatch.setattr(kernels, "_misses", lambda: next(calls))      # "compiling": the helper starts
    monkeypatch.delenv("TWIN_KERNEL_HELPER", raising=False)


def test_helper_takes_a_share_from_the_back_and_the_run_readies_every_task(tmp_path, free_cpu):
    log = tmp_path / "tasks.log"
    prep = kernels.prepare(load_case("ieee33"), _parts(log), notice=False,
                           helper=partial(build_again, str(log)))
    runs = _runs(log)
    mine = [i for pid, i in runs if pid == os.getpid()]
    theirs = [i for pid, i in runs if pid != os.getpid()]
    assert mine == list(range(N_TASKS))                  # every task here, once, in order
    assert theirs and theirs == list(range(N_TASKS - 1, N_TASKS - 1 - len(theirs), -1))
    assert len(set(theirs)) == len(theirs) and 0 not in theirs
    assert prep.helped == len(theirs)
    # the helper's tasks were ready before this process reached them: it ran its own share
    # (a prefix) first, then the helper's, in the order of the list
    first_theirs = runs.index(next(r for r in runs if r[0] != os.getpid()))
    assert all(pid == os.getpid() for pid, _ in runs[first_theirs + len(theirs):])


def test_idle_cpus_reads_the_machine():
    idle = machine.idle_cpus(0.05)
    assert idle is None or 0.0 <= idle <= cpus() + 1e-9


def test_no_helper_when_switched_off_or_busy(tmp_path, free_cpu, monkeypatch):
    for setting in ("env", "busy"):
        log = tmp_path / f"{setting}.log"
        (tmp_path / "helper-took").touch()             # nothing to wait for: no helper comes
        with monkeypatch.context() as m:
            if setting == "env":
                m.setenv("TWIN_KERNEL_HELPER", "0")
            else:
                m.setattr(kernels, "idle_cpus", lambda: 1.0)
            prep = kernels.prepare(load_case("ieee33"), _parts(log), notice=False,
                                   helper=partial(build_again, str(log)))
        assert {pid for pid, _ in _runs(log)} == {os.getpid()}
        assert [i for _, i in _runs(log)] == list(range(N_TASKS)) and prep.helped == 0


def test_a_helper_that_dies_in_a_task_leaves_it_to_the_run(tmp_path, free_cpu):
    log = tmp_path / "tasks.log"
    prep = kernels.prepare(load_case("ieee33"), _parts(log), notice=False,
                           helper=partial(build_again, str(log), fail=True))
    runs = _runs(log)
    assert [i for pid, i in runs if pid == os.getpid()] == list(range(N_TASKS))
    assert [i for pid, i in runs if pid != os.getpid()] == [N_TASKS - 1]    # then it died
    assert prep.helped == 0
