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

    >>> from twin.build import build
    >>> from twin.scenario import load_scenario
    >>> twin = build(load_scenario("short_33"))
    >>> twin.kernels.seconds >= 0
    True
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Iterable, TextIO

import numba

from twin.grid import kernels as grid_kernels
from twin.grid.kernels import NOTICE_AFTER_S, KernelPrep
from twin.grid.network import Network

__all__ = ["prepare", "dispatchers", "signature_counts"]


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


def prepare(net: Network, parts: Iterable[object] = (), *, batch: int = 1, method: str = "auto",
            notice: bool = True, stream: TextIO | None = None) -> KernelPrep:
    """The power flow's kernels for ``batch`` rows of ``net`` with ``method``, then each of
    ``parts``: its ``prepare_kernels()``, or the part itself where it is a function; timed
    together, ``compiled`` if numba compiled any."""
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
    try:
        grid = grid_kernels.prepare(net, batch=batch, method=method, notice=False)
        for part in parts:
            hook = getattr(part, "prepare_kernels", part)
            if callable(hook):
                hook()
    finally:
        if timer is not None:
            timer.cancel()
    return KernelPrep(time.perf_counter() - t0, grid.compiled or _misses() > misses,
                      grid.cache_dir)
