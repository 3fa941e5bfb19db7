"""The main job's wall time, as a user waits for it, beside the earlier figure.

Runs ``python -m twin.run scenarios/year_118.yaml`` (the year under ``ddpg``, the paper's
evaluation protocol of 100 episodes beside it where two CPUs are free, the tables and the
plots) in a subprocess, into a temporary results folder that is removed afterwards, and
prints for each run: its wall time, the yardstick measured just before and just after it
(:mod:`bench.yardstick`), the wall time read at the reference speed (scaled by
``REFERENCE_MS`` over the mean of the two yardsticks), and the split the run's
``summary.json`` gives (the year's stepping, the protocol's batched hours). Beside them, the
earlier figure: 56-61 s at about the reference speed (issue 17), and the targets: at most
20 s with numba's cache warm, at most 35 s on the very first run.

``--cold`` points ``NUMBA_CACHE_DIR`` at a fresh temporary folder for each run, so every
numba kernel compiles as on a fresh machine; by default the cache is the checkout's own
(run once before timing to warm it). This is a benchmark, not a test: it prints numbers and
never fails on them.

Run from the repository root::

    python bench/mainjob.py                  # one run, numba's cache as it is
    python bench/mainjob.py --cold           # the very first run on a fresh machine
    python bench/mainjob.py --repeats 3 -- --serial     # arguments after -- go to twin.run
    python bench/mainjob.py --keep results/mainjob      # and keep that run's results folder
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from powerflow import CpuWatch, machine  # noqa: E402
from yardstick import REFERENCE_MS, yardstick_ms  # noqa: E402  (the machine's speed)

EARLIER_S = (56.0, 61.0)
"""The main job's wall time before issue 17, at about the reference speed (s)."""
TARGET_WARM_S, TARGET_COLD_S = 20.0, 35.0
"""Issue 17's targets at the reference speed: numba's cache warm, and the very first run."""


def run_once(scenario: str, extra: list[str], cold: bool, keep: Path | None = None,
             checkout: Path = ROOT) -> dict:
    """One main job in a subprocess: its wall time, the CPU time it and its children used, the
    yardsticks around it, its summary's split. ``keep``: the results folder to write and leave
    (default: a temporary one, removed); ``checkout``: the twin to run (its own ``.venv``'s
    Python where it has one)."""
    python = checkout / ".venv" / "bin" / "python"
    python = python if python.exists() else Path(sys.executable)
    with tempfile.TemporaryDirectory(prefix="twin-mainjob-") as tmp:
        env = dict(os.environ)
        if cold:
            env["NUMBA_CACHE_DIR"] = str(Path(tmp) / "numba-cache")
        out = keep if keep is not None else Path(tmp) / "results"
        before = yardstick_ms()
        used = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        done = subprocess.run([str(python), "-m", "twin.run", scenario, "--out", str(out),
                               "--quiet", *extra], cwd=checkout, env=env, capture_output=True,
                              text=True)
        wall = time.perf_counter() - t0
        now = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (now.ru_utime - used.ru_utime) + (now.ru_stime - used.ru_stime)
        after = yardstick_ms()
        if done.returncode != 0:
            raise SystemExit(f"twin.run exited {done.returncode}:\n{done.stderr[-3000:]}")
        summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    yard = None if before is None or after is None else (before + after) / 2
    evaluation = summary.get("evaluation", {})
    return {"wall_s": wall, "cpu_s": cpu, "yardstick_ms": [before, after],
            "scaled_s": None if yard is None else wall * REFERENCE_MS / yard,
            "year_s": summary["times_s"]["wall"],
            "controller_s": summary["times_s"].get("component_controller"),
            "protocol_s": evaluation.get("wall_s"), "score": evaluation.get("score"),
            "output": done.stdout.strip().splitlines()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="scenarios/year_118.yaml")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--cold", action="store_true",
                    help="a fresh NUMBA_CACHE_DIR for each run (the first run on a new machine)")
    ap.add_argument("--keep", type=Path, metavar="DIR",
                    help="write the results into DIR and leave them (one run; default: a "
                         "temporary folder, removed)")
    ap.add_argument("--checkout", type=Path, default=ROOT,
                    help="the twin checkout to run (default this one), e.g. the commit before "
                         "a change, for its figure on the same machine and day")
    ap.add_argument("extra", nargs="*", help="after --: more arguments for twin.run")
    args = ap.parse_args(argv)
    if args.keep is not None and args.repeats != 1:
        ap.error("--keep writes one run's results: use it with --repeats 1")
    print(f"machine: {machine()}")
    watch = CpuWatch()
    runs = []
    for i in range(args.repeats):
        r = run_once(args.scenario, args.extra, args.cold,
                     None if args.keep is None else args.keep.resolve(), args.checkout.resolve())
        runs.append(r)
        y0, y1 = r["yardstick_ms"]
        yard = "no yardstick (pandapower missing)" if y0 is None else \
            f"yardstick {y0:.1f} / {y1:.1f} ms before / after"
        scaled = "" if r["scaled_s"] is None else f", {r['scaled_s']:.1f} s at the reference speed"
        print(f"run {i + 1}: {r['wall_s']:.1f} s wall ({yard}){scaled}; CPU time "
              f"{r['cpu_s']:.1f} s (the job and its second process); the year's stepping "
              f"{r['year_s']:.1f} s (controller {r['controller_s']:.1f} s), the protocol "
              f"{r['protocol_s'] or float('nan'):.1f} s; evaluation SCORE {r['score']}")
    target = TARGET_COLD_S if args.cold else TARGET_WARM_S
    scaled = [r["scaled_s"] for r in runs if r["scaled_s"] is not None]
    figure = statistics.median(scaled) if scaled else statistics.median(r["wall_s"] for r in runs)
    what = "at the reference speed" if scaled else "wall (no yardstick)"
    print(f"main job ({'numba cache cold' if args.cold else 'numba cache as it is'}), median of "
          f"{len(runs)}: {figure:.1f} s {what}; earlier {EARLIER_S[0]:g}-{EARLIER_S[1]:g} s "
          f"(earlier / now: {EARLIER_S[0] / figure:.2f}-{EARLIER_S[1] / figure:.2f}); target "
          f"<= {target:g} s ({'met' if figure <= target else 'missed'})")
    print(watch.text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
