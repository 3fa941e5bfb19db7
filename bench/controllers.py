"""Controller speed benchmark: time per step of ip, lqp, hho, gwo beside the paper's Table eval_res.

What it measures, in one process (``time.perf_counter``, medians):

- for each system (ieee33, ieee69, ieee118: the ``year_<n>.yaml`` scenario,
  B = 1 or ``--scenarios``, from hour ``--start`` for ``--hours`` hours, 24 by default) and each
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
  serve);
- the yardstick (:mod:`yardstick`), the mean of one just before and one just after
  each run, and the run's
  median read at the reference speed (``at ref`` = median x 12 ms / yardstick);
  the targets are read there; beside them the controller's ``act`` in CPU time, its
  yardstick in CPU time and their quotient (``cpu@ref``), the steadier reading where
  other processes keep the machine busy (:func:`yardstick_cpu_ms`);
- for ``hho`` and ``gwo``, the figure before the hour's screen beside it: measured in
  the same process with ``screen: false`` (every population scored by
  ``HourModel.evaluate``, the path before the screen; the same decisions), as the
  ratio evaluate / screen, and the figures of main before the screen (``BEFORE_REF_S``,
  already at the reference speed, in CPU time) with their ratio to ``cpu@ref``.

Run from the repository root::

    python bench/controllers.py                         # all, about 2 minutes on 2 cores
    python bench/controllers.py --systems 118 --controllers ip,lqp --hours 48
    python bench/controllers.py --controllers hho,gwo      # the metaheuristics, and their peer

This is a benchmark, not a test: it prints numbers and never fails on them.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from powerflow import CpuWatch, machine  # noqa: E402  (the same machine report and CPU watch)
from yardstick import REFERENCE_MS, yardstick_line, yardstick_ms  # noqa: E402  (the machine's speed)

from twin.build import build  # noqa: E402
from twin.recorder import Recorder  # noqa: E402
from twin.scenario import ScenarioError, load_scenario  # noqa: E402

PAPER_S = {"hho": (2.4, 6.1, 12.7), "gwo": (3.4, 8.1, 15.8), "ip": (2.1, 5.5, 9.2),
           "lqp": (3.2, 9.2, 17.0)}
"""Time per step of Table eval_res, seconds, for 33, 69, 118 buses."""
TARGET_118_S = {"lqp": 0.020, "ip": 0.3, "hho": 0.1, "gwo": 0.05}
PEERS = {"hho": {"screen": False}, "gwo": {"screen": False}}
"""The in-process peer of a controller: the same controller on its path before the screen."""
BEFORE_REF_S: dict[tuple[str, str], float] = {
    ("33", "hho"): 0.0878, ("33", "gwo"): 0.0427, ("69", "hho"): 0.1241, ("69", "gwo"): 0.0464,
    ("118", "hho"): 0.1118, ("118", "gwo"): 0.0763}
"""(system, controller): seconds per step of main at 203a295 (before the hour's screen), read
at the reference speed in CPU time (``cpu@ref``): this script run on that code, 24 h from hour
4000, B = 1, on 17 December 2026 (the machine 85 % busy with other work; CPU yardstick
23-46 ms)."""
SYSTEMS = {"33": 0, "69": 1, "118": 2}


def yardstick_cpu_ms(repeats: int = 7) -> float | None:
    """The yardstick's solve (:func:`yardstick.yardstick_ms`) timed in this process's CPU time,
    ms: on a machine other processes keep busy, wall time counts the time the process waits
    for a core and CPU time does not, so a CPU figure over the CPU yardstick reads the
    reference speed more steadily than wall over wall (both single-threaded)."""
    try:
        import pandapower as pp
    except ImportError:
        return None
    from twin.grid import load_case
    from twin.grid.interop import to_pandapower
    ppnet = to_pandapower(load_case("ieee118"))
    times = []
    for _ in range(repeats + 1):
        c0 = time.process_time()
        pp.runpp(ppnet, algorithm="nr", init="flat", tolerance_mva=1e-8, max_iteration=20,
                 calculate_voltage_angles=True, enforce_q_lims=False)
        times.append(time.process_time() - c0)
    return 1e3 * statistics.median(times[1:])


def measure(system: str, controller: str, hours: int, start: int,
            params: dict | None = None, scenarios: int = 1) -> dict:
    sc = load_scenario(ROOT / "scenarios" / f"year_{system}.yaml", hours=hours + 1,
                       start_hour=start)
    tw = build(sc, controller=controller, controller_params=params,
               seeds=tuple(sc.seed + b for b in range(scenarios)))
    tw.setup()
    act, cpu = tw.controller.act, []

    def timed_act(obs):
        c0 = time.process_time()
        out = act(obs)
        cpu.append(time.process_time() - c0)
        return out
    tw.controller.act = timed_act              # type: ignore[method-assign]
    rec = Recorder(tw, ["metrics"], hours + 1)
    tw.run(hours + 1, [rec])
    t = rec.timing_table().controller_s.to_numpy()[1:]
    reward = rec.arrays[("metrics", "reward")][1:]
    violated = (rec.arrays[("metrics", "n_violated")][1:] > 0).any(axis=1)
    msgs = [m for _, m in tw.scheduler.event_log if m.startswith("controller:")]
    return {"median_s": statistics.median(t), "max_s": float(np.max(t)),
            "cpu_s": statistics.median(cpu[1:]),
            "reward": float(np.mean(reward)), "violated_h": int(violated.sum()),
            "messages": len(msgs)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--systems", default="33,69,118")
    ap.add_argument("--controllers", default="nominal,qsens,lqp,ip,hho,gwo")
    ap.add_argument("--hours", type=int, default=24, help="timed hours per run")
    ap.add_argument("--start", type=int, default=4000, help="hour of the year of the first")
    ap.add_argument("--scenarios", type=int, default=1,
                    help="B, the scenarios of each run (seeds seed..seed+B-1); a step serves all")
    ap.add_argument("--no-peer", action="store_true",
                    help="skip the in-process peers (hho and gwo with screen: false)")
    args = ap.parse_args(argv)
    systems = [s.strip() for s in args.systems.split(",")]
    ctrls = [c.strip() for c in args.controllers.split(",")]
    print(f"machine: {machine()}")
    print(yardstick_line("before"))
    print(f"{args.hours} h from hour {args.start} of year_<n>.yaml, B = {args.scenarios}; "
          "controller stage wall time per step, median (max)\n")
    head = (f"{'system':>7} {'controller':>10} {'twin s/step':>12} {'max':>8} "
            f"{'yardstick':>9} {'at ref':>8} {'cpu s':>7} {'cpu ys':>6} {'cpu@ref':>8} "
            f"{'target':>7} {'peer s':>8} {'peer/twin':>9} "
            f"{'before':>8} {'before/now':>10} {'paper s/step':>12} {'paper/twin':>10} "
            f"{'mean reward':>11} {'violated h':>10} {'messages':>8}")
    print(head)
    watch = CpuWatch()
    for system in systems:
        for c in ctrls:
            ys, ys_cpu = yardstick_ms(repeats=7), yardstick_cpu_ms()
            try:
                r = measure(system, c, args.hours, args.start, scenarios=args.scenarios)
                # the machine's speed drifts: the mean of the yardsticks before and after
                ys_after, ys_cpu_after = yardstick_ms(repeats=7), yardstick_cpu_ms()
                ys = (ys + ys_after) / 2 if ys and ys_after else None
                ys_cpu = (ys_cpu + ys_cpu_after) / 2 if ys_cpu and ys_cpu_after else None
                peer = (measure(system, c, args.hours, args.start, PEERS[c], args.scenarios)
                        if c in PEERS and not args.no_peer else None)
            except ScenarioError as exc:
                print(f"{system:>7} {c:>10}  skipped: {exc.problems[0]}")
                continue
            paper = PAPER_S.get(c, (None,) * 3)[SYSTEMS[system]]
            ratio = f"{paper / r['median_s']:.0f}x" if paper else "-"
            target = TARGET_118_S.get(c) if system == "118" else None
            at_ref = r["median_s"] * REFERENCE_MS / ys if ys else None
            cpu_ref = r["cpu_s"] * REFERENCE_MS / ys_cpu if ys_cpu else None
            before = BEFORE_REF_S.get((system, c)) if args.scenarios == 1 else None
            now = cpu_ref or at_ref
            if peer and peer["reward"] != r["reward"]:
                print(f"{system:>7} {c:>10}  WARNING: the peer's mean reward differs "
                      f"({peer['reward']!r} against {r['reward']!r})")
            print(f"{system:>7} {c:>10} {r['median_s']:>12.4f} {r['max_s']:>8.3f} "
                  f"{_fmt(ys, '.1f')} {_fmt(at_ref, '.4f', 8)} {_fmt(r['cpu_s'], '.4f', 7)} "
                  f"{_fmt(ys_cpu, '.1f', 6)} {_fmt(cpu_ref, '.4f', 8)} "
                  f"{(f'{target:g}' if target else '-'):>7} "
                  f"{_fmt(peer and peer['median_s'], '.4f', 8)} "
                  f"{_fmt(peer and peer['median_s'] / r['median_s'], '.2f', 8)}x "
                  f"{_fmt(before, '.4f', 8)} "
                  f"{_fmt(before and now and before / now, '.2f', 9)}x "
                  f"{paper if paper else '-':>12} {ratio:>10} {r['reward']:>11.2f} "
                  f"{r['violated_h']:>10} {r['messages']:>8}", flush=True)
    print(f"\n{watch.text()}")
    print(yardstick_line("after"))
    return 0


def _fmt(x, spec: str, width: int = 9) -> str:
    return f"{x:>{width}{spec}}" if x else f"{'-':>{width}}"


if __name__ == "__main__":
    sys.exit(main())
