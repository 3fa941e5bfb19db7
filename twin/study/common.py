"""What the study kinds share: their options, the results folder, tables, plots and the JSON record.

Every study writes into ``results/<scenario name>/study-<kind>/`` (or ``--out``): CSV and
Markdown tables, PNG plots, ``study.json`` (what ran: the scenario, the seeds, the packages'
versions, where the runs ran: a Ray address or serial) and the sweep's ``runs.jsonl``
(:mod:`twin.study.sweep`). The folder is locked while the study writes
(:class:`twin.results.ResultsFolder`).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import pandas as pd

from twin.checks import check_controller
from twin.errors import TwinError
from twin.results import ResultsError, ResultsFolder
from twin.run import _replace_file, _versions, _write_json
from twin.scenario import Scenario, ScenarioError, load_scenario
from twin.schema import ControllerSpec
from twin.study.sweep import SweepError, SweepOptions, add_sweep_arguments, sweep_options

__all__ = ["add_common_arguments", "controllers", "numbers", "run_study", "write_table",
           "markdown", "write_record", "figure", "save_figure", "summarise", "log"]


def add_common_arguments(parser) -> None:
    """SCENARIO, --out, --quiet and the sweep's options, on a study's sub-parser."""
    parser.add_argument("scenario", metavar="SCENARIO",
                        help="a shipped scenario's name or a scenario YAML file")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="results folder (default results/<scenario name>/study-<kind>)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_sweep_arguments(parser)


def controllers(text: str, flag: str, problems: list[str]) -> list[ControllerSpec]:
    """``nominal,lqp,...`` as controller specs, each name checked (packages included)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        problems.append(f"{flag}: name at least one controller")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        problems.append(f"{flag}: named twice: {', '.join(twice)}")
    for i, name in enumerate(names):
        check_controller(name, {}, f"{flag}[{i}]", problems)
    return [ControllerSpec(n) for n in names]


def numbers(text: str, flag: str, problems: list[str], *, positive: bool = True) -> list[float]:
    """``1,2,3`` as finite numbers; one that is not is a problem naming it and the flag."""
    out: list[float] = []
    if not text.strip():
        return out                                  # '' names none
    for part in text.split(","):
        part = part.strip()
        try:
            x = float(part)
        except ValueError:
            problems.append(f"{flag}: {part!r} is not a number")
            continue
        if not math.isfinite(x) or (positive and x <= 0):
            problems.append(f"{flag}: {part!r} must be a finite number"
                            + (" > 0" if positive else ""))
            continue
        out.append(x)
    return out


def run_study(args, kind: str, prepare: Callable[[Scenario, list[str]], Any],
              execute: Callable[[Any, Path, SweepOptions], bool]) -> int:
    """The frame every study kind runs in: load the scenario and check every option
    (``prepare`` returns the study's plan, and adds what is wrong to the problems: one
    message, exit 2), then lock the results folder and ``execute`` the plan (True: every
    run succeeded). Exit status as :data:`twin.study.__main__.EXIT_CODES`."""
    problems: list[str] = []
    options = sweep_options(args, problems)
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    plan = prepare(scenario, problems)
    if problems:
        print("error: " + "\n  ".join(["the study's options:", *problems]), file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else (Path("results") / (scenario.name or
                                                               Path(args.scenario).stem)
                                           / f"study-{kind}")
    try:
        with ResultsFolder(out):
            ok = execute(plan, out, options)
    except (SweepError, ResultsError, ScenarioError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except TwinError as exc:
        print(f"error: {exc}; the runs finished before it are kept in {out}", file=sys.stderr)
        return 1
    print(f"{kind}: {'done' if ok else 'some runs failed (see the table)'} -> {out}",
          file=sys.stderr)
    return 0 if ok else 1


def log(message: str) -> None:
    print(message, file=sys.stderr)


# -- outputs -------------------------------------------------------------------------------
def write_table(table: pd.DataFrame, out: Path, stem: str, title: str = "",
                digits: int = 4) -> None:
    """``stem.csv`` and ``stem.md`` (a Markdown table, numbers to ``digits`` significant)."""
    _replace_file(out / f"{stem}.csv", lambda p: table.to_csv(p, index=False))
    text = (f"# {title}\n\n" if title else "") + markdown(table, digits)
    _replace_file(out / f"{stem}.md", lambda p: p.write_text(text, encoding="utf-8"))


def markdown(table: pd.DataFrame, digits: int = 4) -> str:
    """A pipe table; floats to ``digits`` significant digits, a missing value as an empty cell."""
    def cell(v) -> str:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return ""
        if isinstance(v, float):
            return f"{v:.{digits}g}"
        return str(v).replace("|", "\\|").replace("\n", " ")
    head = "| " + " | ".join(map(str, table.columns)) + " |"
    rule = "|" + "---|" * len(table.columns)
    body = ["| " + " | ".join(cell(v) for v in row) + " |"
            for row in table.itertuples(index=False)]
    return "\n".join([head, rule, *body]) + "\n"


def write_record(out: Path, kind: str, scenario: Scenario, options: SweepOptions,
                 extra: dict, started: float) -> None:
    """``study.json``: what ran, so a reader can run it again."""
    meta = scenario.to_dict()
    meta.pop("outputs", None)
    _write_json(out / "study.json", {
        "kind": kind, "command": " ".join(["python -m twin.study", *sys.argv[1:]]),
        "scenario": meta, "ran_on": options.where(), "retries": options.retries,
        "versions": {**_versions(), **_ray_version()}, "wall_s": time.time() - started,
        **extra})


def _ray_version() -> dict:
    if "ray" not in sys.modules:
        return {}
    from importlib import metadata
    return {"ray": metadata.version("ray")}


def figure(rows: int = 1, height: float = 4.0, width: float = 8.0):
    """A matplotlib Figure (no pyplot: no window, no global state) and its ``rows`` axes."""
    from matplotlib.figure import Figure

    from twin.plots import DPI

    fig = Figure(figsize=(width, height * rows), dpi=DPI)
    axes = [fig.add_subplot(rows, 1, i + 1) for i in range(rows)]
    return fig, axes


def save_figure(fig, path: Path) -> None:
    """A figure to PNG through a temporary name."""
    fig.tight_layout()
    _replace_file(path, lambda p: fig.savefig(p, format="png"))


def summarise(values: Sequence[float]) -> tuple[float, float]:
    """Mean and population standard deviation; NaN for none."""
    v = [x for x in values if x is not None and not math.isnan(x)]
    if not v:
        return math.nan, math.nan
    m = sum(v) / len(v)
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / len(v))
