"""The sweep engine: many independent runs of the twin, on Ray or in this process, gathered into one table.

A study hands :func:`sweep` three things:

- a list of :class:`Run`: a unique ``key`` and ``params``, plain picklable data (a
  :class:`~twin.schema.Scenario` is);
- a function ``fn(run) -> dict`` (or a list of dicts, one per member of a batched run) that
  runs one of them and returns flat rows of numbers and strings; it must be picklable
  (a module-level function) and draw only from generators seeded by ``run.params``;
- an output folder, where ``runs.jsonl`` gets one line per finished run as it arrives.

Each run is one Ray task (one CPU): a local Ray started inside this process by default, its
CPUs capped by ``cpus``; a cluster by ``address`` (or ``RAY_ADDRESS``). ``serial=True`` runs
the same list in this process, in order, without Ray, and gives the same table. A run whose
function raises, or whose worker process dies, is retried up to ``retries`` times; after that
it is recorded as failed with its error, and the other runs go on. A sweep started again reads
``runs.jsonl`` and skips every run already finished with the same params (failed ones are tried
again). The engine does not lock the folder: the study that owns it does
(:class:`twin.results.ResultsFolder`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import socket
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

__all__ = ["Run", "SweepOptions", "SweepError", "sweep", "add_sweep_arguments", "sweep_options",
           "records", "RUNS_FILE"]

RUNS_FILE = "runs.jsonl"
"""One JSON line per finished run: key, fingerprint, status, attempts, error, wall_s, rows."""

RunFunction = Callable[["Run"], "Mapping[str, Any] | Sequence[Mapping[str, Any]]"]


class SweepError(RuntimeError):
    """The sweep cannot start: Ray missing or unreachable, or a run list that is not one."""


@dataclass(frozen=True)
class Run:
    """One run of a sweep: ``key`` names it in the table (unique), ``params`` is what ``fn`` needs."""

    key: str
    params: Mapping[str, Any] = field(default_factory=dict)

    def fingerprint(self) -> str:
        """A digest of ``params``: a finished run is reused only for the same params."""
        text = json.dumps(self.params, sort_keys=True, default=repr)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True)
class SweepOptions:
    serial: bool = False
    """Run in this process, in order, without Ray."""
    cpus: int | None = None
    """CPUs of the local Ray (None: all of this machine's); ignored with ``address``."""
    address: str | None = None
    """A Ray cluster's address (``host:port``, ``ray://host:port``, ``auto``); None: a local Ray
    unless ``RAY_ADDRESS`` names one."""
    retries: int = 2
    """Attempts after the first, for a run that raised or whose worker died."""
    progress: bool = True

    def where(self) -> str:
        """What ran the sweep, for a study's JSON record."""
        if self.serial:
            return "serial"
        address = self.address or os.environ.get("RAY_ADDRESS")
        return f"ray {address}" if address else f"ray local, {self.cpus or os.cpu_count()} CPUs"


def add_sweep_arguments(parser) -> None:
    """The sweep engine's options on a study's sub-parser."""
    g = parser.add_argument_group("sweep (how the runs are spread)")
    g.add_argument("--serial", action="store_true",
                   help="run every run in this process, in order, without Ray (same table)")
    g.add_argument("--cpus", type=int, default=None, metavar="N",
                   help="CPUs of the local Ray started for the study (default: all)")
    g.add_argument("--address", default=None, metavar="ADDR",
                   help="a Ray cluster to run on (host:port, ray://host:port or auto; default "
                        "RAY_ADDRESS if set, else a local Ray)")
    g.add_argument("--retries", type=int, default=2, metavar="R",
                   help="attempts after the first for a run that fails or whose worker dies (2)")


def sweep_options(args, problems: list[str]) -> SweepOptions:
    """:class:`SweepOptions` from a study's parsed arguments; bad values go into ``problems``."""
    if args.cpus is not None and args.cpus < 1:
        problems.append(f"--cpus: must be >= 1, got {args.cpus}")
    if args.retries < 0:
        problems.append(f"--retries: must be >= 0, got {args.retries}")
    if args.serial and args.address:
        problems.append("--serial and --address: give one")
    return SweepOptions(serial=args.serial, cpus=args.cpus, address=args.address,
                        retries=max(args.retries, 0), progress=not getattr(args, "quiet", False))


def sweep(runs: Sequence[Run], fn: RunFunction, out: str | os.PathLike,
          options: SweepOptions = SweepOptions(), log=print) -> pd.DataFrame:
    """Run every run not finished yet in ``out``; return the table of all of them.

    The table has one row per row ``fn`` returned (a batched run gives several), in the order
    of ``runs``: ``run`` (the key), the row's columns, ``status`` (``ok`` or ``failed``),
    ``attempts`` and ``error`` (empty where it succeeded). Its values do not depend on how the
    runs were spread; ``wall_s`` (a run's wall time) is kept in ``runs.jsonl`` only.
    """
    keys = [r.key for r in runs]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise SweepError(f"run keys must be unique; named twice: {', '.join(twice[:5])}")
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / RUNS_FILE
    done = {k: rec for k, rec in _read_records(path).items()
            if rec.get("status") == "ok"}
    todo = [r for r in runs if r.key not in done or done[r.key].get("fingerprint")
            != r.fingerprint()]
    waiting = {r.key for r in todo}
    finished = {r.key: done[r.key] for r in runs if r.key not in waiting}
    if finished:
        log(f"{len(finished)} of {len(runs)} runs finished already ({path}); "
            f"{len(todo)} to run")
    bar = _bar(options.progress, len(runs), len(finished))

    def record(run: Run, status: str, attempts: int, error: str, wall_s: float,
               rows: list[dict]) -> None:
        rec = {"key": run.key, "fingerprint": run.fingerprint(), "status": status,
               "attempts": attempts, "error": error, "wall_s": wall_s, "rows": rows}
        _append(path, rec)
        finished[run.key] = rec
        if bar is not None:
            bar.update(1)
        if status != "ok":
            log(f"{run.key}: failed after {attempts} attempts: {error.splitlines()[-1]}")

    try:
        if todo:
            if options.serial:
                _serial(todo, fn, options.retries, record, log)
            else:
                _on_ray(todo, fn, options, record, log)
    finally:
        if bar is not None:
            bar.close()
    return _table(runs, finished)


# -- the two ways to run -------------------------------------------------------------------
def _attempt(fn: RunFunction, run: Run) -> tuple[str, Any, float]:
    """One attempt of one run: ("ok", rows, wall) or ("failed", traceback text, wall)."""
    t0 = time.perf_counter()
    try:
        rows = _rows(fn(run))
        return "ok", rows, time.perf_counter() - t0
    except Exception:                                  # noqa: BLE001 (recorded whole)
        return "failed", traceback.format_exc(limit=8), time.perf_counter() - t0


def _serial(todo: list[Run], fn: RunFunction, retries: int, record, log) -> None:
    for run in todo:
        for attempt in range(1, retries + 2):
            status, payload, wall = _attempt(fn, run)
            if status == "ok" or attempt > retries:
                break
            log(f"{run.key}: attempt {attempt} failed ({payload.splitlines()[-1]}); retrying")
        record(run, status, attempt, "" if status == "ok" else payload, wall,
               payload if status == "ok" else [])


def _on_ray(todo: list[Run], fn: RunFunction, options: SweepOptions, record, log) -> None:
    ray = _start_ray(options)
    started_here = ray is not None
    if ray is None:
        import ray                                       # already initialised by the caller
    pending: dict = {}
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(_attempt)   # retries are counted here
        fn_ref = ray.put(fn)
        pending.update({task.remote(fn_ref, run): (run, 1) for run in todo})
        while pending:
            # a bounded wait: Ctrl-C reaches Python between two waits, not after a task ends
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            if not ready:
                continue
            ref = ready[0]
            run, attempt = pending.pop(ref)
            try:
                status, payload, wall = ray.get(ref)
            except ray.exceptions.RayError as exc:       # the worker died, or Ray lost the task
                status, payload, wall = "failed", f"{type(exc).__name__}: {_first_line(exc)}", math.nan
            if status != "ok" and attempt <= options.retries:
                log(f"{run.key}: attempt {attempt} failed ({payload.splitlines()[-1]}); "
                    "retrying")
                pending[task.remote(fn_ref, run)] = (run, attempt + 1)
                continue
            record(run, status, attempt, "" if status == "ok" else payload, wall,
                   payload if status == "ok" else [])
    finally:
        for ref in pending:                    # interrupted: nothing left running
            ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()


def _start_ray(options: SweepOptions):
    """Ray, initialised for the sweep; None where the caller initialised it already (a test
    module starts one Ray for all its sweeps)."""
    try:
        import ray
    except ImportError:
        raise SweepError("Ray is not installed: pip install 'twin[study]' (or pip install "
                         "'ray>=2.9'), or run with --serial") from None
    if ray.is_initialized():
        return None
    address = options.address or os.environ.get("RAY_ADDRESS") or None
    if address:
        _check_reachable(address)
    try:
        if address:
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     logging_level=logging.ERROR)
        else:
            # numpy's BLAS and torch in each worker on one thread: a task holds one CPU
            one = {k: "1" for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                    "OPENBLAS_NUM_THREADS")}
            ray.init(num_cpus=options.cpus or os.cpu_count() or 1, runtime_env={"env_vars": one},
                     object_store_memory=200 * 2 ** 20, include_dashboard=False,
                     log_to_driver=False, logging_level=logging.ERROR)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise SweepError(f"Ray at {address or 'a local start'}: {_first_line(exc)}; "
                         "check the address, or run with --serial") from None
    return ray


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A ``host:port`` address that does not answer fails in seconds, not after Ray's own
    minute of retries; ``auto`` and ``ray://`` addresses are left to Ray."""
    plain = address.removeprefix("ray://")
    if address == "auto" or ":" not in plain:
        return
    host, _, port = plain.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except (OSError, ValueError) as exc:
        raise SweepError(f"Ray address {address}: nothing answers there ({exc}); start the "
                         "cluster (ray start --head) or leave --address out for a local Ray") \
            from None


# -- records and the table -----------------------------------------------------------------
def records(out: str | os.PathLike) -> dict[str, dict]:
    """The records of ``out``'s ``runs.jsonl`` by key, as a sweep started again reads them
    (the last line of a key wins), whatever params they ran with: what a study's report reads
    back without running anything."""
    return _read_records(Path(out) / RUNS_FILE)


def _rows(result) -> list[dict]:
    rows = [result] if isinstance(result, Mapping) else list(result)
    out = []
    for row in rows:
        if not isinstance(row, Mapping):
            raise TypeError(f"a run returned {type(row).__name__}, not a dict row")
        out.append({str(k): _plain(v) for k, v in row.items()})
    return out


def _plain(v):
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else str(v)          # JSON has no NaN; inf as text
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    raise TypeError(f"a row value must be a number, bool or text, got {type(v).__name__}")


def _append(path: Path, rec: dict) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(rec, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _read_records(path: Path) -> dict[str, dict]:
    """The records of ``runs.jsonl`` by key, the last line of a key winning; a torn last line
    (a process killed while writing) is skipped."""
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("key"), str):
            out[rec["key"]] = rec
    return out


def _table(runs: Sequence[Run], finished: dict[str, dict]) -> pd.DataFrame:
    rows = []
    for run in runs:
        rec = finished.get(run.key)
        if rec is None:
            continue
        tail = {"status": rec["status"], "attempts": rec["attempts"], "error": rec["error"]}
        for row in rec["rows"] or [{}]:
            rows.append({"run": run.key, **row, **tail})
    table = pd.DataFrame(rows)
    return table


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _bar(enabled: bool, total: int, initial: int):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit="run", desc="runs", mininterval=0.5,
                file=sys.stderr, dynamic_ncols=True)
