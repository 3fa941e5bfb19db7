"""FMU benchmark: what an hour of a component costs as an FMU, against the native component.

What it measures, in one process (``time.perf_counter``, medians over the hours):

- **per-step time** of the battery as a twin component, B = 1: ``set_inputs`` + ``do_step``,
  fed the inputs the native battery saw in ``--hours`` hours of ``battery_33`` (recorded
  first), for the native :class:`twin.components.battery.Battery`, the battery written in C as
  an FMI 2.0 and an FMI 3.0 FMU (``twin.fmu.cbuild``), and the native battery exported by twin
  as a pythonfmu FMU and imported again (the round trip), all stepped in lockstep (each hour
  every component in turn, so that a shared machine's load falls on them alike); the
  **overhead** is the FMU's median minus the native's, against the targets of 5 us (C) and
  50 us (pythonfmu round trip);
- **a year** (8760 h, B = 1, nothing recorded) of ``battery_fmu_33`` (the C battery, FMI 2.0)
  against ``battery_33``: wall time of each and the ratio.

Run from the repository root (needs the ``fmu`` extra and a C compiler)::

    python bench/fmu.py                 # about a minute on 2 cores
    python bench/fmu.py --no-year       # the per-step figures only

This is a benchmark, not a test: it prints numbers and never fails on them. Every figure is
printed beside the yardstick of the same run (``bench/yardstick.py``).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from yardstick import REFERENCE_MS, yardstick_ms  # noqa: E402

from twin.build import build  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

SCENARIOS = ROOT / "scenarios"


def record_inputs(hours: int) -> list[dict]:
    """The battery's inputs of each hour of ``battery_33`` (B = 1)."""
    with build(load_scenario(SCENARIOS / "battery_33.yaml", hours=hours)) as twin:
        twin.setup()
        bat = twin.components["battery"]
        seen: list[dict] = []
        feed = bat.set_inputs

        def keep(values):
            seen.append({k: np.array(v, copy=True) for k, v in values.items()})
            feed(values)
        bat.set_inputs = keep            # type: ignore[method-assign]
        twin.run(hours)
    # one dict per hour: the scheduler may set an hour's inputs in more than one call
    per_hour: list[dict] = []
    for values in seen:
        if not per_hour or set(values) & set(per_hour[-1]):
            per_hour.append({})
        per_hour[-1].update(values)
    return per_hour[:hours]


def step_times(comps: dict, inputs: list[dict]) -> dict[str, list[float]]:
    """Per-step wall times of each component, all stepped in lockstep: hour by hour, each
    component in turn (the order rotated every hour), so that the load of a shared machine
    falls on all of them alike and the medians compare."""
    for comp in comps.values():
        comp.setup([0], [33])
    names = list(comps)
    out: dict[str, list[float]] = {name: [] for name in names}
    for t, values in enumerate(inputs):
        k = t % len(names)
        for name in names[k:] + names[:k]:
            comp = comps[name]
            t0 = time.perf_counter()
            comp.set_inputs(values)
            comp.do_step(float(t), 1.0)
            out[name].append(time.perf_counter() - t0)
    return out


def fmu_battery(path: Path, net, *, mapped: bool = True):
    import yaml

    from twin.fmu.component import FmuComponent
    spec = yaml.safe_load((SCENARIOS / "battery_fmu_33.yaml").read_text())
    params = spec["plant"]["components"]["battery"]["params"]
    if not mapped:                           # an FMU twin exported describes its own ports
        return FmuComponent("battery", net, path=str(path))
    return FmuComponent("battery", net, path=str(path), parameters=params["parameters"],
                        ports=params["ports"], device=params["device"])


def year_wall(path: Path) -> float:
    with build(load_scenario(path)) as twin:
        twin.setup()
        t0 = time.perf_counter()
        twin.run(8760)
        return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=int, default=2000, help="hours of inputs per component")
    ap.add_argument("--no-year", action="store_true", help="leave out the year comparison")
    args = ap.parse_args(argv)
    from twin.fmu.cbuild import build_battery
    from twin.fmu.export import export

    y0 = yardstick_ms()
    print(f"yardstick (pandapower runpp, ieee118): {y0:.1f} ms (reference {REFERENCE_MS:g} ms)"
          if y0 else "yardstick: pandapower not installed")
    work = Path(tempfile.mkdtemp(prefix="twin-bench-fmu-"))
    try:
        fmus = {v: build_battery(v, work) for v in (2, 3)}
        exported = export("battery", SCENARIOS / "battery_33.yaml", work / "battery-py.fmu")
        inputs = record_inputs(args.hours)
        scenario = load_scenario(SCENARIOS / "battery_33.yaml", hours=args.hours)
        with build(scenario) as twin:
            comps = {"native Battery": twin.components["battery"]}
            net = twin.net
        try:
            for v in (2, 3):
                comps[f"C battery, FMI {v}.0"] = fmu_battery(fmus[v], net)
            comps["pythonfmu round trip"] = fmu_battery(exported, net, mapped=False)
            rows = step_times(comps, inputs)
        finally:
            for comp in comps.values():
                comp.close()
        base = statistics.median(rows["native Battery"]) * 1e6
        scale = REFERENCE_MS / y0 if y0 else float("nan")
        print(f"\nper step, B = 1, {len(inputs)} hours (median; overhead = minus native)")
        print(f"{'component':24s} {'us/step':>9s} {'overhead':>9s} {'at ref':>8s} {'target':>7s}")
        for name, times in rows.items():
            med = statistics.median(times) * 1e6
            over = med - base
            target = {"C battery, FMI 2.0": 5, "C battery, FMI 3.0": 5,
                      "pythonfmu round trip": 50}.get(name)
            print(f"{name:24s} {med:9.1f} {over if name != 'native Battery' else 0:9.1f} "
                  f"{over * scale if name != 'native Battery' else 0:8.1f} "
                  f"{'' if target is None else target:>7}")
        if not args.no_year:
            scen = work / "scen"
            (scen / "fmus").mkdir(parents=True)
            shutil.copy(fmus[2], scen / "fmus" / "battery-fmi2.fmu")
            shutil.copy(SCENARIOS / "battery_fmu_33.yaml", scen)
            t_native = year_wall(SCENARIOS / "battery_33.yaml")
            t_fmu = year_wall(scen / "battery_fmu_33.yaml")
            print(f"\na year (8760 h, B = 1): battery_33 {t_native:.2f} s, battery_fmu_33 "
                  f"{t_fmu:.2f} s, ratio {t_fmu / t_native:.3f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    y1 = yardstick_ms()
    if y1:
        print(f"\nyardstick after: {y1:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
