"""Every compiled kernel of a twin's run made ready at build, apart from the hours' work.

The power flow's kernels (:mod:`twin.grid.kernels`) are not the only numba functions a run
takes: the grid component's outputs, the controller stage, the nominal dispatch, the
metrics, the thermal units, the metaheuristics' screen and the ``ddpg`` controller's frozen
engine have their own. numba compiles a function for each argument type on its first call
(once per machine: ``cache=True`` keeps it on disk, and later processes load it in
milliseconds). :func:`prepare` makes all of
them ready before the first hour, so that no hour's time holds a compile: the power flow's
through :func:`twin.grid.kernels.prepare`, the others through the ``prepare_kernels()`` method
of each part that has one (a component, a controller), which calls its kernels once on
arguments of the types its hours pass, and the commitment rule every built-in controller
shares (:func:`twin.nominal.prepare_kernels`). Where that takes longer than
:data:`~twin.grid.kernels.NOTICE_AFTER_S`, one line on standard error says why the user
waits. The time goes into ``compile`` of ``summary.json``'s ``times_s`` and ``compile_s`` of
``timing.csv``.

On a machine's first run that is the run's longest wait (tens of seconds on two cores: the
typing and lowering of each kernel is Python work, one core's). Where the caller says how to
build the same twin again (``helper``: :func:`twin.run.run_scenario` does) and a second CPU
is free, :func:`prepare` shares it: once it has seen a compile, it starts a helper process
(``spawn``) that builds the twin again and makes its tasks ready from the last one back,
while this process goes on from the first; each task is claimed by one of them (a byte per
task in shared memory), numba's on-disk cache carries the helper's kernels back, and this
process then loads them (milliseconds). A warm cache never starts the helper.

    >>> from twin.build import build
    >>> from twin.scenario import load_scenario
    >>> twin = build(load_scenario("short_33"))
    >>> twin.kernels.seconds >= 0
    True
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
import time
from functools import partial
from typing import Any, Callable, Iterable, TextIO

import numba

from twin.grid import kernels as grid_kernels
from twin.grid.kernels import NOTICE_AFTER_S, KernelPrep
from twin.grid.network import Network
from twin.grid.powerflow import PARALLEL_ROWS
from twin.machine import cpus, idle_cpus

__all__ = ["prepare", "tasks", "dispatchers", "signature_counts"]

Task = Callable[[], Any]

_FREE, _MINE, _HELPERS, _DONE = 0, 1, 2, 3
"""A task's byte in the shared claims: not yet taken, taken by the run's process, taken by the
helper, made ready by the helper."""

_AS_HELPER: Any = None
"""In a helper process: the shared claims it works on (then :func:`prepare` only helps)."""

_PREPARED = [False]
"""Whether :func:`prepare` ran in this process before (then a compile before it is not a sign
of a cold cache)."""


def dispatchers() -> dict[str, "numba.core.registry.CPUDispatcher"]:
    """The project's numba functions imported in this process, by qualified name."""
    out = {}
    for name, module in list(sys.modules.items()):
        if name != "twin" and not name.startswith("twin.") or module is None:
            continue
        for value in list(vars(module).values()):
            if isinstance(value, numba.core.registry.CPUDispatcher):
                func = value.py_func
                out[f"{func.__module__}.{func.__qualname__}"] = value
    return out


def signature_counts() -> dict[str, int]:
    """How many argument types each of :func:`dispatchers` is ready for (compiled or loaded)."""
    return {name: len(d.signatures) for name, d in dispatchers().items()}


def _misses() -> int:
    return sum(sum(d.stats.cache_misses.values()) for d in dispatchers().values())


def tasks(net: Network, parts: Iterable[object] = (), *, batch: int = 1,
          method: str = "auto") -> list[Task]:
    """What :func:`prepare` runs, in order, as separate tasks: the power flow's serial kernels
    (and its parallel ones for a batch that takes them), then for each of ``parts`` its
    ``kernel_tasks()`` where it has them, else its ``prepare_kernels()``, or the part itself
    where it is a function. The same twin gives the same list in any process."""
    out: list[Task] = [partial(grid_kernels.prepare, net, batch=1, method=method, notice=False)]
    if batch >= PARALLEL_ROWS:
        out.append(partial(grid_kernels.prepare, net, batch=batch, method=method, notice=False))
    for part in parts:
        split = getattr(part, "kernel_tasks", None)
        if callable(split):
            out.extend(split())
            continue
        hook = getattr(part, "prepare_kernels", part)
        if callable(hook):
            out.append(hook)
    return out


def prepare(net: Network, parts: Iterable[object] = (), *, batch: int = 1, method: str = "auto",
            notice: bool = True, stream: TextIO | None = None,
            helper: Callable[[], Any] | None = None) -> KernelPrep:
    """The power flow's kernels for ``batch`` rows of ``net`` with ``method``, then each of
    ``parts`` (:func:`tasks`); timed together, ``compiled`` if numba compiled any.

    ``helper``: a picklable function that builds this twin again in a fresh process (its
    build calling this function); where given, a second CPU is free and this process has
    compiled something, the tasks are shared with a helper process (the module's doc)."""
    todo = tasks(net, parts, batch=batch, method=method)
    if _AS_HELPER is not None:                   # in the helper: its share, from the back
        _help(todo, _AS_HELPER)
        return KernelPrep(0.0, False, grid_kernels._cache_dir())
    misses = _misses()
    timer = None
    if notice:
        out = stream if stream is not None else sys.stderr

        def say() -> None:
            print("twin: compiling the run's kernels (once per machine; later runs load them "
                  "from numba's cache)", file=out, flush=True)

        timer = threading.Timer(NOTICE_AFTER_S, say)
        timer.daemon = True
        timer.start()
    t0 = time.perf_counter()
    share = _Share(len(todo), helper) if helper is not None else None
    first, _PREPARED[0] = not _PREPARED[0], True
    try:
        if share is not None and first and misses > 0:
            share.start()                        # compiled before its first build: a cold cache
        done = 0
        for i, task in enumerate(todo):
            if share is not None and not share.claim(i):
                break                            # the helper has this one and those after it
            task()
            done = i + 1
            if share is not None and _misses() > misses and len(todo) - done >= 2:
                share.start()
        if share is not None:
            for i in range(done, len(todo)):
                share.wait(i)
                todo[i]()                        # from the cache where the helper made it
    finally:
        if timer is not None:
            timer.cancel()
        if share is not None:
            share.close()
    return KernelPrep(time.perf_counter() - t0, _misses() > misses, grid_kernels._cache_dir(),
                      share.helped if share is not None else 0)


def _can_help() -> bool:
    """No ``TWIN_KERNEL_HELPER=0`` in the environment, a process that may start one (a pool's
    worker, e.g. the protocol's beside the year, may not), and a second CPU that is free: at
    least 1.5 CPUs idle over a tenth of a second (this one's included), or where that cannot
    be read, a load average under the CPUs less one half. On a busy machine a helper only
    takes time from this process."""
    n = cpus()
    if (os.environ.get("TWIN_KERNEL_HELPER", "1") == "0" or n < 2
            or multiprocessing.current_process().daemon):
        return False
    idle = idle_cpus()
    if idle is not None:
        return idle >= 1.5
    return not hasattr(os, "getloadavg") or os.getloadavg()[0] < n - 0.5


class _Share:
    """The run's side of the shared tasks: claims kept here until the helper starts."""

    def __init__(self, n: int, helper: Callable[[], Any]) -> None:
        self.n, self.helper = n, helper
        self.mine: list[int] = []
        self.claims: Any = None
        self.proc: Any = None
        self.tried = False
        self.helped = 0

    def start(self) -> None:
        if self.tried:
            return
        self.tried = True
        if not _can_help():                      # asked once, when a compile is under way
            return
        ctx = multiprocessing.get_context("spawn")
        self.claims = ctx.Array("b", self.n)
        for i in self.mine:
            self.claims[i] = _MINE
        proc = ctx.Process(target=_helper_main, args=(self.helper, self.claims),
                           name="twin-kernels", daemon=True)
        try:
            proc.start()
        except Exception:                        # noqa: BLE001 (e.g. a recipe that does not
            self.claims = None                   # pickle): this process does it all, as before
            return
        self.proc = proc

    def claim(self, i: int) -> bool:
        if self.proc is None:
            self.mine.append(i)
            return True
        with self.claims.get_lock():
            if self.claims[i] != _FREE:
                return False
            self.claims[i] = _MINE
            return True

    def wait(self, i: int) -> None:
        """Until the helper made task ``i`` ready, or ended without it (then this process
        makes it ready itself)."""
        while self.claims[i] != _DONE and self.proc.is_alive():
            time.sleep(0.005)
        if self.claims[i] == _DONE:
            self.helped += 1

    def close(self) -> None:
        """Every task is ready here: the helper takes no more. One that never took a task is
        still starting (importing, building) and is stopped; one that did is ending."""
        if self.proc is None:
            return
        with self.claims.get_lock():
            took = any(self.claims[i] in (_HELPERS, _DONE) for i in range(self.n))
            for i in range(self.n):
                if self.claims[i] == _FREE:
                    self.claims[i] = _MINE
        if not took:
            self.proc.terminate()
        self.proc.join()


def _helper_main(build_again: Callable[[], Any], claims: Any) -> None:
    """The helper process: the twin built again, its :func:`prepare` helping (:func:`_help`)."""
    global _AS_HELPER
    _AS_HELPER = claims
    try:
        twin = build_again()
        close = getattr(twin, "close", None)
        if callable(close):
            close()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)          # nothing written but numba's cache: the teardown is not waited for


def _help(todo: list[Task], claims: Any) -> None:
    """The helper's share: tasks from the last one back, each claimed first, until it meets
    one the run's process has taken."""
    if len(todo) != len(claims):                 # not the same twin: help with nothing
        return
    for i in reversed(range(len(todo))):
        with claims.get_lock():
            if claims[i] != _FREE:
                return
            claims[i] = _HELPERS
        todo[i]()
        claims[i] = _DONE
