"""Every speed figure of the project in one command, beside its target and its earlier figure.

    python bench/all.py                 # everything: about 5 minutes on an idle 2-core machine
    python bench/all.py --quick         # 10 weather-years (time x 10), 3 metaheuristic steps
    python bench/all.py --only year,steps --json results/bench.json

What each figure is (medians where it says repeats; wall time, ``time.perf_counter``):

- ``main job``: ``python -m twin.run year_118 --quiet`` as a user starts it (a subprocess,
  ``ddpg``, the year and the paper's evaluation protocol), into a temporary folder; numba's
  cache warm (a first run fills it). ``--cold`` adds a run with an empty cache.
- ``nominal year``: ``python -m twin.run year_118 --controller nominal --no-eval --no-plots``:
  its run time (``times_s.wall`` of its summary: build, kernels, 8760 hours) and the whole
  command (Python's start, imports, writing the tables).
- ``100 weather-years``: B = 100 scenarios of ieee118 under ``nominal`` for 8760 hours,
  recording the metrics table, in two processes of B = 50 (as ``python -m twin.study
  montecarlo`` runs them: the faster way, the one the target is for) and, for comparison, in
  this process as one batch whose power flow runs on both cores (``--quick``: B = 10, time x 10).
- ``hho`` / ``gwo`` per step: the controller's time per decision on ieee118 with its default
  budget (30 agents x 50 iterations), the median over the steps of a short run.
- ``kernels``: making the power-flow kernels ready in a fresh process: from an empty numba
  cache (compile) and from the cache it filled (load).

Every figure is printed as measured and read at the reference speed (scaled by the
yardstick measured just before and just after its part, ``bench/yardstick.py``: the host's
speed drifts within minutes), beside the target and the figure
the project measured before (issue "Speed to the floor"), with the ratio of the two. This is
a benchmark, not a test: it prints numbers and never fails on them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from yardstick import REFERENCE_MS, yardstick_ms  # noqa: E402

PY = sys.executable


@dataclass
class Figure:
    """One figure: what, seconds measured, the target and the earlier figure (at reference)."""

    name: str
    seconds: float
    target_s: float | None
    before_s: float | None
    note: str = ""
    yardstick_ms: float | None = None
    """The yardstick around this figure's part (the median of the readings before and after
    it): the host's speed drifts within minutes, so each part is read at its own."""


BEFORE = {  # the figures, measured on this machine near the reference speed
    "main job (warm cache)": (20.0, 58.5),       # 56-61 s
    "main job (cold cache)": (35.0, 46.0),       # 76.5 s at 0.59 (2026-12-18, before this change)
    "nominal year: run": (3.0, 6.9),             # 6.6-7.2 s
    "nominal year: whole command": (6.0, None),
    "100 weather-years": (20.0, 51.9),
    "hho per step": (0.1, 0.142),
    "gwo per step": (0.05, None),
    "kernels: compile (cold cache)": (None, 7.0),   # 4-10 s, then counted as hour 0
    "kernels: load (warm cache)": (None, None),
}


def run_cli(args: list[str], env: dict | None = None) -> tuple[float, dict]:
    """Wall time of ``python -m twin.run ARGS`` into a temporary folder, and its summary."""
    with tempfile.TemporaryDirectory(prefix="twin-bench-") as tmp:
        out = Path(tmp) / "out"
        t0 = time.perf_counter()
        subprocess.run([PY, "-m", "twin.run", *args, "--quiet", "--out", str(out)], check=True,
                       cwd=ROOT, env=env, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        return wall, json.loads((out / "summary.json").read_text())


def main_job(repeats: int, cold: bool) -> list[Figure]:
    figs = []
    if cold:
        with tempfile.TemporaryDirectory(prefix="twin-numba-") as cache:
            wall, _ = run_cli(["year_118"], env={**os.environ, "NUMBA_CACHE_DIR": cache})
        figs.append(Figure("main job (cold cache)", wall, *BEFORE["main job (cold cache)"]))
    run_cli(["year_118", "--hours", "24", "--no-eval", "--no-plots"])     # fills the cache
    walls = [run_cli(["year_118"])[0] for _ in range(repeats)]
    figs.append(Figure("main job (warm cache)", statistics.median(walls),
                       *BEFORE["main job (warm cache)"], f"median of {repeats}"))
    return figs


def nominal_year(repeats: int) -> list[Figure]:
    args = ["year_118", "--controller", "nominal", "--no-eval", "--no-plots"]
    runs = [run_cli(args) for _ in range(repeats)]
    whole = statistics.median(w for w, _ in runs)
    inner = statistics.median(s["times_s"]["wall"] for _, s in runs)
    return [Figure("nominal year: run", inner, *BEFORE["nominal year: run"], f"median of {repeats}"),
            Figure("nominal year: whole command", whole, *BEFORE["nominal year: whole command"],
                   f"median of {repeats}")]


def weather_years(quick: bool) -> list[Figure]:
    from twin.build import build
    from twin.recorder import Recorder
    from twin.scenario import load_scenario

    b = 10 if quick else 100
    warm = build(load_scenario("year_118", hours=24, scenarios=b), controller="nominal")
    warm.setup()
    warm.run(24, [])
    sc = load_scenario("year_118", hours=8760, scenarios=b)
    t0 = time.perf_counter()
    tw = build(sc, controller="nominal")
    tw.setup()
    tw.run(sc.hours, [Recorder(tw, ["metrics"], sc.hours)])
    wall = (time.perf_counter() - t0) * (100 / b)
    # python -m twin.study montecarlo runs the years in two processes (the faster way, below):
    # this one-process figure is the comparison, the target is the kept way's
    return [Figure("100 weather-years, one process", wall, None, BEFORE["100 weather-years"][1],
                   (f"B = {b}, time x {100 // b}" if quick else "B = 100") + "; not the kept way")]


def _years_part(b: int, seed: int) -> float:
    """One worker's share of the weather-years (a process of its own, one numba thread)."""
    import numba

    from twin.build import build
    from twin.recorder import Recorder
    from twin.scenario import load_scenario

    numba.set_num_threads(1)
    warm = build(load_scenario("year_118", hours=24, scenarios=b), controller="nominal")
    warm.setup()
    warm.run(24, [])
    sc = load_scenario("year_118", hours=8760, scenarios=b, seed=seed)
    t0 = time.perf_counter()
    tw = build(sc, controller="nominal")
    tw.setup()
    tw.run(sc.hours, [Recorder(tw, ["metrics"], sc.hours)])
    return time.perf_counter() - t0


def weather_years_split(quick: bool) -> list[Figure]:
    """The same years as two processes of B / 2 each, started together (their compile and
    warm-up not timed): the wall time until both are done."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from twin.scenario import load_scenario

    b = 10 if quick else 100
    seed = load_scenario("year_118").seed          # the halves: seeds seed .. seed + B - 1
    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        walls = list(pool.map(_years_part, [b // 2, b - b // 2], [seed, seed + b // 2]))
    return [Figure("100 weather-years, 2 processes", max(walls) * (100 / b),
                   *BEFORE["100 weather-years"],
                   f"2 x B = {b // 2}" + (f", time x {100 // b}" if quick else "")
                   + "; as twin.study montecarlo runs them")]


def metaheuristic_steps(steps: int) -> list[Figure]:
    from twin.build import build
    from twin.scenario import load_scenario

    figs = []
    for name in ("hho", "gwo"):
        sc = load_scenario("year_118", hours=steps + 1)
        tw = build(sc, controller=name)
        tw.setup()
        per_hour = []
        for _ in range(steps + 1):
            tw.run(1, [])
            per_hour.append(tw.scheduler.hour_times["controller"])
        med = statistics.median(per_hour[1:])           # the first hour warms up
        figs.append(Figure(f"{name} per step", med, *BEFORE[f"{name} per step"],
                           f"median of {steps} steps"))
    return figs


def kernel_prep() -> list[Figure]:
    # the case's ratings come from a power flow, so reading it readies the kernels first (the
    # figure includes reading the case, about 0.25 s here):
    # timed together, and "compiled" by numba's own count of cache misses
    code = ("import json, time; from twin.grid import kernels as k; "
            "from twin.grid import load_case; t0 = time.perf_counter(); m = k._misses(); "
            "p = k.prepare(load_case('ieee118'), notice=False); "
            "print(json.dumps([time.perf_counter() - t0, k._misses() > m or p.compiled]))")
    figs = []
    with tempfile.TemporaryDirectory(prefix="twin-numba-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for name in ("kernels: compile (cold cache)", "kernels: load (warm cache)"):
            out = subprocess.run([PY, "-c", code], env=env, cwd=ROOT, check=True,
                                 capture_output=True, text=True).stdout
            seconds, compiled = json.loads(out.strip().splitlines()[-1])
            figs.append(Figure(name, seconds, *BEFORE[name],
                               "compiled" if compiled else "loaded from the cache"))
    return figs


PARTS = {"main": "main job", "year": "nominal year", "years": "100 weather-years",
         "steps": "hho and gwo per step", "kernels": "kernel preparation"}


def table(figs: list[Figure]) -> str:
    rows = ["| figure | measured | yardstick | at reference | target | before | before / now | |",
            "|---|---|---|---|---|---|---|---|"]
    for f in figs:
        scale = 1.0 if f.yardstick_ms is None else REFERENCE_MS / f.yardstick_ms
        ref = f.seconds * scale
        target = "" if f.target_s is None else (f"{f.target_s:g} s: "
                                                 + ("met" if ref <= f.target_s else "missed"))
        before = "" if f.before_s is None else f"{f.before_s:g} s"
        ratio = "" if f.before_s is None else f"{f.before_s / ref:.2f}x"
        ms = "" if f.yardstick_ms is None else f"{f.yardstick_ms:.1f} ms"
        rows.append(f"| {f.name} | {f.seconds:.3f} s | {ms} | {ref:.3f} s | {target} | {before} "
                    f"| {ratio} | {f.note} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="B = 10 weather-years, 3 steps, 1 repeat")
    p.add_argument("--only", default=",".join(PARTS),
                   help=f"comma-separated parts: {', '.join(f'{k} ({v})' for k, v in PARTS.items())}")
    p.add_argument("--repeats", type=int, default=3, help="repeats of the command-line runs")
    p.add_argument("--cold", action="store_true", help="also the main job from an empty numba cache")
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args(argv)
    parts = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        p.error(f"--only: unknown parts {', '.join(unknown)}; known: {', '.join(PARTS)}")
    repeats = 1 if args.quick else args.repeats
    figs: list[Figure] = []
    readings: list[float | None] = [yardstick_ms()]
    for part in parts:
        print(f"measuring: {PARTS[part]} ...", file=sys.stderr, flush=True)
        if part == "main":
            got = main_job(repeats, args.cold)
        elif part == "year":
            got = nominal_year(repeats)
        elif part == "years":
            got = weather_years(args.quick) + weather_years_split(args.quick)
        elif part == "steps":
            got = metaheuristic_steps(3 if args.quick else 10)
        else:
            got = kernel_prep()
        readings.append(yardstick_ms())               # after this part, before the next
        around = readings[-2:]
        for f in got:
            f.yardstick_ms = (None if None in around
                              else statistics.median(r for r in around if r is not None))
        figs += got
    if None in readings:
        print("yardstick: pandapower not installed; figures are not scaled")
    else:
        print(f"yardstick: pandapower runpp on case118zh, ms, before and after each part: "
              f"{', '.join(f'{r:.1f}' for r in readings if r is not None)} (reference "
              f"{REFERENCE_MS:g} ms); each figure is read at the reference speed by the median "
              "of the readings around its part")
    print(table(figs))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"yardstick_ms": readings, "reference_ms": REFERENCE_MS,
                                         "figures": [asdict(f) for f in figs]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
