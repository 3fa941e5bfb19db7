"""The paper's evaluation protocol (Sec. IV-A-2): N_eval episodes of T_end hours, every controller
on the same episodes, stepped as one batch; and the protocol run beside a year in a second
process (:class:`Beside`, what ``python -m twin.run`` does where two CPUs are free).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from twin import metrics as twin_metrics
from twin.build import build, episode_plan
from twin.components.reward import HourlyMetrics
from twin.control import resolve_controller
from twin.errors import RunError
from twin.machine import cpus
from twin.recorder import Recorder
from twin.schema import Scenario

__all__ = ["evaluate_protocol", "Beside", "cpus", "exit_now"]


def evaluate_protocol(scenario: Scenario, *, controller: str | None = None,
                      controller_params: dict | None = None, progress: bool | str = False
                      ) -> dict:
    """SCORE, alpha_vol and alpha_RER under the paper's protocol (Sec. IV-A-2).

    N_eval episodes of T_end hours from random start hours (``evaluation`` of
    the scenario), stepped together as one batch; every controller gets the
    same episodes. ``progress``: a progress bar (a string is its label).
    Returns the summary of :func:`twin.metrics.evaluation_summary` and
    ``hourly_reward`` (T_end,), the reward at each hour of the episodes
    averaged over them (paper Fig. eval_res), ``controller_s_per_step`` (the
    controller's wall time per decision of one episode) and ``messages``
    (what the controller reported, e.g. hours it could not serve).
    """
    ev = scenario.evaluation
    starts, seeds = episode_plan(scenario)
    name = controller or scenario.controller.name
    # one batch of all episodes; episode by episode for a controller that cannot batch
    groups = ([list(range(len(seeds)))] if resolve_controller(name).can_batch
              else [[i] for i in range(len(seeds))])
    arrays: dict[str, list[np.ndarray]] = {k: [] for k in ("reward", "j_vol", "j_rer", "power_balance",
                                                           "n_violated")}
    wall = ctrl_s = 0.0
    messages = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=ev.episode_hours * len(groups), unit="h", mininterval=0.5,
                   desc=progress if isinstance(progress, str) else name, file=sys.stderr,
                   dynamic_ncols=True, leave=True)
    try:
        for rows in groups:
            twin = build(scenario, seeds=[seeds[i] for i in rows],
                         start_hours=[starts[i] for i in rows], controller=name,
                         controller_params=controller_params)
            with twin:                  # an FMU's instances freed after each group
                twin.setup()
                rec = Recorder(twin, ["metrics"], ev.episode_hours)
                observers = [rec] if bar is None else [rec, lambda t, out: bar.update(1)]
                t0 = time.perf_counter()
                twin.run(ev.episode_hours, observers)
                wall += time.perf_counter() - t0
            ctrl_s += twin.scheduler.times.per_component["controller"]
            messages += [f"episode group {rows[0]}: t = {t:g} h: {m}"
                         for t, m in twin.scheduler.event_log if m.startswith("controller:")]
            for k in arrays:
                arrays[k].append(rec.arrays[("metrics", k)])
    finally:
        if bar is not None:
            bar.close()
    a = {k: np.concatenate(v, axis=1) for k, v in arrays.items()}
    m = cast(HourlyMetrics, twin.components["metrics"])
    res: dict[str, Any] = twin_metrics.evaluation_summary(a["reward"], a["j_vol"], a["j_rer"],
                                                          m.n_load, m.n_renewable)
    res.pop("episode_scores")
    res.update(seed=ev.seed, controller=name,
               non_converged_hours=int(a["power_balance"].sum()), wall_s=wall,
               episode_hours_with_violations=int((a["n_violated"] > 0).sum()),
               hourly_reward=a["reward"].mean(axis=1),
               # a batched step decides for every episode at once: per decision it is
               # the controller's time over all episode-hours
               controller_s_per_step=ctrl_s / (ev.episode_hours * len(seeds)),
               controller_s_per_batch_step=ctrl_s / (ev.episode_hours * len(groups)),
               batched=len(groups) == 1, messages=messages)
    return res


_FAILED: list[str] = []
"""In the second process: the protocol's error, once it failed (then no figure is drawn there:
the run stops that process, perhaps while it would draw, and draws nothing itself)."""


def _protocol_worker(scenario: Scenario) -> tuple[str, Any]:
    """:func:`evaluate_protocol` in the second process: its result, or its error as text (an
    exception of twin's own does not always survive the way back between processes)."""
    try:
        return "ok", evaluate_protocol(scenario)
    except Exception as exc:                                # noqa: BLE001 (reported whole)
        _FAILED.append(f"{type(exc).__name__}: {exc}")
        return "error", _FAILED[-1]


def exit_now(code: int) -> None:
    """End this process with ``code`` once its output is flushed, without the interpreter's
    teardown: with torch, numba and matplotlib loaded, freeing every module takes about a
    second of a run's wall time, per process, after everything is written. For a process
    whose files are all closed and moved into place (``python -m twin.run``'s, once ``main``
    returned; the second process, once its pool let it go). Under a profiler, a tracer or
    coverage, which write what they gathered in the teardown, it is an ordinary ``sys.exit``."""
    if _teardown_wanted():
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):   # a closed pipe: nothing more can reach it anyway
            pass
    os._exit(code)


def _teardown_wanted() -> bool:
    return (sys.getprofile() is not None or sys.gettrace() is not None
            or "coverage" in sys.modules)


def _end_worker() -> None:
    if not _teardown_wanted():
        exit_now(0)


def _worker_start() -> None:
    # Ctrl-C reaches the whole process group: the run's own process reports it and stops this
    import atexit
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the year is the run's critical path; the protocol beside it yields the CPU to it (its
    # batched power flow would otherwise take a share of the year's core)
    if hasattr(os, "nice"):
        os.nice(10)
    # the pool's last job is done and multiprocessing's own exit has run by the time atexit
    # calls this (spawn ends its process with sys.exit): what is left is the teardown
    atexit.register(_end_worker)


class Beside:
    """The evaluation protocol in a second process (``spawn``: a fresh interpreter, no state
    shared with this one), started before the year's first hour. The scenario travels to it
    whole; the protocol writes nothing, and its numbers are those :func:`evaluate_protocol`
    gives here.

    ``plots``: the process, idle once the protocol is done, imports the plotting modules while
    the year goes on, and then draws a share of the year's figures (:meth:`draw`) while this
    process draws the rest: the figures are those :func:`twin.plots.write_all` draws here.
    """

    def __init__(self, scenario: Scenario, *, plots: bool = False) -> None:
        import multiprocessing

        self._pool = multiprocessing.get_context("spawn").Pool(1, initializer=_worker_start)
        self._job = self._pool.apply_async(_protocol_worker, (scenario,))
        if plots:
            self._pool.apply_async(_import_plots)         # after the protocol, in its idle time

    def ready(self) -> bool:
        return self._job.ready()

    def result(self) -> dict:
        """The protocol's summary (waits for it); raises :class:`RunError` with its error."""
        status, value = self._job.get()
        if status != "ok":
            raise RunError(f"evaluation protocol: {value}")
        return value

    def draw(self, tables: dict, out_dir, figures: Sequence[str], options: dict):
        """Start drawing ``figures`` of ``tables`` into ``out_dir`` there, once the protocol is
        done (none where it failed); the returned job's ``get()`` gives ("ok", paths) or
        ("error", message)."""
        return self._pool.apply_async(_plots_worker, (tables, str(out_dir), list(figures),
                                                      options))

    def close(self) -> None:
        """Let the process end once its jobs are done, and wait for it."""
        self._pool.close()
        self._pool.join()

    def stop(self) -> None:
        self._pool.terminate()
        self._pool.join()


def _import_plots() -> None:
    import twin.plots  # noqa: F401 (the import is the work: matplotlib's start)


def _plots_worker(tables: dict, out_dir: str, figures: list[str], options: dict
                  ) -> tuple[str, Any]:
    """Figures of :func:`twin.plots.write_all` in the second process: their paths, or the
    error as text."""
    if _FAILED:
        return "error", f"not drawn: the evaluation protocol failed ({_FAILED[-1]})"
    try:
        from twin import plots

        return "ok", [str(p) for p in plots.write_all(tables, out_dir, figures=figures,
                                                      **options)]
    except Exception as exc:                                # noqa: BLE001 (reported whole)
        return "error", f"{type(exc).__name__}: {exc}"
