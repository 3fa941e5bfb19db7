"""The power flow's compiled kernels, made ready once per process, apart from the work.

The tree-factored Newton kernels (:mod:`twin.grid._radial`) are numba functions cached on
disk (``cache=True``: numba's cache folder, ``NUMBA_CACHE_DIR`` where set). The first run on
a machine compiles them (seconds to tens of seconds on a busy 2-core machine); every later
process loads them from the cache (tens of milliseconds). :func:`prepare` does either before
the first hour, so that cost is never counted as an hour's power flow: it solves the
network's nominal point once through the path the run will take (the serial kernel, and the
parallel one for batches that use it), times it and says whether anything compiled. Where it
takes longer than :data:`NOTICE_AFTER_S`, one line on standard error tells the user why they
wait. The run records the time apart (``compile_s`` in ``summary.json`` and ``timing.csv``).

    >>> from twin.grid import load_case
    >>> from twin.grid.kernels import prepare
    >>> prep = prepare(load_case("ieee33"))
    >>> prep.seconds >= 0, prep.compiled in (True, False)
    (True, True)
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import TextIO

import numba
import numpy as np

from twin.grid import _radial
from twin.grid.network import Network
from twin.grid.powerflow import PARALLEL_ROWS, _resolve_method, solve_batch

__all__ = ["KernelPrep", "prepare", "NOTICE_AFTER_S"]

NOTICE_AFTER_S = 0.5
"""Seconds :func:`prepare` waits before it prints its notice (a cache load never takes that)."""

_READY: set[tuple[str, bool]] = set()
"""The (method, parallel) paths made ready in this process."""


@dataclass(frozen=True)
class KernelPrep:
    """What :func:`prepare` did: ``seconds`` it took, whether numba ``compiled`` anything
    (False: all loaded from its cache, or ready before in this process), where the cache is,
    and how many of the tasks a helper process made ready (:func:`twin.kernels.prepare`)."""

    seconds: float
    compiled: bool
    cache_dir: str
    helped: int = 0


def _misses() -> int:
    return sum(sum(d.stats.cache_misses.values()) for d in vars(_radial).values()
               if isinstance(d, numba.core.registry.CPUDispatcher))


def _cache_dir() -> str:
    try:
        return str(_radial._solve_rows.stats.cache_path)
    except AttributeError:                       # a numba without compile stats
        return ""


def prepare(net: Network, *, batch: int = 1, method: str = "auto", notice: bool = True,
            stream: TextIO | None = None) -> KernelPrep:
    """Compile or load the kernels a run of ``batch`` rows of ``net`` with ``method`` takes.

    A second call for the same path in the process returns at once (``seconds`` ~0). With
    ``notice``, a line on ``stream`` (standard error) once it has taken :data:`NOTICE_AFTER_S`.
    """
    method = _resolve_method(net, method)
    paths = [(method, False)] + ([(method, True)] if method == "radial" and batch >= PARALLEL_ROWS
                                 else [])
    todo = [p for p in paths if p not in _READY]
    t0 = time.perf_counter()
    if not todo:
        return KernelPrep(0.0, False, _cache_dir())
    misses = _misses()
    timer = None
    if notice:
        out = stream if stream is not None else sys.stderr

        def say() -> None:
            print("twin: compiling the power-flow kernels (once per machine; later runs load "
                  f"them from numba's cache, {_cache_dir() or 'its cache folder'})", file=out,
                  flush=True)

        timer = threading.Timer(NOTICE_AFTER_S, say)
        timer.daemon = True
        timer.start()
    try:
        gens = net.gens
        for m, parallel in todo:
            rows = PARALLEL_ROWS if parallel else 1

            def hourly(a, dtype=float):
                # laid out as an hour's (the solver hands every row array to the kernels
                # read-only, so the kernels' one specialisation serves both)
                return np.array(np.broadcast_to(np.asarray(a, dtype), (rows, np.shape(a)[-1])))
            solve_batch(net, p_load_mw=hourly(net.p_load_mw), q_load_mvar=hourly(net.q_load_mvar),
                        gen_p_mw=hourly(gens.p_set_mw), gen_vm_pu=hourly(gens.vm_set_pu),
                        gen_in_service=hourly(np.ones(net.n_gen, bool), bool),
                        v_init=hourly(np.ones(net.n_bus, complex), complex), method=m)
            _READY.add((m, parallel))
    finally:
        if timer is not None:
            timer.cancel()
    return KernelPrep(time.perf_counter() - t0, _misses() > misses, _cache_dir())
