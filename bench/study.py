"""Benchmark: N weather years through ``python -m twin.study montecarlo``, serial batched against Ray.

    python bench/study.py --years 100 --out /tmp/bench-study [--scenario year_118] [--controller nominal] [--per-year]

Runs the study as a user would (a subprocess each): ``--serial`` (all years one batched twin in
this process), then a local Ray with ``--cpus`` workers (one batched group of years per worker),
and with ``--per-year`` also Ray with one task per year (``--batch 1``), to see whether grouping
years into a batched twin beats one task per run. Prints and writes ``bench.json`` into
``--out``: each variant's wall time (the command's, and the sweep's own from ``study.json``)
and whether the per-year tables agree.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd


def run_variant(name: str, args, extra: list[str]) -> dict:
    out = Path(args.out) / name
    cmd = [sys.executable, "-m", "twin.study", "montecarlo", args.scenario, "--years",
           str(args.years), "--controller", args.controller, "--out", str(out), "--quiet", *extra]
    if args.hours:
        cmd += ["--hours", str(args.hours)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t0
    record = json.loads((out / "study.json").read_text())
    row = {"variant": name, "command": " ".join(cmd[1:]), "wall_s": wall,
           "sweep_wall_s": record["sweep_wall_s"], "groups": record["groups"]}
    print(f"{name:>10}: {wall:8.1f} s (sweep {record['sweep_wall_s']:.1f} s, "
          f"{record['groups']} groups)", flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--years", type=int, default=100)
    ap.add_argument("--hours", type=int, default=None, help="hours per year (default 8760)")
    ap.add_argument("--scenario", default="year_118")
    ap.add_argument("--controller", default="nominal",
                    help="controller (nominal; year_118's own is ddpg)")
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--per-year", action="store_true", help="also Ray with one task per year")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    rows = [run_variant("serial", args, ["--serial"]),
            run_variant("ray", args, ["--cpus", str(args.cpus)])]
    if args.per_year:
        rows.append(run_variant("ray-each", args, ["--cpus", str(args.cpus), "--batch", "1"]))
    tables = [pd.read_csv(Path(args.out) / r["variant"] / "years.csv").drop(
        columns=["run", "attempts"]) for r in rows]
    same = all(t.equals(tables[0]) for t in tables[1:])
    # where they are not, how far apart: the largest difference of each number column
    numeric = [c for c in tables[0].columns if pd.api.types.is_numeric_dtype(tables[0][c])]
    apart = {r["variant"]: {c: float((t[c] - tables[0][c]).abs().max()) for c in numeric
                            if not t[c].equals(tables[0][c])}
             for r, t in zip(rows[1:], tables[1:])}
    print(f"per-year tables identical: {same}; largest differences to serial: {apart}")
    result = {"scenario": args.scenario, "controller": args.controller, "years": args.years, "hours": args.hours or 8760,
              "cpus": args.cpus, "variants": rows, "tables_identical": same,
              "largest_differences_to_serial": apart}
    (Path(args.out) / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
