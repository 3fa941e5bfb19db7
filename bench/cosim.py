"""Co-simulation speed benchmark: a year of twin against pandapower's hourly time series.

What it measures, all in one process (``time.perf_counter``, ``statistics.median``,
numba warmed up first by a short run of every system and batch size timed, so
compile time is not counted):

1. **A year per system** (8760 h, the ``year_<n>.yaml`` scenario, ``nominal``
   controller, B = 1, recording the four default tables metrics, buses,
   generators, renewables): the median wall time of N repeats, split into the
   components (load, wind, solar, controller, thermal, metrics), the power flow
   (the ``grid`` component), the recording (the scheduler's observers) and the
   scheduler's own overhead (SimPy, input routing), plus µs per simulated hour.
   The split is the one of the median repeat, so its parts add up to its run time.
2. **100 weather-years of ieee118 batched**: B = 100 scenarios (seeds
   ``seed .. seed + 99``) stepped together for 8760 h, recording only metrics,
   one run, the same split. ``--quick`` runs B = 10 and scales the time by 10:
   a conservative estimate, since a batch gets cheaper per scenario as it grows.
3. **The reference: pandapower's time series.** ``pandapower.runpp`` on the
   same network (:func:`twin.grid.interop.to_pandapower`) at the operating
   points of twin's own year: the first H hours (200, ``--quick`` 50) of a
   B = 1 run of ``year_118``, its bus loads (the load component's outputs) and
   the units' enforced setpoints and commitment (the ``generators`` table).
   Each hour is what a pandapower user's loop does: ``set_operating_point``
   then ``runpp`` (Newton-Raphson, 1e-8 MVA, warm-started from the previous
   hour's result as twin is, reactive limits not enforced as in twin). The mean
   per hour is extrapolated to 8760 h; twin's and pandapower's bus voltages
   over those hours are compared as a check that both solved the same points.
   Beside it, the figure pandapower users report for a year of hourly
   ``runpp`` on a ~110-bus grid (about 20 minutes, quoted in the project's
   issue) is a second reference.
4. **The targets**: a year of ieee118 with ``nominal`` in at most 10 s, 100
   years batched in at most 120 s; each measured figure beside its target and
   beside both pandapower figures, as ratios.

Timed is what a user waits for, short of writing files: building the twin,
``setup`` and ``run`` (the recorder's arrays are allocated in the build
figure; turning them into tables is not timed). The garbage collector stays on,
as in a user's run (a year allocates millions of small arrays; collecting them
is part of its cost); it is run once before each timed run.

Run from the repository root::

    python bench/cosim.py                       # everything, about 2 minutes on 2 cores
    python bench/cosim.py --quick               # 118 only, 1 repeat, B = 10: about 25 s
    python bench/cosim.py --systems 118 --repeats 5 --json results/cosim.json

As ``bench/powerflow.py``, it reports how busy other processes kept the CPUs
while it measured, and warns when they shared them. This is a benchmark, not
a test: it prints numbers and never fails on them.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from powerflow import CpuWatch, machine  # noqa: E402  (the same machine report and CPU watch)
from yardstick import yardstick_line  # noqa: E402  (the machine's speed, beside every figure)

from twin.build import build  # noqa: E402
from twin.components.base import HOURS_PER_YEAR  # noqa: E402
from twin.recorder import Recorder  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

SYSTEMS = ("33", "69", "118")
DEFAULT_TABLES = ("metrics", "buses", "generators", "renewables")
COMPONENTS = ("load", "wind", "solar", "controller", "thermal", "metrics")
POWER_FLOW = "grid"
WARMUP_H = 24

TARGET_YEAR_118_S = 10.0        # a year of ieee118, nominal controller, B = 1
TARGET_BATCH_100_S = 120.0      # 100 weather-years of ieee118 batched
BATCH_FULL = 100
BATCH_QUICK = 10
PP_HOURS, PP_HOURS_QUICK = 200, 50
PP_TOL_MVA = 1e-8               # as twin's power_flow.tol_mva
PP_MAX_ITER = 20
# pandapower users' figure for a year of hourly runpp on a ~110-bus grid, as quoted in the
# project's issue ("about 20 minutes"); not measured here
PP_REPORTED_YEAR_S = 20 * 60.0


def scenario_path(tag: str) -> Path:
    return ROOT / "scenarios" / f"year_{tag}.yaml"


# -- twin runs -------------------------------------------------------------------------------


@dataclass
class RunTimes:
    """One timed run: wall time and its split (seconds)."""

    wall_s: float
    build_s: float
    components_s: float
    power_flow_s: float
    recording_s: float
    scheduler_s: float
    per_component_s: dict = field(default_factory=dict)


def run_twin(tag: str, hours: int, scenarios: int, tables, observers=()) -> tuple[RunTimes, object, Recorder]:
    """Build, set up and run ``year_<tag>`` for ``hours`` with B = ``scenarios``; time each part."""
    sc = load_scenario(scenario_path(tag), hours=hours, scenarios=scenarios)
    gc.collect()
    t0 = time.perf_counter()
    tw = build(sc)
    tw.setup()
    rec = Recorder(tw, tables, sc.hours)
    t1 = time.perf_counter()
    tw.run(sc.hours, [rec, *observers])
    t2 = time.perf_counter()
    st = tw.scheduler.times
    per = {name: float(st.per_component.get(name, 0.0)) for name in (*COMPONENTS, POWER_FLOW)}
    times = RunTimes(wall_s=t2 - t0, build_s=t1 - t0,
                     components_s=sum(per[n] for n in COMPONENTS),
                     power_flow_s=per[POWER_FLOW], recording_s=float(st.observers),
                     scheduler_s=float(st.scheduler), per_component_s=per)
    return times, tw, rec


def warm_up(tags, batch: int) -> float:
    """A short run of every system at B = 1 (and ieee118 at B = ``batch``): numba compiles here."""
    t0 = time.perf_counter()
    for tag in tags:
        run_twin(tag, WARMUP_H, 1, DEFAULT_TABLES)
    run_twin("118", WARMUP_H, batch, ["metrics"])
    run_twin("118", WARMUP_H, 1, ["metrics", "generators", "buses"])
    return time.perf_counter() - t0


def median_run(runs: list[RunTimes]) -> RunTimes:
    """The repeat with the median wall time (the lower middle one for an even count)."""
    ordered = sorted(runs, key=lambda r: r.wall_s)
    return ordered[(len(ordered) - 1) // 2]


# -- pandapower reference ----------------------------------------------------------------------


class LoadProbe:
    """Observer keeping scenario 0's bus loads of every hour (the load component's outputs)."""

    def __init__(self, hours: int, n_bus: int) -> None:
        self.p_mw = np.zeros((hours, n_bus))
        self.q_mvar = np.zeros((hours, n_bus))

    def __call__(self, t_h: float, outputs: dict) -> None:
        k = int(round(t_h))
        self.p_mw[k] = outputs["load"]["p_load_mw"][0]
        self.q_mvar[k] = outputs["load"]["q_load_mvar"][0]


@dataclass
class PandapowerResult:
    hours: int
    total_s: float
    mean_ms: float
    median_ms: float
    year_s: float
    converged: int
    max_dvm_pu: float | None
    note: str = ""


def bench_pandapower(hours: int) -> PandapowerResult:
    """pandapower ``runpp`` over the first ``hours`` of twin's ieee118 year (see the module doc)."""
    import pandapower as pp

    from twin.grid.interop import generator_elements, set_operating_point, to_pandapower

    sc = load_scenario(scenario_path("118"), hours=hours, scenarios=1)
    tw = build(sc)
    net = tw.net
    probe = LoadProbe(hours, net.n_bus)
    tw.setup()
    rec = Recorder(tw, ["metrics", "generators", "buses"], hours)
    tw.run(hours, [rec, probe])
    gen_p = rec.arrays[("generators", "p_mw")][:, 0]          # enforced (0 when off)
    gen_vm = rec.arrays[("generators", "vm_set_pu")][:, 0]
    gen_on = rec.arrays[("generators", "in_service")][:, 0].astype(bool)
    twin_vm = rec.arrays[("buses", "vm_pu")][:, 0]
    twin_ok = rec.arrays[("metrics", "converged")][:, 0].astype(bool)

    ppnet = to_pandapower(net, p_load_mw=probe.p_mw[0], q_load_mvar=probe.q_mvar[0],
                          gen_p_mw=gen_p[0], gen_vm_pu=gen_vm[0])
    elements = generator_elements(net)
    gen_rows = np.array([i for t, i in elements if t == "gen"], dtype=int)
    sgen_rows = np.array([i for t, i in elements if t == "sgen"], dtype=int)
    pv = np.array([t == "gen" for t, _ in elements], dtype=bool)

    def solve_hour(k: int, init: str) -> bool:
        set_operating_point(ppnet, net, p_load_mw=probe.p_mw[k], q_load_mvar=probe.q_mvar[k],
                            gen_p_mw=gen_p[k], gen_vm_pu=gen_vm[k])
        ppnet.gen.loc[gen_rows, "in_service"] = gen_on[k, pv]
        ppnet.sgen.loc[sgen_rows, "in_service"] = gen_on[k, ~pv]
        try:
            pp.runpp(ppnet, algorithm="nr", init=init, tolerance_mva=PP_TOL_MVA,
                     max_iteration=PP_MAX_ITER, calculate_voltage_angles=True,
                     enforce_q_lims=False)
            return True
        except pp.LoadflowNotConverged:
            return False

    solve_hour(0, "flat")       # warm-up: pandapower's own numba code compiles here
    solve_hour(0, "flat")       # the hour before hour 0's timed solve: a result to start from
    per_hour, converged, dvm = [], 0, []
    t_all = time.perf_counter()
    for k in range(hours):
        t = time.perf_counter()
        ok = solve_hour(k, "results" if ppnet.converged else "flat")
        per_hour.append(time.perf_counter() - t)
        converged += ok
        if ok and twin_ok[k]:
            vm = ppnet.res_bus.vm_pu.sort_index().to_numpy()
            dvm.append(float(np.max(np.abs(vm - twin_vm[k]))))
    total = time.perf_counter() - t_all
    mean = total / hours
    return PandapowerResult(hours=hours, total_s=total, mean_ms=mean * 1e3,
                            median_ms=statistics.median(per_hour) * 1e3,
                            year_s=mean * HOURS_PER_YEAR, converged=converged,
                            max_dvm_pu=max(dvm) if dvm else None)


# -- report ------------------------------------------------------------------------------------


def ratio(a: float, b: float) -> str:
    r = a / b
    return f"×{r:,.0f}" if r >= 100 else (f"×{r:.1f}" if r >= 10 else f"×{r:.2f}")


def seconds(s: float) -> str:
    return f"{s:,.0f} s" if s >= 100 else (f"{s:.1f} s" if s >= 10 else f"{s:.2f} s")


SPLIT_HEAD = (f"{'wall s':>8} {'build':>6} {'components':>10} {'power flow':>10} "
              f"{'recording':>9} {'scheduler':>9}")


def split_cells(r: RunTimes, scale: float = 1.0) -> str:
    return (f"{r.wall_s * scale:>8.2f} {r.build_s * scale:>6.2f} {r.components_s * scale:>10.2f} "
            f"{r.power_flow_s * scale:>10.2f} {r.recording_s * scale:>9.2f} "
            f"{r.scheduler_s * scale:>9.2f}")


def print_years(results: dict[str, tuple[RunTimes, list[float], int]], repeats: int) -> None:
    print(f"\n== 1. a year ({HOURS_PER_YEAR} h), nominal controller, B = 1, tables "
          f"{', '.join(DEFAULT_TABLES)}; median of {repeats} repeat{'s' * (repeats > 1)}")
    head = f"{'system':<9} {'buses':>5} {SPLIT_HEAD} {'µs/h':>7}  all repeats (s)"
    print(head)
    print("-" * len(head))
    for tag, (r, walls, n_bus) in results.items():
        print(f"{'ieee' + tag:<9} {n_bus:>5} {split_cells(r)} "
              f"{r.wall_s / HOURS_PER_YEAR * 1e6:>7.0f}  "
              + ", ".join(f"{w:.2f}" for w in walls))
    print("  components = load + wind + solar + controller + thermal + metrics; power flow = "
          "grid; recording = observers; scheduler = SimPy and input routing")
    for tag, (r, _, _) in results.items():
        print(f"  ieee{tag} components (s): " + ", ".join(
            f"{n} {r.per_component_s[n]:.2f}" for n in COMPONENTS))


def print_batch(r: RunTimes, batch: int, seed: int, scale: float) -> None:
    print(f"\n== 2. {BATCH_FULL} weather-years of ieee118 batched: B = {batch}, seeds "
          f"{seed}..{seed + batch - 1}, table metrics, one run")
    head = f"{'figure':<26} {SPLIT_HEAD} {'µs/scenario-h':>13}"
    print(head)
    print("-" * len(head))
    per = r.wall_s / (batch * HOURS_PER_YEAR) * 1e6
    print(f"{f'B = {batch} (measured)':<26} {split_cells(r)} {per:>13.1f}")
    if scale != 1.0:
        print(f"{f'{BATCH_FULL} years (B={batch} ×{scale:g})':<26} {split_cells(r, scale)} "
              f"{per:>13.1f}")
        print(f"  --quick: B = {batch} measured and scaled ×{scale:g} to {BATCH_FULL} years, "
              f"an estimate (a larger batch is cheaper per scenario)")


def print_pandapower(pp_res: PandapowerResult) -> None:
    print(f"\n== 3. reference: pandapower runpp on ieee118 over the first {pp_res.hours} h of "
          "twin's year (its loads, setpoints, commitment)")
    print(f"  per hour (set_operating_point + runpp, NR, warm start from the previous hour, "
          f"{PP_TOL_MVA:g} MVA): mean {pp_res.mean_ms:.2f} ms, median {pp_res.median_ms:.2f} ms")
    dvm = "n/a" if pp_res.max_dvm_pu is None else f"{pp_res.max_dvm_pu:.1e} p.u."
    print(f"  converged {pp_res.converged}/{pp_res.hours}; largest |Vm(pandapower) - Vm(twin)| "
          f"over the hours both solved: {dvm}")
    print(f"  a year, extrapolated from the mean ({pp_res.hours} h -> {HOURS_PER_YEAR} h): "
          f"{seconds(pp_res.year_s)}")
    print(f"  a year as pandapower users report it (hourly runpp, ~110-bus grid, the project's "
          f"issue): about {seconds(PP_REPORTED_YEAR_S)} (20 min), not measured here")


def print_targets(year_118: RunTimes | None, batch_s: float, batch_label: str,
                  pp_res: PandapowerResult) -> list[dict]:
    rows = []
    if year_118 is not None:
        rows.append(("a year of ieee118, nominal, B = 1", year_118.wall_s, TARGET_YEAR_118_S, 1))
    rows.append((f"{BATCH_FULL} years of ieee118 batched{batch_label}", batch_s,
                 TARGET_BATCH_100_S, BATCH_FULL))
    print("\n== 4. targets and references (ratio = pandapower time / twin time)")
    head = (f"{'figure':<44} {'twin':>8} {'target':>9} {'twin/target':>11}  "
            f"{'pandapower measured, extrap.':>28} {'ratio':>6}  {'pandapower reported':>19} "
            f"{'ratio':>6}")
    print(head)
    print("-" * len(head))
    out = []
    for what, twin_s, target, years in rows:
        pp_meas = pp_res.year_s * years
        pp_rep = PP_REPORTED_YEAR_S * years
        verdict = "met" if twin_s <= target else "MISSED"
        print(f"{what:<44} {seconds(twin_s):>8} {'≤ ' + seconds(target):>9} "
              f"{ratio(twin_s, target):>7} {verdict:<6} {seconds(pp_meas):>25} "
              f"{ratio(pp_meas, twin_s):>6}  {seconds(pp_rep):>19} {ratio(pp_rep, twin_s):>6}")
        out.append(dict(figure=what, twin_s=twin_s, target_s=target, met=twin_s <= target,
                        pandapower_measured_extrapolated_s=pp_meas,
                        speedup_vs_measured=pp_meas / twin_s,
                        pandapower_reported_s=pp_rep, speedup_vs_reported=pp_rep / twin_s))
    print(f"  ({BATCH_FULL} years of pandapower = {BATCH_FULL} × its year: runpp solves one "
          "point at a time)")
    if batch_label:
        print(f"  (the batched figure is{batch_label}, an upper estimate: a full run measures "
              f"B = {BATCH_FULL}, cheaper per scenario)")
    return out


def versions() -> str:
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for pkg in ("twin", "numpy", "numba", "simpy", "pandapower"):
        try:
            out.append(f"{pkg} {version(pkg)}")
        except PackageNotFoundError:
            out.append(f"{pkg} n/a")
    return ", ".join(out)


# -- main --------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="1 repeat, ieee118 only, B = 10 scaled, 50 pandapower hours (< 1 min)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="repeats of each year (default 3, quick 1)")
    ap.add_argument("--systems", default=None,
                    help="comma-separated bus counts out of 33, 69, 118 for part 1 "
                         "(default all, quick 118)")
    ap.add_argument("--json", metavar="PATH", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    tags = [s.strip() for s in (args.systems or ("118" if args.quick else ",".join(SYSTEMS)))
            .split(",") if s.strip()]
    bad = [t for t in tags if t not in SYSTEMS]
    if bad:
        ap.error(f"unknown system(s) {', '.join(bad)}; choose from {', '.join(SYSTEMS)}")
    repeats = max(1, args.repeats or (1 if args.quick else 3))
    batch = BATCH_QUICK if args.quick else BATCH_FULL
    pp_hours = PP_HOURS_QUICK if args.quick else PP_HOURS
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)

    t_start = time.perf_counter()
    print("twin co-simulation benchmark" + (" (quick)" if args.quick else ""))
    print(f"machine: {machine()}")
    print(yardstick_line("before"))
    print(f"versions: {versions()}")
    t_warm = warm_up(tags, batch)
    print(f"numba warmed up first ({WARMUP_H} h runs of every system, and of ieee118 at "
          f"B = {batch}, in {t_warm:.1f} s): compile time is not counted")
    print("wall = build + setup + run (recorder arrays allocated, no files written), "
          "garbage collector on as in a user's run")
    watch_all = CpuWatch()

    watch = CpuWatch()
    years: dict[str, tuple[RunTimes, list[float], int]] = {}
    for tag in tags:
        runs = []
        for _ in range(repeats):
            r, tw, _ = run_twin(tag, HOURS_PER_YEAR, 1, DEFAULT_TABLES)
            runs.append(r)
        years[tag] = (median_run(runs), [r.wall_s for r in runs], tw.net.n_bus)
    print_years(years, repeats)
    print(f"  while measuring: {watch.text()}")

    watch = CpuWatch()
    batch_run, tw, _ = run_twin("118", HOURS_PER_YEAR, batch, ["metrics"])
    seed = tw.seeds[0]
    scale = BATCH_FULL / batch
    print_batch(batch_run, batch, seed, scale)
    print(f"  while measuring: {watch.text()}")

    watch = CpuWatch()
    pp_res = bench_pandapower(pp_hours)
    print_pandapower(pp_res)
    print(f"  while measuring: {watch.text()}")

    year_118 = years["118"][0] if "118" in years else None
    label = f" (B={batch} ×{scale:g})" if scale != 1.0 else ""
    targets = print_targets(year_118, batch_run.wall_s * scale, label, pp_res)
    total = time.perf_counter() - t_start
    print(f"\ntotal wall time {total:.1f} s; {watch_all.text()}")
    print(yardstick_line("after"))

    if args.json:
        data = {"quick": args.quick, "repeats": repeats, "machine": machine(),
                "versions": versions(), "warmup_s": t_warm,
                "years": {f"ieee{t}": {**asdict(r), "repeats_wall_s": walls,
                                       "us_per_hour": r.wall_s / HOURS_PER_YEAR * 1e6}
                          for t, (r, walls, _) in years.items()},
                "batch": {"B": batch, "seeds": [seed, seed + batch - 1], "scale": scale,
                          "measured": asdict(batch_run),
                          "years_100_s": batch_run.wall_s * scale,
                          "us_per_scenario_hour":
                              batch_run.wall_s / (batch * HOURS_PER_YEAR) * 1e6},
                "pandapower": {**asdict(pp_res), "reported_year_s": PP_REPORTED_YEAR_S},
                "targets": targets, "total_s": total}
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        print(f"figures written to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
