"""Controller speed benchmark: time per step of ip, lqp, hho, gwo beside the paper's Table eval_res.

What it measures, in one process (``time.perf_counter``, medians):

- for each system (ieee33, ieee69, ieee118: the ``year_<n>.yaml`` scenario,
  B = 1, from hour ``--start`` for ``--hours`` hours, 24 by default) and each
  controller, the wall time of the controller stage each hour (observation,
  the controller's ``act``, bounds): the median over the hours, after one
  warm-up hour (numba compilation, first IPOPT call) that is not counted;
- beside it the paper's time per step (Table eval_res, a different machine and
  implementation: HHO 2.4/6.1/12.7 s, GWO 3.4/8.1/15.8 s, IP 2.1/5.5/9.2 s,
  LQP 3.2/9.2/17.0 s) as the ratio paper / twin, and the targets of this
  project on a 2-core machine for ieee118 (lqp <= 20 ms, ip <= 0.3 s, hho and
  gwo with 30 x 50 <= 0.1 s);
- what each step achieved: the mean reward of those hours, the hours with a
  violated constraint class, and the controller's messages (hours it could not
  serve).

Run from the repository root::

    python bench/controllers.py                         # all, about 2 minutes on 2 cores
    python bench/controllers.py --systems 118 --controllers ip,lqp --hours 48

This is a benchmark, not a test: it prints numbers and never fails on them.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from powerflow import CpuWatch, machine  # noqa: E402  (the same machine report and CPU watch)
from yardstick import yardstick_line  # noqa: E402  (the machine's speed, beside every figure)

from twin.build import build  # noqa: E402
from twin.recorder import Recorder  # noqa: E402
from twin.scenario import ScenarioError, load_scenario  # noqa: E402

PAPER_S = {"hho": (2.4, 6.1, 12.7), "gwo": (3.4, 8.1, 15.8), "ip": (2.1, 5.5, 9.2),
           "lqp": (3.2, 9.2, 17.0)}
"""Time per step of Table eval_res, seconds, for 33, 69, 118 buses."""
TARGET_118_S = {"lqp": 0.020, "ip": 0.3, "hho": 0.1, "gwo": 0.1}
SYSTEMS = {"33": 0, "69": 1, "118": 2}


def measure(system: str, controller: str, hours: int, start: int) -> dict:
    sc = load_scenario(ROOT / "scenarios" / f"year_{system}.yaml", hours=hours + 1,
                       start_hour=start)
    tw = build(sc, controller=controller)
    tw.setup()
    rec = Recorder(tw, ["metrics"], hours + 1)
    tw.run(hours + 1, [rec])
    t = rec.timing_table().controller_s.to_numpy()[1:]
    reward = rec.arrays[("metrics", "reward")][1:, 0]
    violated = rec.arrays[("metrics", "n_violated")][1:, 0] > 0
    msgs = [m for _, m in tw.scheduler.event_log if m.startswith("controller:")]
    return {"median_s": statistics.median(t), "max_s": float(np.max(t)),
            "reward": float(np.mean(reward)), "violated_h": int(violated.sum()),
            "messages": len(msgs)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--systems", default="33,69,118")
    ap.add_argument("--controllers", default="nominal,qsens,lqp,ip,hho,gwo")
    ap.add_argument("--hours", type=int, default=24, help="timed hours per run")
    ap.add_argument("--start", type=int, default=4000, help="hour of the year of the first")
    args = ap.parse_args(argv)
    systems = [s.strip() for s in args.systems.split(",")]
    ctrls = [c.strip() for c in args.controllers.split(",")]
    print(f"machine: {machine()}")
    print(yardstick_line("before"))
    print(f"{args.hours} h from hour {args.start} of year_<n>.yaml, B = 1; controller stage "
          "wall time per step, median (max)\n")
    head = (f"{'system':>7} {'controller':>10} {'twin s/step':>12} {'max':>8} "
            f"{'paper s/step':>12} {'paper/twin':>10} {'target':>8} {'mean reward':>11} "
            f"{'violated h':>10} {'messages':>8}")
    print(head)
    watch = CpuWatch()
    for system in systems:
        for c in ctrls:
            try:
                r = measure(system, c, args.hours, args.start)
            except ScenarioError as exc:
                print(f"{system:>7} {c:>10}  skipped: {exc.problems[0]}")
                continue
            paper = PAPER_S.get(c, (None,) * 3)[SYSTEMS[system]]
            ratio = f"{paper / r['median_s']:.0f}x" if paper else "-"
            target = TARGET_118_S.get(c) if system == "118" else None
            print(f"{system:>7} {c:>10} {r['median_s']:>12.4f} {r['max_s']:>8.3f} "
                  f"{paper if paper else '-':>12} {ratio:>10} "
                  f"{(f'{target:g}' if target else '-'):>8} {r['reward']:>11.2f} "
                  f"{r['violated_h']:>10} {r['messages']:>8}", flush=True)
    print(f"\n{watch.text()}")
    print(yardstick_line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
