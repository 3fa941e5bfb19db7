"""``python -m twin.study faults SCENARIO``: generator faults and the grid's response time (paper Sec. IV-B-4).

For each draw d (of ``--draws``) a fault hour of the year and a weather seed are drawn, and an
order of the eligible units (``--kinds``: thermal, wind, pv); the run with k faults fails the
first k units of that order together at that hour, and repairs them ``--duration-h`` later.
So k + 1 faults are the k faults and one more, at the same hour in the same weather, and every
controller meets the same faults. Each run starts ``--warmup-h`` hours before the fault and
goes on ``--horizon-h`` hours after it. The response time is the rule of
:mod:`twin.study.response`, with the band the run's own normal level: the largest deviation of
the warm-up hours (a day by default: the daily cycle) plus ``--tol-pu`` (or a fixed
``--band-pu``).

Writes ``runs.csv`` (one row per run), ``response.csv``/``.md`` (per controller and number of
faults: mean and spread of the response time over the draws that recovered, the share that
never did), ``response.png`` (Fig. different-response), ``case.csv``/``case.png`` (one fault
hour by hour: the worst load-bus voltage under each controller, and the unit outputs and
voltage setpoints of one controller: Fig. specific-response) and ``study.json``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from twin.build import build
from twin.grid import load_case
from twin.recorder import Recorder
from twin.scenario import Scenario
from twin.schema import ControllerSpec, FaultSpec
from twin.study import common
from twin.study.response import deviation_pu, response_time_h
from twin.study.sweep import Run, SweepOptions, sweep

__all__ = ["add_arguments", "run", "fault_run", "draw_faults"]

KINDS = ("thermal", "wind", "pv")
HOURS_PER_YEAR = 8760


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser)
    g = parser.add_argument_group("faults")
    g.add_argument("--controllers", default="nominal,lqp,hho,gwo,ddpg", metavar="A,B,...",
                   help="controllers to compare (default nominal,lqp,hho,gwo,ddpg)")
    g.add_argument("--max-faults", type=int, default=4, metavar="K",
                   help="runs with 1 .. K units failing together (4)")
    g.add_argument("--draws", type=int, default=10, metavar="N", help="draws per K (10)")
    g.add_argument("--kinds", default=",".join(KINDS), metavar="K,...",
                   help="kinds of unit that may fail: thermal, wind, pv (all)")
    g.add_argument("--fault-hour", type=int, default=None, metavar="H",
                   help="hour of the year the faults start (default: drawn per draw)")
    g.add_argument("--duration-h", type=int, default=6, metavar="H",
                   help="hours until the failed units are repaired (6)")
    g.add_argument("--warmup-h", type=int, default=24, metavar="H",
                   help="hours simulated before the fault; their worst deviation is the run's "
                        "normal level (24)")
    g.add_argument("--horizon-h", type=int, default=48, metavar="H",
                   help="hours simulated from the fault on (48)")
    g.add_argument("--hold-h", type=int, default=3, metavar="H",
                   help="hours the voltages must stay inside the band to count as recovered (3)")
    g.add_argument("--tol-pu", type=float, default=0.001, metavar="X",
                   help="the band: the normal level plus this, p.u. (0.001)")
    g.add_argument("--band-pu", type=float, default=None, metavar="X",
                   help="a fixed band instead: deviation from 1.0 p.u. at most X")
    g.add_argument("--seed", type=int, default=None,
                   help="seed of the draws (default: the scenario's seed)")
    g.add_argument("--case", default=None, metavar="K:D",
                   help="the case study's run: K faults of draw D (default 1:0)")
    g.add_argument("--case-controller", default=None, metavar="NAME",
                   help="whose unit outputs and setpoints the case study shows (default: the "
                        "last of --controllers)")


def run(args: argparse.Namespace) -> int:
    return common.run_study(args, "faults", lambda sc, p: _plan(args, sc, p), _execute)


# -- the plan ------------------------------------------------------------------------------
def _plan(args, scenario: Scenario, problems: list[str]) -> dict:
    ctrls = common.controllers(args.controllers, "--controllers", problems)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    for k in kinds:
        if k not in KINDS:
            problems.append(f"--kinds: {k!r} is not one of {', '.join(KINDS)}")
    net = load_case(scenario.network)
    units = [n for n, kind in zip(net.gens.name, net.gens.kind) if kind in kinds]
    if args.max_faults < 1:
        problems.append(f"--max-faults: must be >= 1, got {args.max_faults}")
    elif args.max_faults > len(units):
        problems.append(f"--max-faults: {args.max_faults} faults but {net.name} has only "
                        f"{len(units)} units of kinds {', '.join(kinds)} "
                        f"({', '.join(units)})")
    for flag, value, low in (("--draws", args.draws, 1), ("--duration-h", args.duration_h, 1),
                             ("--warmup-h", args.warmup_h, 1), ("--horizon-h", args.horizon_h, 1),
                             ("--hold-h", args.hold_h, 1)):
        if value < low:
            problems.append(f"{flag}: must be >= {low}, got {value}")
    if args.hold_h > args.horizon_h:
        problems.append(f"--hold-h: {args.hold_h} h cannot fit in --horizon-h {args.horizon_h}")
    if args.fault_hour is not None and not 0 <= args.fault_hour < HOURS_PER_YEAR:
        problems.append(f"--fault-hour: must be in 0..8759, got {args.fault_hour}")
    for flag, value in (("--tol-pu", args.tol_pu), ("--band-pu", args.band_pu)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            problems.append(f"{flag}: must be a number >= 0, got {value}")
    case_k, case_d = 1, 0
    if args.case:
        try:
            case_k, case_d = (int(x) for x in args.case.split(":"))
        except ValueError:
            problems.append(f"--case: {args.case!r} is not K:D (two whole numbers)")
        if not (1 <= case_k <= args.max_faults and 0 <= case_d < args.draws):
            problems.append(f"--case: {args.case} is not a run of the study (K in 1.."
                            f"{args.max_faults}, D in 0..{args.draws - 1})")
    case_ctrl = args.case_controller or (ctrls[-1].name if ctrls else "")
    if ctrls and case_ctrl not in [c.name for c in ctrls]:
        problems.append(f"--case-controller: {case_ctrl!r} is not one of --controllers")
    if problems:
        return {}
    seed = scenario.seed if args.seed is None else args.seed
    draws = draw_faults(units, args.max_faults, args.draws, seed, args.fault_hour)
    runs = []
    for ctrl in ctrls:
        for k in range(1, args.max_faults + 1):
            for d, (order, hour, wseed) in enumerate(draws):
                runs.append(Run(f"{ctrl.name}/faults={k}/draw={d}", {
                    "scenario": scenario, "controller": ctrl.name, "n_faults": k, "draw": d,
                    "units": tuple(order[:k]), "fault_hour": hour, "seed": wseed,
                    "warmup_h": args.warmup_h, "horizon_h": args.horizon_h,
                    "duration_h": args.duration_h, "hold_h": args.hold_h,
                    "tol_pu": args.tol_pu, "band_pu": args.band_pu}))
    return {"scenario": scenario, "runs": runs, "seed": seed, "draws": draws,
            "case": (case_k, case_d), "case_controller": case_ctrl,
            "controllers": [c.name for c in ctrls], "max_faults": args.max_faults,
            "options": {k: getattr(args, k) for k in ("draws", "kinds", "fault_hour",
                                                      "duration_h", "warmup_h", "horizon_h",
                                                      "hold_h", "tol_pu", "band_pu")}}


def draw_faults(units: list[str], max_faults: int, draws: int, seed: int,
                fault_hour: int | None = None) -> list[tuple[list[str], int, int]]:
    """Per draw: an order of the units (k faults fail the first k), the fault hour of the
    year (``fault_hour`` or drawn), the weather seed; from one generator seeded by ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xFA17]))
    out = []
    for _ in range(draws):
        order = [units[i] for i in rng.permutation(len(units))[:max_faults]]
        hour = int(rng.integers(0, HOURS_PER_YEAR)) if fault_hour is None else fault_hour
        out.append((order, hour, int(rng.integers(0, 2 ** 31))))
    return out


# -- one run -------------------------------------------------------------------------------
def fault_scenario(p: Mapping[str, Any]) -> Scenario:
    """The scenario of one run: the warm-up, then the faults, then the horizon."""
    base: Scenario = p["scenario"]
    warmup = p["warmup_h"]
    name = p["controller"]
    # the scenario's parameters belong to the scenario's controller only (as in twin.run)
    params = base.controller.params if name == base.controller.name else {}
    return base.replace(
        start_hour=(p["fault_hour"] - warmup) % HOURS_PER_YEAR, hours=warmup + p["horizon_h"],
        seed=p["seed"], scenarios=1, controller=ControllerSpec(name, params),
        faults=tuple(FaultSpec(u, warmup, p["duration_h"]) for u in p["units"]))


def simulate(scenario: Scenario, tables=("metrics",)) -> Recorder:
    """Step the scenario's hours with a recorder of ``tables``; the recorder."""
    with build(scenario) as twin:
        twin.setup()
        rec = Recorder(twin, list(tables), scenario.hours)
        twin.run(scenario.hours, [rec])
    return rec


def fault_run(run: Run) -> dict:
    """The row of one fault run (picklable: the sweep's run function)."""
    p = run.params
    rec = simulate(fault_scenario(p))
    a = {k[1]: v[:, 0] for k, v in rec.arrays.items() if k[0] == "metrics"}
    dev = deviation_pu(a["vm_min_pu"], a["vm_max_pu"])
    warmup = p["warmup_h"]
    normal = float(np.nanmax(dev[:warmup])) if np.isfinite(dev[:warmup]).any() else math.nan
    band = p["band_pu"] if p["band_pu"] is not None else normal + p["tol_pu"]
    resp = response_time_h(dev, warmup, band, p["hold_h"])
    after = slice(warmup, None)
    return {"controller": p["controller"], "n_faults": p["n_faults"], "draw": p["draw"],
            "units": " ".join(p["units"]), "fault_hour": p["fault_hour"], "seed": p["seed"],
            "normal_pu": normal, "band_pu": band,
            "peak_pu": float(np.nanmax(dev[after])) if np.isfinite(dev[after]).any() else math.nan,
            "recovered": resp is not None, "response_h": resp,
            "violated_hours": int((a["n_violated"][after] > 0).sum()),
            "non_converged_hours": int(a["power_balance"][after].sum()),
            "reward_after_fault": float(a["reward"][after].sum())}


# -- what the study writes -----------------------------------------------------------------
def _execute(plan: dict, out: Path, options: SweepOptions) -> bool:
    started = time.time()
    table = sweep(plan["runs"], fault_run, out, options, log=common.log)
    common.write_table(table, out, "runs", "Fault runs, one row per run")
    ok = bool((table["status"] == "ok").all())
    summary = response_table(table[table["status"] == "ok"])
    common.write_table(summary, out, "response", "Response time against the number of faulted "
                       "generators (hours; mean and spread over the draws that recovered)")
    response_plot(summary, out / "response.png", plan["scenario"].name)
    case = case_study(plan, out)
    common.write_record(out, "faults", plan["scenario"], options, {
        "seed": plan["seed"], "controllers": plan["controllers"], **plan["options"],
        "draws_drawn": [{"units": d[0], "fault_hour": d[1], "seed": d[2]}
                        for d in plan["draws"]],
        "case": {"n_faults": plan["case"][0], "draw": plan["case"][1],
                 "controller": plan["case_controller"], "units": case},
        "rule": "response time: hours from the fault until the worst load-bus deviation from "
                "1.0 p.u. is inside the band for hold_h hours in a row; band = the warm-up "
                "hours' largest deviation + tol_pu (or band_pu)"}, started)
    return ok


def response_table(table: pd.DataFrame) -> pd.DataFrame:
    """Per controller and number of faults: draws, mean/std/min/max response time of those that
    recovered, the share never recovered, the mean peak deviation."""
    rows: list[dict] = []
    if table.empty:
        return pd.DataFrame(rows)
    for (ctrl, k), g in table.groupby(["controller", "n_faults"], sort=False):
        rec = g[g["recovered"].astype(bool)]["response_h"].astype(float)
        mean, std = common.summarise(list(rec))
        rows.append({"controller": ctrl, "n_faults": int(k), "draws": len(g),
                     "response_mean_h": mean, "response_std_h": std,
                     "response_min_h": float(rec.min()) if len(rec) else math.nan,
                     "response_max_h": float(rec.max()) if len(rec) else math.nan,
                     "never_recovered_percent": 100.0 * (1 - len(rec) / len(g)),
                     "peak_deviation_pu": float(g["peak_pu"].astype(float).mean()),
                     "violated_hours_mean": float(g["violated_hours"].mean())})
    return pd.DataFrame(rows)


def response_plot(summary: pd.DataFrame, path: Path, title: str) -> None:
    """Fig. different-response: mean response time (bars from the least to the largest)
    against the number of faulted generators, one line per controller, each a little apart so
    the bars stay readable; below, the share of draws never recovered."""
    fig, (ax, ax2) = common.figure(2, height=3.2)
    n = max(summary["controller"].nunique(), 1) if len(summary) else 1
    for i, (ctrl, g) in enumerate(summary.groupby("controller", sort=False)):
        x = g["n_faults"] + 0.06 * (i - (n - 1) / 2)
        mean = g["response_mean_h"]
        ax.errorbar(x, mean, yerr=[mean - g["response_min_h"], g["response_max_h"] - mean],
                    marker="o", capsize=3, label=ctrl)
        ax2.plot(x, g["never_recovered_percent"], marker="o", label=ctrl)
    ax.set(ylabel="response time, h\n(mean, min to max)",
           title=f"Response to generator faults — {title}")
    ax2.set_ylim(-3, 103)
    ax2.set(xlabel="faulted generators", ylabel="never recovered, % of draws")
    for a in (ax, ax2):
        a.grid(alpha=0.3)
        a.set_xticks(sorted(summary["n_faults"].unique()) if len(summary) else [])
    ax.legend(fontsize="small")
    common.save_figure(fig, path)


def case_study(plan: dict, out: Path) -> str:
    """Fig. specific-response: the case run of every controller hour by hour (its worst
    load-bus voltage deviation), and the case controller's unit outputs and setpoints."""
    k, d = plan["case"]
    runs = {r.params["controller"]: r for r in plan["runs"]
            if r.params["n_faults"] == k and r.params["draw"] == d}
    frames = {}
    hour0 = None
    for ctrl, r in runs.items():
        tables = ("metrics", "generators") if ctrl == plan["case_controller"] else ("metrics",)
        rec = simulate(fault_scenario(r.params), tables)
        m = rec.table("metrics")
        hour0 = m["t_h"] - r.params["warmup_h"]
        frames[f"deviation_pu_{ctrl}"] = deviation_pu(m["vm_min_pu"], m["vm_max_pu"])
        if ctrl == plan["case_controller"]:
            gen = rec.table("generators")
            for c in gen.columns:
                if c.startswith(("p_mw_", "vm_set_pu_", "p_set_mw_")):
                    frames[f"{c}"] = gen[c].to_numpy()
    some = next(iter(runs.values())).params
    case = pd.DataFrame({"hours_from_fault": hour0, **frames})
    common.write_table(case, out, "case", f"Case study: {' '.join(some['units'])} fail at hour "
                       f"{some['fault_hour']} of the year for {some['duration_h']} h")
    fig, axes = common.figure(3, height=2.8)
    for ctrl in runs:
        axes[0].plot(case["hours_from_fault"], case[f"deviation_pu_{ctrl}"], label=ctrl)
    c = plan["case_controller"]
    for col in case.columns:
        if col.startswith("p_mw_"):
            axes[1].plot(case["hours_from_fault"], case[col], label=col[5:])
        if col.startswith("vm_set_pu_"):
            axes[2].plot(case["hours_from_fault"], case[col], label=col[10:])
    axes[0].set(ylabel="worst |1 - V|, p.u.", title=f"{' '.join(some['units'])} fail "
                f"({plan['scenario'].name}, draw {d})")
    axes[1].set(ylabel=f"unit output, MW ({c})")
    axes[2].set(ylabel=f"voltage setpoint, p.u. ({c})", xlabel="hours from the fault")
    for a in axes:
        a.axvspan(0, some["duration_h"], color="tab:red", alpha=0.12, lw=0)
        a.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    axes[1].legend(fontsize="x-small", ncol=6)
    common.save_figure(fig, out / "case.png")
    return " ".join(some["units"])
