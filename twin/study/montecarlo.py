"""``python -m twin.study montecarlo SCENARIO --years N``: the distribution of a weather year's metrics.

Year y (0 .. N-1) is the scenario with seed ``seed + y``: its own weather and load draws. The
years are stepped in groups of ``--batch`` through one batched twin each (scenario b of a batch
equals the run with seed + b bit for bit, so the grouping changes the wall time and nothing
else); each group is one run of the sweep. By default serial runs all years as one batch, and
Ray splits them into one group per CPU.

Per year: SCORE (the year's summed reward, Eq. reward_func), alpha_vol and alpha_RER (Eq.
SCORE over the year's hours), hours with a violated constraint class, curtailed energy and
losses. Writes ``years.csv`` (one row per year), ``distribution.csv``/``.md`` (mean, spread
and percentiles of each metric), ``histograms.png`` (one histogram per metric), ``study.json``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import cast

import numpy as np
import pandas as pd

from twin.build import build
from twin.components.reward import HourlyMetrics
from twin.control import resolve_controller
from twin.recorder import Recorder
from twin.scenario import Scenario
from twin.schema import MAX_HOURS
from twin.study import common
from twin.study.sweep import Run, SweepOptions, sweep

__all__ = ["add_arguments", "run", "year_run", "METRICS"]

METRICS = {"score": "SCORE (summed reward)", "alpha_vol_percent": "alpha_vol, %",
           "alpha_rer_percent": "alpha_RER, %", "violated_hours": "hours with a violation",
           "curtailed_mwh": "curtailed energy, MWh", "loss_mwh": "losses, MWh"}
"""The per-year metrics, with the label of their histogram."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser)
    g = parser.add_argument_group("montecarlo")
    g.add_argument("--years", type=int, default=100, metavar="N", help="weather years (100)")
    g.add_argument("--batch", type=int, default=None, metavar="B",
                   help="years per batched twin, one sweep run each (default: all of them "
                        "serial, one group per CPU on Ray)")
    g.add_argument("--hours", type=int, default=None, metavar="H",
                   help="hours of each year (default: the scenario's hours)")
    g.add_argument("--controller", default=None, metavar="NAME",
                   help="controller (default: the scenario's)")
    g.add_argument("--seed", type=int, default=None,
                   help="seed of year 0; year y uses seed + y (default: the scenario's)")


def run(args: argparse.Namespace) -> int:
    return common.run_study(args, "montecarlo", lambda sc, p: _plan(args, sc, p), _execute)


def _plan(args, scenario: Scenario, problems: list[str]) -> dict:
    if args.years < 1:
        problems.append(f"--years: must be >= 1, got {args.years}")
    if args.batch is not None and args.batch < 1:
        problems.append(f"--batch: must be >= 1, got {args.batch}")
    if args.hours is not None and not 1 <= args.hours <= MAX_HOURS:
        problems.append(f"--hours: must be in 1..{MAX_HOURS}, got {args.hours}")
    ctrl = args.controller or scenario.controller.name
    if args.controller:
        common.controllers(args.controller, "--controller", problems)
    if problems:                                    # (a bad --controller stops here)
        return {}
    hours = args.hours or scenario.hours
    seed = scenario.seed if args.seed is None else args.seed
    params = dict(scenario.controller.params) if ctrl == scenario.controller.name else {}
    base = scenario.replace(hours=hours, faults=scenario.faults)
    batch = args.batch
    if not resolve_controller(ctrl).can_batch:
        batch = 1                                   # a controller that decides one year at a time
    elif batch is None:
        workers = 1 if args.serial else (args.cpus or _cpus())
        batch = math.ceil(args.years / workers)
    runs = []
    for first in range(0, args.years, batch):
        last = min(first + batch, args.years) - 1
        runs.append(Run(f"years={first}-{last}", {
            "scenario": base, "controller": ctrl, "controller_params": params,
            "seeds": [seed + y for y in range(first, last + 1)], "first_year": first}))
    return {"scenario": base, "runs": runs, "seed": seed, "controller": ctrl,
            "options": {"years": args.years, "batch": batch, "hours": hours}}


def _cpus() -> int:
    from twin.machine import cpus
    return cpus()


def year_run(run: Run) -> list[dict]:
    """The rows of a group of years, stepped as one batch (the sweep's run function)."""
    p = run.params
    sc: Scenario = p["scenario"]
    with build(sc, seeds=p["seeds"], controller=p["controller"],
               controller_params=p["controller_params"]) as twin:
        twin.setup()
        rec = Recorder(twin, ["metrics"], sc.hours)
        twin.run(sc.hours, [rec])
        m = cast(HourlyMetrics, twin.components["metrics"])
    a = {k[1]: v for k, v in rec.arrays.items() if k[0] == "metrics"}
    rows = []
    for b, seed in enumerate(p["seeds"]):
        jv = a["j_vol"][:, b]
        ok = np.isfinite(jv)
        rows.append({
            "year": p["first_year"] + b, "seed": seed, "controller": p["controller"],
            "hours": sc.hours, "score": float(a["reward"][:, b].sum()),
            "alpha_vol_percent": float(jv[ok].mean()) / m.n_load * 100 if ok.any() else math.nan,
            "alpha_rer_percent": float(a["j_rer"][:, b].mean()) / m.n_renewable * 100,
            "violated_hours": int((a["n_violated"][:, b] > 0).sum()),
            "curtailed_mwh": float(a["p_curtailed_mw"][:, b].sum()),
            "loss_mwh": float(a["p_loss_mw"][:, b].sum())})
    return rows


def distribution(years: pd.DataFrame) -> pd.DataFrame:
    """Per metric over the years: mean, std, min, the 5th, 50th and 95th percentiles, max."""
    rows = []
    for col in METRICS:
        x = years[col].astype(float).to_numpy()
        x = x[np.isfinite(x)]
        q = np.percentile(x, [5, 50, 95]) if x.size else [math.nan] * 3
        rows.append({"metric": col, "years": int(x.size),
                     "mean": float(x.mean()) if x.size else math.nan,
                     "std": float(x.std()) if x.size else math.nan,
                     "min": float(x.min()) if x.size else math.nan, "p5": float(q[0]),
                     "p50": float(q[1]), "p95": float(q[2]),
                     "max": float(x.max()) if x.size else math.nan})
    return pd.DataFrame(rows)


def _execute(plan: dict, out: Path, options: SweepOptions) -> bool:
    started = time.time()
    t0 = time.perf_counter()
    table = sweep(plan["runs"], year_run, out, options, log=common.log)
    sweep_s = time.perf_counter() - t0
    common.write_table(table, out, "years", "Weather years, one row per year")
    ok = bool((table["status"] == "ok").all())
    good = table[table["status"] == "ok"]
    dist = distribution(good)
    sc = plan["scenario"]
    common.write_table(dist, out, "distribution", f"{len(good)} weather years of {sc.name} "
                       f"under {plan['controller']} ({sc.hours} h each)")
    fig, axes = common.figure(3, height=2.6, width=9)
    fig.clf()
    for i, (col, label) in enumerate(METRICS.items()):
        ax = fig.add_subplot(3, 2, i + 1)
        x = good[col].astype(float).to_numpy()
        ax.hist(x[np.isfinite(x)], bins=min(30, max(5, len(x) // 3)), color="tab:blue",
                alpha=0.8)
        ax.set(xlabel=label, ylabel="years")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{len(good)} weather years — {sc.name}, {plan['controller']}")
    common.save_figure(fig, out / "histograms.png")
    common.write_record(out, "montecarlo", sc, options, {
        "controller": plan["controller"], "seeds": [plan["seed"], plan["seed"]
                                                    + plan["options"]["years"] - 1],
        **plan["options"], "groups": len(plan["runs"]), "sweep_wall_s": sweep_s}, started)
    return ok
