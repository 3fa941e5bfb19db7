"""``python -m twin.run SCENARIO``: step a scenario hour by hour and write what happened.

Writes into the results folder (``--out``, default ``results/<scenario name>``):

- ``metrics``, ``buses``, ``generators``, ``renewables`` (and ``branches``, ``devices``)
  hourly tables as Parquet (or CSV), one row per hour and scenario;
- ``summary.json``: the scenario, seeds, the versions of the packages that ran, the
  policy file and its SHA-256 (a ``ddpg`` run), the run's shares of hours with
  violations, energy totals (``load_mwh``, ...), SCORE / alpha_vol / alpha_RER of
  the run and of the paper's evaluation protocol, and the wall times;
- PNG plots (:func:`twin.plots.write_all`: voltage heat map and feeder profile, daily
  renewables, generation mix, violations per day and class);
- ``events.csv``: the faults that happened, and when; ``timing.csv``: each
  hour's wall time of the controller, the power flow and the other components.

The evaluation protocol's episodes do not depend on the year, so where two or more CPUs are
free to the process they run in a second process while the year steps (``--serial``: after
it, in this one); the two give the same numbers.

Every file is written to a temporary name and moved into place. A
checkpoint is saved every ``outputs.checkpoint_every_h`` hours; ``--resume``
continues an interrupted run from it (or from the one before, where the
newest is damaged), and the result equals an uninterrupted run.

twin writes only inside the results folder and removes only what it
created there (:mod:`twin.results`): the folder is locked while a run
writes into it, and checked writable before the first hour. Exit status:
0 done, 1 the run failed (what was computed is kept), 2 the scenario or the
command line is invalid, or the results folder cannot be used (nothing is
computed), 130 interrupted.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any, cast

import numpy as np

from twin import metrics as twin_metrics
from twin.build import Twin, build
from twin.cli import (command_parser, controllers_help, exit_codes_help, help_epilog,
                      scenarios_help)
from twin.checkpoint import CheckpointError, load_state, remove_checkpoints, save_state
from twin.components.base import ComponentError
from twin.components.reward import HourlyMetrics
from twin.errors import RunError
from twin.protocol import Beside, cpus, evaluate_protocol, exit_now
from twin.recorder import Recorder, arrow_table
from twin.results import ResultsError, ResultsFolder
from twin.scenario import Scenario, ScenarioError, load_scenario, notes

__all__ = ["run_scenario", "evaluate_protocol", "RunError", "main"]

PACKAGES = ("twin", "numpy", "scipy", "numba", "simpy", "pandas", "pyyaml", "pyarrow",
            "matplotlib", "tqdm", "gymnasium", "highspy")
"""The packages every run has (twin's dependencies): their versions go into the summary."""
OPTIONAL_PACKAGES = {"torch": "torch", "safetensors": "safetensors", "cyipopt": "cyipopt",
                     "fmpy": "fmpy", "pythonfmu": "pythonfmu"}
"""Distribution -> module of the optional packages: recorded where the run imported them."""


def run_scenario(scenario: Scenario, out_dir: str | Path, *, resume: bool = False,
                 progress: bool = True, evaluate: bool = True, plots: bool | None = None,
                 log=print, serial: bool | None = None) -> dict:
    """Run ``scenario`` and write its results folder; returns the summary.

    ``serial``: run the evaluation protocol after the year in this process; None (default)
    does so only where fewer than two CPUs are free to the process, else the protocol runs
    beside the year in a second process (:class:`twin.protocol.Beside`). The twin's components
    are closed (an FMU's instances freed) when it ends, also after an error or Ctrl-C."""
    with build(scenario, compile_helper=True) as twin:
        return _run_built(twin, scenario, out_dir, resume=resume, progress=progress,
                          evaluate=evaluate, plots=plots, log=log, serial=serial)


def _run_built(twin: Twin, scenario: Scenario, out_dir: str | Path, *, resume: bool,
               progress: bool, evaluate: bool, plots: bool | None, log, serial: bool | None
               ) -> dict:
    out = Path(out_dir)
    ckpt_dir = out / "checkpoint"
    twin.setup()
    rec = _recorder(twin, scenario, log)
    folders = tuple(ckpt_dir.name + s for s in ("", ".old", ".tmp"))
    # the folder is created, checked writable and locked before the first hour is computed
    for note in notes(scenario):
        log(f"note: {note}")
    with ResultsFolder(out, checkpoints=folders):
        if resume:
            _restore(twin, rec, scenario, ckpt_dir, log)
            log(f"resuming {scenario.name or scenario.source} at hour {rec.filled} of "
                f"{scenario.hours}")
        every = scenario.outputs.checkpoint_every_h or scenario.hours
        beside = None
        draw = scenario.outputs.plots if plots is None else plots
        if evaluate and not (cpus() < 2 if serial is None else serial):
            beside = Beside(scenario, plots=draw)
        bar = _progress(progress, scenario, rec.filled)
        observers = [rec] + ([lambda t, o: bar.update(1)] if bar is not None else [])
        t_start = time.perf_counter()
        try:
            while rec.filled < scenario.hours:
                chunk = min(every - rec.filled % every, scenario.hours - rec.filled)
                twin.run(chunk, observers)
                if rec.filled < scenario.hours and scenario.outputs.checkpoint_every_h:
                    _checkpoint(twin, rec, scenario, ckpt_dir)
        except ComponentError as exc:
            _write_tables(rec, out, scenario)
            raise RunError(f"{exc}; the {rec.filled} hours before it are in {out}, and "
                           f"--resume continues from the last checkpoint") from exc
        finally:
            if bar is not None:
                bar.close()
            if beside is not None and sys.exc_info()[0] is not None:
                beside.stop()                    # the year failed or was interrupted
        wall = time.perf_counter() - t_start
        tables = {name: rec.table(name) for name in rec.tables}
        figures = None
        if draw:
            figures = _Figures(_mask_diverged(tables), out, beside,
                               dict(title=scenario.name or Path(scenario.source).stem,
                                    controller=scenario.controller.name, feeder=_feeder(twin),
                                    vm_limits=_vm_limits(twin)))
        _write_tables(rec, out, scenario, tables)
        summary = _summary(twin, rec, scenario, wall)
        if notes(scenario):
            summary["notes"] = notes(scenario)
        try:
            if beside is not None:
                if progress and not beside.ready():
                    log("waiting for the evaluation protocol (running beside the year)")
                summary["evaluation"] = beside.result()
            elif evaluate:
                try:
                    summary["evaluation"] = evaluate_protocol(scenario, progress=progress)
                except Exception as exc:     # named as beside the year (twin.protocol.Beside)
                    raise RunError(f"evaluation protocol: {type(exc).__name__}: {exc}") from exc
        except BaseException:
            _write_json(out / "summary.json", summary)          # the year's, kept
            if beside is not None:
                beside.stop()
            raise
        _write_json(out / "summary.json", summary)
        _write_events(out / "events.csv", twin)
        try:
            if figures is not None:
                figures.draw()
        finally:
            if beside is not None:
                if sys.exc_info()[0] is not None:
                    beside.stop()
                else:
                    beside.close()
        remove_checkpoints(ckpt_dir)
    return summary


def _recorder(twin: Twin, scenario: Scenario, log) -> Recorder:
    """The run's recorder; too large a recording is a problem of the scenario, found before hour 0."""
    try:
        return Recorder(twin, scenario.outputs.tables, scenario.hours, max_bytes=2 ** 30)
    except ValueError as exc:
        if scenario.scenarios == 1:
            raise ScenarioError([f"hours: {exc}"], scenario.source or None) from None
    log(f"{scenario.scenarios} scenarios: recording the metrics table only (the per-bus and "
        "per-unit tables of every scenario would take more than 1 GiB)")
    try:
        return Recorder(twin, ("metrics",), scenario.hours)
    except ValueError as exc:
        raise ScenarioError([f"scenarios: {exc}; fewer scenarios or hours"],
                            scenario.source or None) from None


# -- pieces ----------------------------------------------------------------------------------
def _progress(enabled: bool, scenario: Scenario, done: int):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=scenario.hours, initial=done, unit="h", mininterval=0.5,
                desc=scenario.name or "run", file=sys.stderr, dynamic_ncols=True)


def _meta(scenario: Scenario) -> dict:
    d = scenario.to_dict()
    d.pop("source", None)
    d.pop("outputs", None)
    return d


def _resume_meta(scenario: Scenario) -> dict:
    """What a checkpoint must share with the run that resumes it: the scenario and the tables."""
    return {**_meta(scenario), "outputs": {"tables": list(scenario.outputs.tables)}}


def _checkpoint(twin: Twin, rec: Recorder, scenario: Scenario, directory: Path) -> None:
    save_state(directory, {"meta": json.dumps(_resume_meta(scenario), sort_keys=True,
                                              default=str),
                           "scheduler": twin.scheduler.get_state(),
                           "recorder": rec.get_state()}, keep_previous=True)


def _restore(twin: Twin, rec: Recorder, scenario: Scenario, directory: Path, log=print) -> None:
    try:
        state = load_state(directory, log=log)
    except FileNotFoundError:
        raise RunError(f"--resume: no checkpoint in {directory}; run without --resume") from None
    except CheckpointError as exc:
        raise RunError(f"--resume: {exc}; run without --resume to start over") from None
    want = json.loads(json.dumps(_resume_meta(scenario), sort_keys=True, default=str))
    try:
        have = json.loads(state["meta"])
    except (KeyError, TypeError, ValueError):
        have = None
    if have != want:
        diff = _differences(have, want) if isinstance(have, dict) else ["(no options saved)"]
        raise RunError(f"--resume: the checkpoint in {directory} was written with other "
                       f"options: {'; '.join(diff[:10])}"
                       + (f"; and {len(diff) - 10} more" if len(diff) > 10 else "")
                       + "; run with the same options, or without --resume to start over")
    try:
        twin.scheduler.set_state(state["scheduler"])
        rec.set_state(state["recorder"])
    except ComponentError as exc:       # a component that cannot restore (an FMU without state)
        raise RunError(f"--resume: {exc.message}") from None
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise RunError(f"--resume: the checkpoint in {directory} does not fit this run "
                       f"({type(exc).__name__}: {exc}); run without --resume to start over") \
            from None


def _differences(have, want, path: str = "") -> list[str]:
    """Key paths where two plain-data trees differ, with both values."""
    if isinstance(have, dict) and isinstance(want, dict):
        out = []
        for k in sorted(set(have) | set(want), key=str):
            where = f"{path}.{k}" if path else str(k)
            if k not in have:
                out.append(f"{where}: not in the checkpoint, {_brief(want[k])} now")
            elif k not in want:
                out.append(f"{where}: {_brief(have[k])} in the checkpoint, not set now")
            else:
                out += _differences(have[k], want[k], where)
        return out
    if have == want:
        return []
    return [f"{path}: {_brief(have)} in the checkpoint, {_brief(want)} now"]


def _brief(value) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= 60 else text[:57] + "..."


def _replace_file(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)


def _write_tables(rec: Recorder, out: Path, scenario: Scenario,
                  tables: dict | None = None) -> None:
    """The hourly tables (those of ``tables`` where given, else the recorder's) and timing.csv."""
    out.mkdir(parents=True, exist_ok=True)
    for name in rec.tables:
        df = tables[name] if tables is not None else rec.table(name)
        if scenario.outputs.format == "parquet":
            import pyarrow.parquet as pq  # type: ignore[import-untyped]
            table = arrow_table(df, rec.units(name))
            _replace_file(out / f"{name}.parquet", lambda p, t=table: pq.write_table(t, p))
        else:
            _replace_file(out / f"{name}.csv", lambda p, df=df: df.to_csv(p, index=False))
    timing = rec.timing_table()
    _replace_file(out / "timing.csv", lambda p: timing.to_csv(p, index=False))


BESIDE_FIGURES = ("voltage_heatmap", "voltage_profile", "generation_mix")
"""The figures the second process draws where the protocol ran beside the year (about half of
the drawing time of a year's figures); this process draws the others meanwhile."""


class _Figures:
    """The year's figures (:func:`twin.plots.write_all`), shared with the second process where
    there is one. Its share is handed over at once, when the year ends, and drawn there once
    the protocol is done, while this process writes the tables and the summary; this process
    draws the rest in :meth:`draw`, and whatever the second process could not draw."""

    def __init__(self, tables: dict, out: Path, beside: Beside | None, options: dict) -> None:
        self.tables, self.out, self.options = tables, out, options
        self.job = None
        if beside is not None:
            self.job = beside.draw({k: tables[k] for k in ("buses", "metrics") if k in tables},
                                   out, BESIDE_FIGURES, options)

    def draw(self) -> None:
        from twin import plots as twin_plots

        mine = [f for f in twin_plots.FIGURES if self.job is None or f not in BESIDE_FIGURES]
        twin_plots.write_all(self.tables, self.out, figures=mine, **self.options)
        if self.job is not None:
            status, _ = self.job.get()
            if status != "ok":                # e.g. the process died: draw its share here
                twin_plots.write_all(self.tables, self.out, figures=BESIDE_FIGURES,
                                     **self.options)


def _mask_diverged(tables: dict) -> dict:
    """For the plots: bus voltages of hours whose power flow did not converge are blank.

    The tables keep those hours' last iterates (for diagnosis); drawn, one of them would
    stretch the heat map's colour range over the ordinary hours.
    """
    if "buses" not in tables or "metrics" not in tables:
        return tables
    bad = ~tables["metrics"]["converged"].to_numpy(bool)
    if not bad.any():
        return tables
    buses = tables["buses"].copy()
    cols = [c for c in buses.columns if c.startswith("vm_pu_")]
    buses.loc[bad, cols] = np.nan
    return {**tables, "buses": buses}


def _feeder(twin: Twin) -> dict[int, int] | None:
    """Each bus id's parent bus id along a radial feeder (for the voltage profile); None if meshed."""
    net = twin.net
    if not net.topology.is_radial:
        return None
    parent = net.topology.parent
    return {int(net.bus_id[i]): int(net.bus_id[parent[i]]) for i in range(net.n_bus)
            if parent[i] >= 0}


def _vm_limits(twin: Twin) -> tuple[float, float]:
    """The voltage band every load bus is held to (the tightest, where buses differ), p.u."""
    net = twin.net
    load = np.setdiff1d(np.arange(net.n_bus), [net.slack])
    return float(np.max(net.vm_min_pu[load])), float(np.min(net.vm_max_pu[load]))


def _write_json(path: Path, data: dict) -> None:
    def default(x):
        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
        return str(x)
    _replace_file(path, lambda p: p.write_text(json.dumps(data, indent=2, default=default) + "\n",
                                               encoding="utf-8"))


def _write_events(path: Path, twin: Twin) -> None:
    # an event's label may hold commas ("violated: branch_rating, gen_q"): quoted as CSV needs
    rows = [(f"{t:g}", label) for t, label in twin.scheduler.event_log if label]

    def write(p: Path) -> None:
        with p.open("w", encoding="utf-8", newline="") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(("t_h", "event"))
            writer.writerows(rows)
    _replace_file(path, write)


def _versions() -> dict:
    """Python's and the packages' versions: twin's dependencies, and the optional ones imported."""
    out: dict[str, str | None] = {"python": sys.version.split()[0]}
    used = [d for d, module in OPTIONAL_PACKAGES.items() if module in sys.modules]
    for pkg in PACKAGES + tuple(used):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def _policy(controller) -> dict | None:
    """The policy file a learned controller decides with (``ddpg``'s ``checkpoint``): the path
    and the SHA-256 of its bytes, so that a summary names exactly the weights that ran."""
    path = getattr(controller, "checkpoint", None)
    if not isinstance(path, (str, os.PathLike)) or not Path(path).is_file():
        return None
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"path": str(Path(path).resolve()), "sha256": digest.hexdigest(),
            "bytes": Path(path).stat().st_size}


def _summary(twin: Twin, rec: Recorder, scenario: Scenario, wall: float) -> dict:
    a = {k[1]: v[:rec.filled] for k, v in rec.arrays.items() if k[0] == "metrics"}
    m = cast(HourlyMetrics, twin.components["metrics"])
    hours = rec.filled
    ev: dict[str, Any] = twin_metrics.evaluation_summary(a["reward"], a["j_vol"], a["j_rer"],
                                                         m.n_load, m.n_renewable)
    share = {k: float(np.mean(a[k])) for k in ("load_voltage", "gen_q", "branch_rating",
                                               "power_balance")}
    share["any_violation"] = float(np.mean(a["n_violated"] > 0))
    share["reverse_flow"] = float(np.mean(a["p_slack_mw"] < 0))
    share["renewables_exceed_load"] = float(np.mean(a["p_renewable_avail_mw"] > a["p_load_mw"]))
    share["curtailment"] = float(np.mean(a["p_curtailed_mw"] > 1e-9))
    # p_load_mw summed over 1-h rows is load_mwh
    energy = {f"{k[2:-3]}_mwh": float(a[k].sum() / twin.n_scenarios)
              for k in ("p_load_mw", "p_renewable_avail_mw", "p_renewable_mw", "p_curtailed_mw",
                        "p_thermal_mw", "p_loss_mw")}
    energy["grid_import_mwh"] = float(np.maximum(a["p_slack_mw"], 0).sum() / twin.n_scenarios)
    energy["grid_export_mwh"] = float(np.maximum(-a["p_slack_mw"], 0).sum() / twin.n_scenarios)
    parts = {n: c.summary() for n, c in twin.components.items() if c.summary()}
    for part in parts.values():             # storage: its energy in the run's balance
        if "charge_mwh" in part:
            for k in ("charge_mwh", "discharge_mwh", "self_discharge_mwh"):
                energy[f"storage_{k}"] = energy.get(f"storage_{k}", 0.0) + part[k]
    times = twin.scheduler.times
    extra: dict[str, Any] = {"components": parts} if parts else {}
    if (policy := _policy(twin.controller)) is not None:
        extra["policy"] = policy
    return {
        "scenario": scenario.to_dict(), "seeds": list(twin.seeds),
        "start_hours": list(twin.start_hours), "hours": hours, "versions": _versions(),
        "run": {"score": ev["score"], "score_per_hour": ev["score"] / max(hours, 1),
                "alpha_vol_percent": ev["alpha_vol_percent"],
                "alpha_rer_percent": ev["alpha_rer_percent"],
                "vol_rms_percent": ev["vol_rms_percent"],
                "n_load": m.n_load, "n_renewable": m.n_renewable,
                "score_per_scenario": [float(x) for x in ev["episode_scores"]]},
        "share_of_hours": share, "energy_per_scenario": energy,
        "max_balance_error_mw": float(np.max(np.abs(np.where(a["power_balance"], 0.0,
                                                              a["balance_error_mw"])),
                                             initial=0.0)),
        "times_s": {"wall": wall, "scheduler_total": times.total,
                    **{f"component_{k}": v for k, v in times.per_component.items()},
                    "recording": times.observers, "scheduler_overhead": times.scheduler,
                    # making the power flow's kernels ready at build: apart from the hours' work
                    "compile": twin.kernels.seconds if twin.kernels else 0.0},
        "kernels": {"compiled": bool(twin.kernels and twin.kernels.compiled),
                    "cache_dir": twin.kernels.cache_dir if twin.kernels else "",
                    "helped": twin.kernels.helped if twin.kernels else 0},
        "events": [[t, label] for t, label in twin.scheduler.event_log if label],
        **extra,
    }


EXIT_CODES = {0: "done",
              1: "the run failed (what was computed up to then is kept in the results folder)",
              2: "the scenario or a command-line value is invalid, or the results folder cannot "
                 "be used (nothing is computed)",
              130: "interrupted (Ctrl-C); --resume continues from the last checkpoint"}


def build_parser() -> argparse.ArgumentParser:
    epilog = help_epilog(
        scenarios_help(), controllers_help("--controller"),
        "The results folder (default results/<scenario name>, in the working directory) gets "
        "the hourly tables, summary.json, the plots, events.csv and timing.csv; twin writes "
        "nothing outside it.",
        exit_codes_help(EXIT_CODES))
    ap = command_parser("twin.run", "twin-run", "Step a scenario hour by hour, then run the "
                        "paper's evaluation protocol, and write what happened into a results "
                        "folder.", epilog)
    ap.add_argument("scenario", metavar="SCENARIO", help="a shipped scenario's name or a "
                    "scenario YAML file")
    ap.add_argument("--out", help="results folder (default results/<scenario name>)")
    ap.add_argument("--hours", type=int, help="hours to simulate (overrides the scenario)")
    ap.add_argument("--controller", help="controller alias or module:Class (overrides)")
    ap.add_argument("--seed", type=int, help="seed of scenario 0 (overrides)")
    ap.add_argument("--scenarios", type=int, help="B, scenarios stepped together (overrides)")
    ap.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    ap.add_argument("--no-eval", action="store_true",
                    help="skip the paper's evaluation protocol in the summary")
    ap.add_argument("--serial", action="store_true",
                    help="run the evaluation protocol after the year in this process (default: "
                         "beside the year in a second process where two CPUs are free)")
    ap.add_argument("--no-plots", action="store_true", help="write no PNG plots")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli = {"hours": ("--hours", args.hours), "seed": ("--seed", args.seed),
           "scenarios": ("--scenarios", args.scenarios),
           "controller.name": ("--controller", args.controller)}
    out = None
    try:
        scenario = load_scenario(args.scenario, cli=cli)
        out = Path(args.out) if args.out else Path("results") / (scenario.name
                                                                  or Path(args.scenario).stem)
        # run_scenario builds the twin (every configuration problem) before writing anything
        summary = run_scenario(scenario, out, resume=args.resume, progress=not args.quiet,
                               evaluate=not args.no_eval,
                               plots=False if args.no_plots else None,
                               serial=True if args.serial else None,
                               log=lambda s: print(s, file=sys.stderr))
    except (ScenarioError, ResultsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RunError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        ckpt = out / "checkpoint" if out is not None else None
        where = (f"--resume continues from the checkpoint in {ckpt}"
                 if ckpt is not None and ckpt.exists() else "no checkpoint was saved yet")
        print(f"\ninterrupted; {where}", file=sys.stderr)
        return 130
    run = summary["run"]
    share = summary["share_of_hours"]
    print(f"{scenario.name or args.scenario}: {summary['hours']} h x "
          f"{len(summary['seeds'])} scenario(s) in {summary['times_s']['wall']:.2f} s -> {out}")
    print(f"  run        SCORE/h {run['score_per_hour']:.2f}  alpha_vol "
          f"{run['alpha_vol_percent']:.3f} %  alpha_RER {run['alpha_rer_percent']:.1f} %")
    print("  hours with violations: " + ", ".join(
        f"{k} {100 * v:.1f} %" for k, v in share.items()))
    if "evaluation" in summary:
        e = summary["evaluation"]
        print(f"  evaluation {e['n_episodes']} x {e['episode_hours']} h: SCORE {e['score']:.1f}"
              f"  alpha_vol {e['alpha_vol_percent']:.3f} %  alpha_RER "
              f"{e['alpha_rer_percent']:.1f} %")
    return 0


if __name__ == "__main__":
    exit_now(main())        # everything is written: the interpreter's teardown is not waited for
