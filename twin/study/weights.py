"""``python -m twin.study weights SCENARIO``: reward weights against SCORE, alpha_vol, alpha_RER (paper Sec. IV-B-5).

The weights are the paper's: w_vol in ``--w-vol`` (1..5) with w_RER = 1, w_RER in ``--w-rer``
(1..5) with w_vol = 1 (Tables weights, vol_weight, RER_weight), and the triples of Table
weight_searching (``--grid``). Each weight is one run per controller: the scenario's ``reward``
section set to it, then the paper's protocol (``--episodes`` of ``--episode-hours``, the
scenario's evaluation seed). An optimising controller (``lqp``, ``ip``, ``hho``, ``gwo``)
optimises the hour's reward under that weight, so it re-solves under each. ``ddpg`` first
trains one policy per weight, ``--train-episodes`` episodes from the policy shipped for the
network (its file in ``policies/`` of the results folder), then is evaluated with it. SCORE is
the sum of the weighted reward, as in the paper: SCOREs of different weights measure different
things; alpha_vol and alpha_RER do not depend on the weights.

Writes ``runs.csv``; ``weights.md`` with the four tables (and each as CSV: ``table_weights``,
``table_vol_weight``, ``table_rer_weight``, ``table_weight_searching``); ``voltage.png`` and
``voltage.csv``, the voltage of ``--bus`` over the first evaluation episode under the two
weights of ``--profile`` (Fig. voltage-fluctuation); ``study.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

import twin
from twin.build import build, episode_plan
from twin.grid import load_case
from twin.protocol import evaluate_protocol
from twin.recorder import Recorder
from twin.scenario import Scenario
from twin.study import common
from twin.study.sweep import Run, SweepOptions, sweep
from twin.train import _key_values

__all__ = ["add_arguments", "run", "weight_run", "PAPER_GRID"]

PAPER_GRID = "1:1:0.01,1:1:0.005,1:1:0.05,0.5:0.5:0.01,5:5:0.01"
"""Table weight_searching: (w_vol, w_RER, w_gen)."""
LEARNING = ("ddpg",)
"""Controllers that learn: one policy is trained per weight."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser)
    g = parser.add_argument_group("weights")
    g.add_argument("--controllers", default="lqp,ddpg", metavar="A,B,...",
                   help="controllers to evaluate under each weight (default lqp,ddpg)")
    g.add_argument("--w-vol", default="1,2,3,4,5", metavar="W,...",
                   help="w_vol values, each with w_RER = 1 (1,2,3,4,5)")
    g.add_argument("--w-rer", default="1,2,3,4,5", metavar="W,...",
                   help="w_RER values, each with w_vol = 1 (1,2,3,4,5)")
    g.add_argument("--grid", default=PAPER_GRID, metavar="V:R:G,...",
                   help="(w_vol, w_RER, w_gen) triples of Table weight_searching "
                        f"(default {PAPER_GRID}; '' for none)")
    g.add_argument("--episodes", type=int, default=20, metavar="N",
                   help="evaluation episodes per run (20)")
    g.add_argument("--episode-hours", type=int, default=100, metavar="T",
                   help="hours per evaluation episode (100)")
    g.add_argument("--train-episodes", type=int, default=10, metavar="E",
                   help="ddpg: training episodes per weight, from the shipped policy (10)")
    g.add_argument("--train-hours", type=int, default=128, metavar="T",
                   help="ddpg: hours per training episode (128)")
    g.add_argument("--train-ddpg", default="", metavar="K=V,...",
                   help="ddpg: DDPGConfig fields for the training, as python -m twin.train "
                        "--ddpg takes them (e.g. warmup=128)")
    g.add_argument("--bus", type=int, default=15, metavar="N",
                   help="the bus of the voltage profile (15, as the paper's figure)")
    g.add_argument("--profile", default="1:1,5:1", metavar="V:R,V:R",
                   help="the two (w_vol, w_RER) of the voltage profile (1:1,5:1)")


def run(args: argparse.Namespace) -> int:
    return common.run_study(args, "weights", lambda sc, p: _plan(args, sc, p), _execute)


def _triples(text: str, flag: str, n: int, problems: list[str]) -> list[tuple[float, ...]]:
    out = []
    for part in [t for t in text.split(",") if t.strip()]:
        vals = common.numbers(part.replace(":", ","), f"{flag} {part.strip()!r}", problems)
        if len(vals) == n:
            out.append(tuple(vals))
        elif len(vals) == len(part.split(":")):
            problems.append(f"{flag}: {part.strip()!r} must be {n} numbers joined by ':'")
    return out


def _plan(args, scenario: Scenario, problems: list[str]) -> dict:
    ctrls = common.controllers(args.controllers, "--controllers", problems)
    w_gen = scenario.reward.w_gen
    weights: list[tuple[float, float, float]] = []
    for v in common.numbers(args.w_vol, "--w-vol", problems):
        weights.append((v, 1.0, w_gen))
    for r in common.numbers(args.w_rer, "--w-rer", problems):
        weights.append((1.0, r, w_gen))
    weights += [t for t in _triples(args.grid, "--grid", 3, problems)]  # type: ignore[misc]
    profile = _triples(args.profile, "--profile", 2, problems)
    if not problems and len(profile) != 2:
        problems.append(f"--profile: give two weights V:R,V:R, got {args.profile!r}")
    for flag, value in (("--episodes", args.episodes), ("--episode-hours", args.episode_hours),
                        ("--train-episodes", args.train_episodes),
                        ("--train-hours", args.train_hours)):
        if value < 1:
            problems.append(f"{flag}: must be >= 1, got {value}")
    try:
        train_ddpg = _key_values(args.train_ddpg)
    except ValueError as exc:
        problems.append(f"--train-ddpg: {exc}")
    net = load_case(scenario.network)
    if args.bus not in [int(b) for b in net.bus_id]:
        problems.append(f"--bus: {net.name} has no bus {args.bus} (its buses: "
                        f"{int(net.bus_id.min())}..{int(net.bus_id.max())})")
    if problems:
        return {}
    weights = list(dict.fromkeys(weights))          # in order, each once
    for v, r in profile:
        if (v, r, w_gen) not in weights:
            weights.append((v, r, w_gen))
    ev = dataclasses.replace(scenario.evaluation, episodes=args.episodes,
                             episode_hours=args.episode_hours)
    base = scenario.replace(evaluation=ev)
    # the training budget is part of a learning controller's runs only: changing it leaves
    # the finished runs of the others to be reused
    train = {"train_episodes": args.train_episodes, "train_hours": args.train_hours,
             "train_ddpg": train_ddpg}
    runs = [Run(_key(c.name, w), {"scenario": base, "controller": c.name, "w_vol": w[0],
                                  "w_rer": w[1], "w_gen": w[2],
                                  **(train if c.name in LEARNING else {})})
            for c in ctrls for w in weights]
    return {"scenario": base, "runs": runs, "controllers": [c.name for c in ctrls],
            "weights": weights, "bus": args.bus, "w_gen": w_gen,
            "profile": [(v, r, w_gen) for v, r in profile],
            "options": {k: getattr(args, k) for k in ("episodes", "episode_hours",
                                                      "train_episodes", "train_hours",
                                                      "train_ddpg")}}


def _key(ctrl: str, w: tuple[float, float, float]) -> str:
    return f"{ctrl}/w_vol={w[0]:g}/w_rer={w[1]:g}/w_gen={w[2]:g}"


def weighted(scenario: Scenario, w_vol: float, w_rer: float, w_gen: float) -> Scenario:
    return scenario.replace(reward=dataclasses.replace(scenario.reward, w_vol=w_vol,
                                                       w_rer=w_rer, w_gen=w_gen))


def shipped_policy(network: str) -> Path:
    """The policy shipped for a network (``ieee33``): where ``ddpg`` training starts."""
    return Path(twin.__file__).parent / "data" / "policies" / f"{network}.safetensors"


def weight_run(run: Run) -> dict:
    """The row of one weight run: train (a learning controller), then the protocol."""
    p = run.params
    sc = weighted(p["scenario"], p["w_vol"], p["w_rer"], p["w_gen"])
    params: dict = {}
    train_s, updates = math.nan, 0
    if p["controller"] in LEARNING:
        params["checkpoint"], train_s, updates = _train(sc, p)
    t0 = time.perf_counter()
    res = evaluate_protocol(sc, controller=p["controller"], controller_params=params)
    return {"controller": p["controller"], "w_vol": p["w_vol"], "w_rer": p["w_rer"],
            "w_gen": p["w_gen"], "score": res["score"], "score_std": res["score_std"],
            "alpha_vol_percent": res["alpha_vol_percent"],
            "vol_rms_percent": res["vol_rms_percent"],
            "alpha_rer_percent": res["alpha_rer_percent"],
            "violated_hours_percent": 100.0 * res["episode_hours_with_violations"]
            / (res["n_episodes"] * res["episode_hours"]),
            "train_episodes": p.get("train_episodes", 0), "train_updates": updates,
            "train_s": train_s, "eval_s": time.perf_counter() - t0,
            "policy": str(params.get("checkpoint", ""))}


def _train(sc: Scenario, p: Mapping[str, Any]) -> tuple[str, float, int]:
    """One ddpg policy for this weight, from the shipped one (the training's own files in
    ``policies/<key>/`` of the results folder); its path, the training's wall time and its
    number of updates. A budget too small for one update (the agent waits for its warm-up
    transitions first) would leave the shipped policy as it is: an error, not a result."""
    from twin.training import TrainOptions, train

    out = Path(p["out"]) / "policies" / _key(p["controller"], (p["w_vol"], p["w_rer"],
                                                               p["w_gen"])).replace("/", "_")
    opts = TrainOptions(episodes=p["train_episodes"], seed=0, episode_hours=p["train_hours"],
                        init=str(shipped_policy(load_case(sc.network).name)),
                        checkpoint_every=max(p["train_episodes"], 1), eval_every=0, hinge=5.0,
                        ddpg=dict(p["train_ddpg"]))
    t0 = time.perf_counter()
    summary = train(sc, out=out, options=opts, progress=False, log=lambda *a, **k: None)
    if summary["n_updates"] == 0:
        raise ValueError(f"ddpg: {p['train_episodes']} training episodes of "
                         f"{p['train_hours']} h made no update (the agent fills its replay "
                         "buffer with its warm-up transitions first, 256 by default); give more "
                         "--train-episodes or --train-hours, or --train-ddpg warmup=N")
    return summary["policy"], time.perf_counter() - t0, int(summary["n_updates"])


# -- what the study writes -----------------------------------------------------------------
def _execute(plan: dict, out: Path, options: SweepOptions) -> bool:
    started = time.time()
    runs = [Run(r.key, {**r.params, "out": str(out.resolve())}) for r in plan["runs"]]
    table = sweep(runs, weight_run, out, options, log=common.log)
    common.write_table(table, out, "runs", "Weight runs, one row per controller and weight")
    ok = bool((table["status"] == "ok").all())
    good = table[table["status"] == "ok"]
    md = [f"# Reward weights — {plan['scenario'].name}\n",
          f"{plan['options']['episodes']} episodes of {plan['options']['episode_hours']} h "
          f"(evaluation seed {plan['scenario'].evaluation.seed}); ddpg trained "
          f"{plan['options']['train_episodes']} episodes of {plan['options']['train_hours']} h "
          "per weight from the shipped policy. SCORE is the weighted reward's.\n"]
    w_gen = plan["w_gen"]
    if good.empty:                     # every run failed: the tables have nothing to show
        good = pd.DataFrame(columns=["controller", "w_vol", "w_rer", "w_gen", "policy",
                                     "score", "alpha_vol_percent", "alpha_rer_percent"])
    for stem, title, sel, cols in (
            ("table_weights", "Table weights: SCORE and alpha_vol against w_vol (w_RER = 1)",
             (good["w_rer"] == 1) & (good["w_gen"] == w_gen), ["w_vol", "score",
                                                                 "alpha_vol_percent"]),
            ("table_vol_weight", "Table vol_weight: alpha_RER and alpha_vol against w_vol",
             (good["w_rer"] == 1) & (good["w_gen"] == w_gen), ["w_vol", "alpha_rer_percent",
                                                                 "alpha_vol_percent"]),
            ("table_rer_weight", "Table RER_weight: alpha_RER and alpha_vol against w_RER "
             "(w_vol = 1)", (good["w_vol"] == 1) & (good["w_gen"] == w_gen),
             ["w_rer", "alpha_rer_percent", "alpha_vol_percent"]),
            ("table_weight_searching", "Table weight_searching: alpha_vol and alpha_RER per "
             "(w_vol, w_RER, w_gen)", _in_grid(good, plan),
             ["w_vol", "w_rer", "w_gen", "alpha_vol_percent", "alpha_rer_percent", "score"])):
        t = good[sel][["controller", *cols]]
        common.write_table(t, out, stem, title)
        md += [f"## {title}\n", common.markdown(t) if len(t) else "(no runs)\n"]
    (out / ".weights.md.tmp").write_text("\n".join(md), encoding="utf-8")
    (out / ".weights.md.tmp").replace(out / "weights.md")
    profile = voltage_profile(plan, good, out)
    common.write_record(out, "weights", plan["scenario"], options, {
        "controllers": plan["controllers"], "weights": plan["weights"], **plan["options"],
        "bus": plan["bus"], "profile_weights": plan["profile"], "profile_episode": profile},
        started)
    return ok


def _in_grid(good: pd.DataFrame, plan: dict):
    rows = np.zeros(len(good), dtype=bool)
    for v, r, g in plan["weights"]:
        if v == r:                              # the paper's grid keeps w_vol = w_RER
            rows |= ((good["w_vol"] == v) & (good["w_rer"] == r) & (good["w_gen"] == g)).to_numpy()
    return rows


def voltage_profile(plan: dict, good: pd.DataFrame, out: Path) -> dict:
    """Fig. voltage-fluctuation: |V| of the chosen bus over the first evaluation episode, under
    the two profile weights, for every controller that ran under both."""
    sc = plan["scenario"]
    starts, seeds = episode_plan(sc)
    net = load_case(sc.network)
    bus = plan["bus"]
    series = {}
    for ctrl in plan["controllers"]:
        for w in plan["profile"]:
            row = good[(good["controller"] == ctrl) & (good["w_vol"] == w[0])
                       & (good["w_rer"] == w[1]) & (good["w_gen"] == w[2])]
            if row.empty:
                continue
            params = {"checkpoint": row["policy"].iloc[0]} if ctrl in LEARNING else {}
            wsc = weighted(sc, *w)
            with build(wsc, seeds=[seeds[0]], start_hours=[starts[0]], controller=ctrl,
                       controller_params=params) as tw:
                tw.setup()
                rec = Recorder(tw, ["buses"], sc.evaluation.episode_hours)
                tw.run(sc.evaluation.episode_hours, [rec])
            series[f"vm_pu_{ctrl}_w_vol={w[0]:g}_w_rer={w[1]:g}"] = \
                rec.table("buses")[f"vm_pu_{bus}"].to_numpy()
    frame = pd.DataFrame({"hour": np.arange(sc.evaluation.episode_hours), **series})
    common.write_table(frame, out, "voltage", f"|V| of bus {bus} over evaluation episode 0")
    fig, (ax,) = common.figure(1)
    for col in series:
        ax.plot(frame["hour"], frame[col], label=col[6:], lw=1.2)
    ax.set(xlabel="hour of the episode", ylabel=f"|V| of bus {bus}, p.u.",
           title=f"Voltage of bus {bus} under two weights — {sc.name} ({net.name})")
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize="small")
    common.save_figure(fig, out / "voltage.png")
    return {"start_hour": starts[0], "seed": seeds[0]}
