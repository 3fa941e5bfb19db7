"""``python -m twin.compare SCENARIO --controllers nominal,ip,lqp,hho,gwo``: controllers side by side.

Every controller is evaluated under the paper's protocol (Sec. IV-A-2) on
the same episodes: the same start hours, the same weather and load (the
scenario's ``evaluation`` section, or ``--episodes``/``--episode-hours``).
The controllers come from ``--controllers`` or the scenario's
``comparison.controllers`` section (which may give each its parameters).

Writes into the results folder (``--out``, default
``results/<scenario name>/comparison``):

- ``comparison.csv`` and ``comparison.md``: paper Table (eval_res) for twin,
  one row per controller: time per step, SCORE, alpha_vol, alpha_RER, and
  what else a reader needs to trust them (RMS voltage deviation, episode
  hours with a violated constraint class, non-converged hours);
- ``eval_rewards.png``: the reward at each hour of the episodes, averaged
  over them, for the first 100 hours (paper Fig. eval_res);
- ``comparison.json``: all of it, plus each controller's hourly reward
  and the messages it left (hours it could not serve), and the packages' versions.

The results are written after each controller; ``--resume`` skips the
controllers already evaluated on the same scenario and episodes. Every
controller's name, packages and parameters are checked before the first
episode, and the results folder is locked while it is written (:mod:`twin.results`).
Exit status: 0 done, 1 a controller failed (the rows before are kept), 2
invalid input or a results folder in use, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from twin.checks import check_controller
from twin.cli import (command_parser, controllers_help, exit_codes_help, help_epilog,
                      scenarios_help)
from twin.control import ControllerNameError
from twin.results import ResultsError, ResultsFolder
from twin.errors import TwinError
from twin.run import RunError, _replace_file, _versions, _write_json, _meta, evaluate_protocol
from twin.scenario import ControllerSpec, Scenario, ScenarioError, load_scenario

__all__ = ["compare", "main"]

COLUMNS = ("controller", "time_per_step_s", "score", "score_std", "alpha_vol_percent",
           "vol_rms_percent", "alpha_rer_percent", "violated_hours_percent",
           "non_converged_hours", "episodes", "episode_hours", "seed")


def compare(scenario: Scenario, controllers: list[ControllerSpec], out_dir: str | Path, *,
            resume: bool = False, progress: bool = True, plot: bool = True,
            log=lambda s: None, where: str | None = None) -> pd.DataFrame:
    """Evaluate each controller on the scenario's evaluation episodes; write and return the table.

    ``where`` names where the controllers came from in messages (``--controllers``).
    """
    out = Path(out_dir)
    check_controllers(controllers, where, scenario.source or None)
    keys = [_key(s) for s in controllers]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise ScenarioError([f"controller {k!r} is named twice" for k in twice])
    with ResultsFolder(out):
        return _compare(scenario, controllers, out, resume, progress, plot, log)


def check_controllers(controllers: list[ControllerSpec], where: str | None = None,
                      source: str | None = None) -> None:
    """Every controller's name, packages and parameters, before anything runs: one message.

    ``where``: the key path or flag they came from (default ``comparison.controllers``).
    """
    problems: list[str] = []
    for i, spec in enumerate(controllers):
        path = f"{where}[{i}]" if where else f"comparison.controllers[{i}]"
        check_controller(spec.name, spec.params, path, problems)
    if problems:
        raise ScenarioError(problems, source)


def _compare(scenario: Scenario, controllers: list[ControllerSpec], out: Path, resume: bool,
             progress: bool, plot: bool, log) -> pd.DataFrame:
    meta = {"scenario": _meta(scenario)}
    meta["scenario"].pop("comparison", None)
    meta["scenario"].pop("controller", None)
    meta["scenario"].pop("description", None)          # words, not what is evaluated
    done: dict[str, dict] = {}
    path = out / "comparison.json"
    old = None
    if resume and path.exists():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            log(f"{path}: unreadable ({exc}); starting afresh")
    if isinstance(old, dict):
        old_meta = old.get("meta") or {}
        if isinstance(old_meta.get("scenario"), dict):
            old_meta["scenario"].pop("description", None)
        if old_meta == json.loads(json.dumps(meta, default=str)):
            done = {r["key"]: r for r in old.get("results", [])}
        else:
            log(f"{path}: another scenario or other episodes; starting afresh")
    results = []
    for spec in controllers:
        key = _key(spec)
        if key in done:
            log(f"{key}: kept from {path}")
            results.append(done[key])
            continue
        try:
            res = evaluate_protocol(scenario, controller=spec.name,
                                    controller_params=dict(spec.params),
                                    progress=key if progress else False)
        except ScenarioError:
            raise
        except TwinError as exc:
            _write(out, meta, results, plot)
            raise RunError(f"{key}: {exc}; the controllers before it are written to {out}") \
                from exc
        res = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in res.items()}
        res.update(key=key, params=dict(spec.params))
        for m in res["messages"][:5]:
            log(f"{key}: {m}")
        if len(res["messages"]) > 5:
            log(f"{key}: ... {len(res['messages']) - 5} more messages in {path}")
        results.append(res)
        _write(out, meta, results, plot)
    return _table(results)


def _key(spec: ControllerSpec) -> str:
    if not spec.params:
        return spec.name
    return spec.name + "(" + ", ".join(f"{k}={v}" for k, v in sorted(spec.params.items())) + ")"


def _table(results: list[dict]) -> pd.DataFrame:
    rows = [{"controller": r["key"], "time_per_step_s": r["controller_s_per_step"],
             "score": r["score"], "score_std": r["score_std"],
             "alpha_vol_percent": r["alpha_vol_percent"], "vol_rms_percent": r["vol_rms_percent"],
             "alpha_rer_percent": r["alpha_rer_percent"],
             "violated_hours_percent": 100.0 * r["episode_hours_with_violations"]
             / (r["n_episodes"] * r["episode_hours"]),
             "non_converged_hours": r["non_converged_hours"], "episodes": r["n_episodes"],
             "episode_hours": r["episode_hours"], "seed": r["seed"]} for r in results]
    return pd.DataFrame(rows, columns=list(COLUMNS))


def markdown(table: pd.DataFrame) -> str:
    """The table as Markdown, in the paper's units (seconds, SCORE, percent)."""
    head = ("| controller | time per step (s) | SCORE | alpha_vol (%) | RMS dev. (%) | "
            "alpha_RER (%) | hours violated (%) | not converged (h) |")
    lines = [head, "|" + "---|" * 8]
    for r in table.itertuples(index=False):
        lines.append(f"| {r.controller} | {r.time_per_step_s:.3g} | {r.score:.1f} ± "
                     f"{r.score_std:.1f} | {r.alpha_vol_percent:.4f} | {r.vol_rms_percent:.3f} | "
                     f"{r.alpha_rer_percent:.2f} | {r.violated_hours_percent:.1f} | "
                     f"{r.non_converged_hours} |")
    if len(table):
        r = table.iloc[0]
        lines.append("")
        lines.append(f"{r.episodes} episodes x {r.episode_hours} h, evaluation seed {r.seed}.")
    return "\n".join(lines) + "\n"


def _write(out: Path, meta: dict, results: list[dict], plot: bool) -> None:
    table = _table(results)
    _replace_file(out / "comparison.csv", lambda p: table.to_csv(p, index=False))
    _replace_file(out / "comparison.md", lambda p: p.write_text(markdown(table),
                                                                encoding="utf-8"))
    # the versions beside the meta, not in it: a resume compares the meta only
    _write_json(out / "comparison.json", {"meta": meta, "versions": _versions(),
                                          "results": results})
    if plot and results:
        reward_plot(results, out / "eval_rewards.png", title=meta["scenario"].get("name", ""))


def reward_plot(results: list[dict], path: Path, hours: int = 100, title: str = "") -> None:
    """Mean reward at each episode hour, one line per controller (paper Fig. eval_res);
    ``title``: the scenario's name, for the figure's title."""
    from matplotlib.figure import Figure

    from twin.plots import DPI

    fig = Figure(figsize=(8, 4), dpi=DPI)
    ax = fig.add_subplot()
    for r in results:
        y = np.asarray(r["hourly_reward"], float)[:hours]
        ax.plot(np.arange(1, y.size + 1), y, label=r["key"], lw=1.4)
    n = results[0]["n_episodes"]
    ax.set(xlabel="hour of the episode", ylabel=f"reward (mean of {n} episodes)",
           title=f"Evaluation rewards — {title}" if title else "Evaluation rewards")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    _replace_file(path, lambda p: fig.savefig(p, format="png"))


EXIT_CODES = {0: "done",
              1: "a controller failed (the rows of those before it are kept)",
              2: "invalid input (scenario, controllers, a command-line value), or the results "
                 "folder is in use (nothing is evaluated)",
              130: "interrupted (Ctrl-C); --resume keeps the controllers already written"}


def build_parser() -> argparse.ArgumentParser:
    epilog = help_epilog(
        scenarios_help(), controllers_help("--controllers"),
        "Every controller is evaluated on the same episodes (the scenario's evaluation "
        "section). The results folder (default results/<scenario name>/comparison) gets "
        "comparison.csv, comparison.md, comparison.json and eval_rewards.png.",
        exit_codes_help(EXIT_CODES))
    ap = command_parser("twin.compare", "twin-compare", "Evaluate controllers side by side "
                        "under the paper's protocol, on the same episodes, weather and load.",
                        epilog)
    ap.add_argument("scenario", metavar="SCENARIO", help="a shipped scenario's name or a "
                    "scenario YAML file")
    ap.add_argument("--controllers", help="comma-separated aliases or module:Class "
                    "(default: the scenario's comparison.controllers)")
    ap.add_argument("--episodes", type=int, help="N_eval (overrides evaluation.episodes)")
    ap.add_argument("--episode-hours", type=int,
                    help="T_end (overrides evaluation.episode_hours)")
    ap.add_argument("--out", help="results folder (default results/<name>/comparison)")
    ap.add_argument("--resume", action="store_true",
                    help="keep the controllers already evaluated in the results folder")
    ap.add_argument("--no-plots", action="store_true", help="write no PNG")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli = {"evaluation.episodes": ("--episodes", args.episodes),
           "evaluation.episode_hours": ("--episode-hours", args.episode_hours)}
    try:
        scenario = load_scenario(args.scenario, cli=cli)
        where = None
        if args.controllers:
            specs = [ControllerSpec(name=n.strip()) for n in args.controllers.split(",")
                     if n.strip()]
            where = "--controllers"
        else:
            specs = list(scenario.comparison.controllers)
        if not specs:
            raise ScenarioError(["no controllers to compare: give --controllers or a "
                                 "comparison.controllers section"], scenario.source or None)
        out = Path(args.out) if args.out else (Path("results") / (scenario.name or Path(
            args.scenario).stem) / "comparison")
        table = compare(scenario, specs, out, resume=args.resume, progress=not args.quiet,
                        plot=not args.no_plots, log=lambda s: print(s, file=sys.stderr),
                        where=where)
    except (ScenarioError, ControllerNameError, ResultsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RunError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ninterrupted; --resume keeps the controllers already written", file=sys.stderr)
        return 130
    print(markdown(table), end="")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
