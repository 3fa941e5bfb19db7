"""Power-flow speed benchmark: twin against pandapower, lightsim2grid and power-grid-model.

What it measures, per test system (33, 69, 118 buses), all in one process, as
median wall time per operating point (``time.perf_counter``, ``statistics.median``,
garbage collector off while timing, every engine warmed up first):

* twin ``solve``: one operating point solved many times, and a loop of single
  solves over varying points (median of the individual solves);
* twin ``solve_batch`` for B = 1, 64, 1024, 8760 points in one call
  (total / B, median over a few repeats);
* pandapower ``runpp`` (Newton-Raphson, flat start), single solves;
* lightsim2grid (``LSGrid.ac_pf``, Newton with KLU where available): single
  solve; its batch computers ``TimeSeriesCPP`` (steps chained: each step starts
  from the previous solution, one thread -- the "time-series" figure) and
  ``InjectionSweepCPP`` (every step from the same flat start, all cores);
* power-grid-model, input arrays built directly from the twin network (node,
  generic_branch, sym_load, source, sym_gen), Newton-Raphson, single
  ``calculate_power_flow`` and batches through ``update_data`` (sequential and
  on all cores). power-grid-model has no voltage-controlled (PV) generator, so
  twin's voltage-controlling units are modelled there as PQ ``sym_gen`` whose
  reactive power is the one twin solved for: the same operating point, but an
  easier problem (no PV buses).

The operating points are random but seeded: every load bus scaled by a factor
drawn in [0.3, 1.3] (q with p), generator p drawn in [p_min, p_max] and voltage
setpoints a common level in [0.99, 1.01] plus +-0.002 per unit (clipped to the
unit's limits). Point 0 is the single-solve point and the first row of every
batch; the last two columns of a table check that the engines agree with twin's
single solve at that point (relative difference of the total active losses,
largest bus-voltage difference).

Timed is the call a user makes, input conversion included (``solve_batch``'s
argument handling, lightsim2grid's ``modify_*``, building power-grid-model's
update arrays); network construction is not. Outputs: twin and lightsim2grid
return voltages (losses derived on demand), pandapower fills its result
tables, power-grid-model is asked for node results only.

The modified test systems ``ieee33/69/118`` (with their voltage-controlling
units) are used where ``load_case`` knows them, else the plain MATPOWER cases
``case33bw/case69/case118zh`` (no generators).

Run from the repository root::

    python bench/powerflow.py                 # all systems, a few minutes at most
    python bench/powerflow.py --quick         # fewer repeats, under ~60 s
    python bench/powerflow.py --systems 118 --repeat 9

``--repeat N`` sets the repeats of each batch and pandapower measurement
(single solves are repeated 300 N times). For each system the script also
reports how busy other processes kept the CPUs while it measured, and warns
when they shared them: on a small machine that inflates the timings, the
threaded ones most. This is a benchmark, not a test: it prints numbers and
never fails on them.
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import statistics
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from twin.grid import load_case, solve, solve_batch  # noqa: E402
from yardstick import yardstick_line  # noqa: E402  (the machine's speed, beside every figure)

BATCH_SIZES = (1, 64, 1024, 8760)
TOL_MVA = 1e-8       # twin's and pandapower's mismatch tolerance (MVA)
PGM_TOL_PU = 1e-8    # power-grid-model's tolerance is on the voltage (p.u.)
MAX_ITER = 20
SEED = 20240601

SYSTEMS = {"33": ("ieee33", "case33bw"), "69": ("ieee69", "case69"),
           "118": ("ieee118", "case118zh")}

# reference figures for the 118-bus system, measured earlier on this machine (ms per point)
TARGETS_118 = {"twin single": 0.15, "twin batch B=8760": 0.015}
REFERENCE_118 = {"pandapower runpp": "13.5 ms", "lightsim2grid single": "0.054 ms",
                 "lightsim2grid time-series batch": "0.042 ms/point",
                 "power-grid-model batch": "0.03-0.06 ms/point"}


# -- helpers ---------------------------------------------------------------------------


def timed(fn, repeats: int) -> list[float]:
    """Wall times (s) of ``repeats`` calls of ``fn``, the garbage collector off."""
    out = []
    enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    finally:
        if enabled:
            gc.enable()
    return out


def timed_with_setup(setup, fn, repeats: int) -> list[float]:
    """As :func:`timed`, with an untimed ``setup()`` whose result is passed to ``fn``."""
    out = []
    for _ in range(repeats):
        arg = setup()
        gc.disable()
        try:
            t0 = time.perf_counter()
            fn(arg)
            out.append(time.perf_counter() - t0)
        finally:
            gc.enable()
    return out


def median_ms(times: list[float], per: int = 1) -> float:
    return statistics.median(times) / per * 1e3


def loss_from_v(net, v: np.ndarray) -> np.ndarray:
    """Total active branch losses (MW) from complex bus voltages (..., n_bus), twin's branch model."""
    yff, yft, ytf, ytt = net.branch_admittance
    vf = v[..., net.f_bus]
    vt = v[..., net.t_bus]
    sf = vf * np.conj(yff * vf + yft * vt)
    st = vt * np.conj(ytf * vf + ytt * vt)
    return (sf + st).real.sum(axis=-1) * net.base_mva


@dataclass
class Row:
    engine: str
    ms: float | None          # per-point median, ms; None: not available
    ref: str | None = None    # key of the twin row this is compared with
    converged: str = ""
    loss_mw: float | None = None
    vm: np.ndarray | None = None
    note: str = ""


@dataclass
class Points:
    p: np.ndarray    # (B, n)
    q: np.ndarray
    gp: np.ndarray   # (B, g)
    gv: np.ndarray

    def row(self, b: int) -> dict:
        return dict(p_load_mw=self.p[b], q_load_mvar=self.q[b], gen_p_mw=self.gp[b],
                    gen_vm_pu=self.gv[b])

    def head(self, b: int) -> dict:
        return dict(p_load_mw=self.p[:b], q_load_mvar=self.q[:b], gen_p_mw=self.gp[:b],
                    gen_vm_pu=self.gv[:b])


def make_points(net, count: int, seed: int) -> Points:
    rng = np.random.default_rng(seed)
    scale = rng.uniform(0.3, 1.3, size=(count, net.n_bus))
    g = net.gens
    gp = rng.uniform(g.p_min_mw, g.p_max_mw, size=(count, net.n_gen))
    # one feeder-wide voltage level per point, each unit a little off it: independent
    # setpoints over the whole band make neighbouring PV buses on a weak radial feeder
    # fight each other (ieee69 then has points that no engine solves)
    common = rng.uniform(0.99, 1.01, size=(count, 1))
    gv = np.clip(common + rng.uniform(-0.002, 0.002, size=(count, net.n_gen)),
                 g.vm_min_pu, g.vm_max_pu)
    return Points(p=np.ascontiguousarray(net.p_load_mw * scale),
                  q=np.ascontiguousarray(net.q_load_mvar * scale),
                  gp=np.ascontiguousarray(gp), gv=np.ascontiguousarray(gv))


def load_system(tag: str):
    """The modified test system where load_case knows it, else the plain MATPOWER case."""
    system, case = SYSTEMS[tag]
    try:
        return load_case(system), ""
    except Exception as exc:  # noqa: BLE001 - any failure: fall back to the plain case
        why = f"{type(exc).__name__}: {exc}"
        return load_case(case, base_mva=100), f"{system} not loadable ({why[:100]}); using {case}"


def reason(exc: BaseException) -> str:
    return f"n/a ({type(exc).__name__}: {str(exc).splitlines()[0][:90] if str(exc) else ''})"


# -- the engines ---------------------------------------------------------------------------


def bench_twin(net, pts: Points, cfg) -> tuple[list[Row], dict]:
    rows: list[Row] = []
    # warm-up: compile (or load from the cache) the single and the batched kernels
    solve(net, **pts.row(0))
    solve_batch(net, **pts.head(8))
    solve_batch(net, **pts.head(1))

    res0 = solve(net, **pts.row(0))
    ref = dict(loss=float(res0.p_loss_mw), vm=np.asarray(res0.vm_pu), v=res0.v[0],
               gen_q=np.asarray(res0.gen_q_mvar))
    t = timed(lambda: solve(net, **pts.row(0)), cfg.single)
    ms_single = median_ms(t)
    rows.append(Row("twin solve (one point, repeated)", ms_single, "single",
                    "yes" if res0.converged else "NO", ref["loss"], ref["vm"]))

    n_vary = min(cfg.single, len(pts.p))
    vary, conv = [], 0
    gc.disable()
    try:
        for b in range(n_vary):
            kw = pts.row(b)
            t0 = time.perf_counter()
            r = solve(net, **kw)
            vary.append(time.perf_counter() - t0)
            conv += bool(r.converged)
    finally:
        gc.enable()
    rows.append(Row(f"twin solve (loop over {n_vary} points)", median_ms(vary), "single",
                    f"{conv}/{n_vary}"))

    ref["batch"] = {}
    for B in BATCH_SIZES:
        kw = pts.head(B)
        rb = solve_batch(net, **kw)
        t = timed(lambda: solve_batch(net, **kw), cfg.batch_repeats(B))
        ms = median_ms(t, B)
        ref["batch"][B] = ms
        rows.append(Row(f"twin solve_batch B={B}", ms, f"batch{B}",
                        f"{int(rb.converged.sum())}/{B}", float(rb.p_loss_mw[0]),
                        np.asarray(rb.vm_pu[0])))
        if B == max(BATCH_SIZES):
            ref["gen_q_batch"] = np.asarray(rb.gen_q_mvar)
            ref["converged_batch"] = np.asarray(rb.converged)
    ref["single"] = ms_single
    ref["vary"] = median_ms(vary)
    return rows, ref


def build_pandapower(net, pts: Points):
    from twin.grid.interop import to_pandapower

    return to_pandapower(net, **pts.row(0))


def bench_pandapower(net, pts: Points, cfg) -> list[Row]:
    try:
        import pandapower as pp

        ppnet = build_pandapower(net, pts)

        def run():
            pp.runpp(ppnet, algorithm="nr", init="flat", tolerance_mva=TOL_MVA,
                     max_iteration=MAX_ITER, calculate_voltage_angles=True,
                     enforce_q_lims=False)

        run()  # warm-up (pandapower's own numba code)
        t = timed(run, cfg.pp_repeats)
        loss = float(ppnet.res_line.pl_mw.sum())
        vm = ppnet.res_bus.vm_pu.sort_index().to_numpy()
        return [Row("pandapower runpp (NR, flat start)", median_ms(t), "single",
                    "yes" if ppnet.converged else "NO", loss, vm,
                    f"{cfg.pp_repeats} repeats")]
    except Exception as exc:  # noqa: BLE001
        return [Row("pandapower runpp (NR, flat start)", None, note=reason(exc))]


def _lightsim_grid(net, pts: Points):
    from lightsim2grid.network import init_from_pandapower
    from lightsim2grid.algorithm import AlgorithmType

    ppnet = build_pandapower(net, pts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = init_from_pandapower(ppnet)
    algo = AlgorithmType.NR_KLU if AlgorithmType.NR_KLU in model.available_default_algorithms() \
        else AlgorithmType.NR_SparseLU
    model.change_algorithm(algo)
    return model, algo


def _flat_start(net, pts: Points, b: int = 0) -> np.ndarray:
    v0 = np.ones(net.n_bus, dtype=complex)
    pv = net.gens.voltage_control
    v0[net.gens.bus[pv]] = pts.gv[b][pv]
    v0[net.slack] = net.slack_vm_pu
    return v0


def bench_lightsim(net, pts: Points, ref: dict, cfg) -> list[Row]:
    rows: list[Row] = []
    try:
        model, algo = _lightsim_grid(net, pts)
    except Exception as exc:  # noqa: BLE001
        return [Row("lightsim2grid", None, note=reason(exc))]
    tol = TOL_MVA / net.base_mva  # lightsim2grid's tolerance is a p.u. mismatch
    algo_name = algo.name
    v0 = _flat_start(net, pts)

    # single solve
    try:
        v = model.ac_pf(v0.copy(), MAX_ITER, tol)
        ok = len(v) > 0
        p1 = np.asarray(model.get_line_res1()[0])
        p2 = np.asarray(model.get_line_res2()[0])
        loss = float(np.nansum(p1 + p2)) if ok else None
        t = timed(lambda: model.ac_pf(v0.copy(), MAX_ITER, tol), cfg.single)
        rows.append(Row(f"lightsim2grid ac_pf ({algo_name})", median_ms(t), "single",
                        "yes" if ok else "NO", loss, np.abs(v) if ok else None))
    except Exception as exc:  # noqa: BLE001
        rows.append(Row("lightsim2grid ac_pf", None, note=reason(exc)))

    # batch: map twin's per-bus / per-unit arrays to lightsim2grid's element order
    try:
        from lightsim2grid.timeSerie import TimeSeriesCPP
        from lightsim2grid.injectionSweep import InjectionSweepCPP
    except Exception as exc:  # noqa: BLE001
        rows.append(Row("lightsim2grid batch", None, note=reason(exc)))
        return rows
    try:
        load_bus = np.array([ld.bus_id for ld in model.get_loads()], dtype=int)
        ls_gens = list(model.get_generators())
        ls_sgens = list(model.get_static_generators())
        pv_idx = np.flatnonzero(net.gens.voltage_control)
        pq_idx = np.flatnonzero(~net.gens.voltage_control)
        gen_bus = np.array([g.bus_id for g in ls_gens if not g.is_slack], dtype=int)
        slack_pos = [k for k, g in enumerate(ls_gens) if g.is_slack]
        if (len(gen_bus) != len(pv_idx) or np.any(gen_bus != net.gens.bus[pv_idx])
                or len(ls_sgens) != len(pq_idx) or len(slack_pos) != 1
                or slack_pos[0] != len(ls_gens) - 1
                or np.any(np.bincount(load_bus, minlength=net.n_bus) > 1)):
            raise RuntimeError("lightsim2grid element order differs from twin's; cannot map")
        slack_p = ls_gens[-1].target_p_mw
    except Exception as exc:  # noqa: BLE001
        rows.append(Row("lightsim2grid batch", None, note=reason(exc)))
        return rows

    def arrays(B):
        gp = np.empty((B, len(ls_gens)))
        gp[:, :-1] = pts.gp[:B, pv_idx]
        gp[:, -1] = slack_p
        gv = np.empty((B, len(ls_gens)))
        gv[:, :-1] = pts.gv[:B, pv_idx]
        gv[:, -1] = net.slack_vm_pu
        return (np.ascontiguousarray(gp), np.ascontiguousarray(pts.gp[:B, pq_idx]),
                np.ascontiguousarray(pts.p[:B, load_bus]),
                np.ascontiguousarray(pts.q[:B, load_bus]), np.ascontiguousarray(gv))

    for cls, label, threads in ((TimeSeriesCPP, "lightsim2grid TimeSeriesCPP (chained, 1 thread)",
                                 None),
                                (InjectionSweepCPP, f"lightsim2grid InjectionSweepCPP "
                                 f"(flat, {os.cpu_count()} threads)", os.cpu_count())):
        for B in BATCH_SIZES:
            name = f"{label} B={B}"
            try:
                gp, sgp, lp, lq, gv = arrays(B)

                def setup():
                    comp = cls(model)
                    comp.change_algorithm(algo)
                    if threads is not None:
                        comp.nb_thread = threads
                    return comp

                def run(comp):
                    comp.modify_gen_p(gp)
                    if sgp.shape[1]:
                        comp.modify_sgen_p(sgp)
                    comp.modify_load_p(lp)
                    comp.modify_load_q(lq)
                    if len(pv_idx):
                        comp.modify_gen_v(gv)
                    comp.compute(v0, MAX_ITER, tol)

                comp = setup()
                run(comp)  # warm-up and results
                nconv = int(comp.nb_converged())
                vs = np.asarray(comp.get_voltages())
                loss = float(loss_from_v(net, vs[0])) if nconv else None
                vm = np.abs(vs[0]) if nconv else None
                t = timed_with_setup(setup, run, cfg.batch_repeats(B))
                note = ""
                if nconv < B and cls is TimeSeriesCPP:
                    note = "stops at the first diverged step: time is not per solved point"
                rows.append(Row(name, median_ms(t, B), f"batch{B}", f"{nconv}/{B}", loss, vm,
                                note))
            except Exception as exc:  # noqa: BLE001
                rows.append(Row(name, None, note=reason(exc)))
    return rows


def _pgm_input(net, pts: Points, gen_q: np.ndarray):
    from power_grid_model import ComponentType as CT, DatasetType, initialize_array

    n, m = net.n_bus, net.n_branch
    node = initialize_array(DatasetType.input, CT.node, n)
    node["id"] = np.arange(n)
    node["u_rated"] = net.base_kv * 1e3
    br = initialize_array(DatasetType.input, CT.generic_branch, m)
    br["id"] = n + np.arange(m)
    br["from_node"] = net.f_bus
    br["to_node"] = net.t_bus
    on = net.in_service.astype(np.int8)
    br["from_status"] = on
    br["to_status"] = on
    # p.u. on the from-bus voltage, as MATPOWER (all branches of these cases are lines)
    z_base = net.base_kv[net.f_bus] ** 2 / net.base_mva
    br["r1"] = net.r_pu * z_base
    br["x1"] = net.x_pu * z_base
    br["g1"] = 0.0
    br["b1"] = net.b_pu / z_base
    br["k"] = net.tap
    br["theta"] = net.shift_rad
    br["sn"] = net.base_mva * 1e6
    load_bus = np.flatnonzero((net.p_load_mw != 0) | (net.q_load_mvar != 0))
    nid = n + m
    ld = initialize_array(DatasetType.input, CT.sym_load, len(load_bus))
    ld["id"] = nid + np.arange(len(load_bus))
    ld["node"] = load_bus
    ld["status"] = 1
    ld["type"] = 0  # constant power
    ld["p_specified"] = pts.p[0, load_bus] * 1e6
    ld["q_specified"] = pts.q[0, load_bus] * 1e6
    nid += len(load_bus)
    gen = initialize_array(DatasetType.input, CT.sym_gen, net.n_gen)
    gen["id"] = nid + np.arange(net.n_gen)
    gen["node"] = net.gens.bus
    gen["status"] = 1
    gen["type"] = 0
    gen["p_specified"] = pts.gp[0] * 1e6
    gen["q_specified"] = gen_q * 1e6
    nid += net.n_gen
    src = initialize_array(DatasetType.input, CT.source, 1)
    src["id"] = nid
    src["node"] = net.slack
    src["status"] = 1
    src["u_ref"] = net.slack_vm_pu
    src["u_ref_angle"] = 0.0
    src["sk"] = 1e20  # an ideal (stiff) slack, as twin's
    src["rx_ratio"] = 0.1
    data = {CT.node: node, CT.generic_branch: br, CT.sym_load: ld, CT.source: src}
    if net.n_gen:
        data[CT.sym_gen] = gen
    return data, load_bus


def bench_pgm(net, pts: Points, ref: dict, cfg) -> list[Row]:
    rows: list[Row] = []
    gen_note = "gens as PQ, q from twin" if net.n_gen else ""
    try:
        from power_grid_model import (CalculationMethod, ComponentType as CT, DatasetType,
                                      PowerGridModel, initialize_array)

        data, load_bus = _pgm_input(net, pts, ref["gen_q"])
        model = PowerGridModel(data, system_frequency=50.0)
        nr = CalculationMethod.newton_raphson
        kw = dict(calculation_method=nr, error_tolerance=PGM_TOL_PU, max_iterations=MAX_ITER)
        out = model.calculate_power_flow(**kw)
        b = out[CT.generic_branch]
        loss = float((b["p_from"] + b["p_to"]).sum() / 1e6)
        vm = out[CT.node]["u_pu"]
        t = timed(lambda: model.calculate_power_flow(**kw, output_component_types=[CT.node]),
                  cfg.single)
        rows.append(Row("power-grid-model calculate_power_flow (NR)", median_ms(t), "single",
                        "yes", loss, vm, gen_note))
    except Exception as exc:  # noqa: BLE001
        return [Row("power-grid-model", None, note=reason(exc))]

    gen_ids = data[CT.sym_gen]["id"] if net.n_gen else None
    load_ids = data[CT.sym_load]["id"]
    gen_q = ref["gen_q_batch"]
    nthreads = os.cpu_count()
    for threading, label in ((-1, "sequential"), (0, f"{nthreads} threads")):
        for B in BATCH_SIZES:
            name = f"power-grid-model batch ({label}) B={B}"
            try:
                def run():
                    upd = initialize_array(DatasetType.update, CT.sym_load, (B, len(load_bus)))
                    upd["id"] = load_ids
                    upd["p_specified"] = pts.p[:B, load_bus] * 1e6
                    upd["q_specified"] = pts.q[:B, load_bus] * 1e6
                    update = {CT.sym_load: upd}
                    if net.n_gen:
                        ug = initialize_array(DatasetType.update, CT.sym_gen, (B, net.n_gen))
                        ug["id"] = gen_ids
                        ug["p_specified"] = pts.gp[:B] * 1e6
                        ug["q_specified"] = gen_q[:B] * 1e6
                        update[CT.sym_gen] = ug
                    return model.calculate_power_flow(**kw, update_data=update,
                                                      threading=threading,
                                                      output_component_types=[CT.node],
                                                      continue_on_batch_error=True)

                out = run()
                u = out[CT.node]["u_pu"]
                ang = out[CT.node]["u_angle"]
                conv = int(np.isfinite(u).all(axis=1).sum())
                v_row0 = u[0] * np.exp(1j * ang[0])
                t = timed(run, cfg.batch_repeats(B))
                rows.append(Row(name, median_ms(t, B), f"batch{B}", f"{conv}/{B}",
                                float(loss_from_v(net, v_row0)), u[0], gen_note))
            except Exception as exc:  # noqa: BLE001
                rows.append(Row(name, None, note=reason(exc)))
    return rows


# -- report ------------------------------------------------------------------------------


def ratio_text(ms: float | None, base: float | None) -> str:
    if ms is None or not base:
        return ""
    r = ms / base
    return f"×{r:,.0f}" if r >= 100 else (f"×{r:.1f}" if r >= 10 else f"×{r:.2f}")


def print_table(title: str, rows: list[Row], ref: dict) -> None:
    base = {"single": ref.get("single")}
    base.update({f"batch{B}": ms for B, ms in ref.get("batch", {}).items()})
    head = (f"{'engine / mode':<58} {'ms/point':>10} {'vs twin':>8} {'conv':>11} "
            f"{'Δloss rel':>10} {'max|ΔVm|':>9}  note")
    print(f"\n== {title}")
    print(head)
    print("-" * len(head))
    for r in rows:
        ms = "n/a" if r.ms is None else (f"{r.ms:.4f}" if r.ms < 1 else f"{r.ms:.2f}")
        rt = ratio_text(r.ms, base.get(r.ref))
        if r.loss_mw is not None and ref.get("loss"):
            dl = f"{abs(r.loss_mw - ref['loss']) / abs(ref['loss']):.1e}"
        else:
            dl = ""
        dv = f"{np.max(np.abs(np.asarray(r.vm) - ref['vm'])):.1e}" if r.vm is not None else ""
        print(f"{r.engine:<58} {ms:>10} {rt:>8} {r.converged:>11} {dl:>10} {dv:>9}  {r.note}")
    print("  (vs twin: single-solve rows against twin's repeated single solve, "
          "batch rows against twin solve_batch at the same B;")
    print("   Δloss rel / max|ΔVm|: point 0 against twin's single solve, "
          f"twin losses there {ref.get('loss', float('nan')):.6f} MW)")


def print_targets(ref: dict) -> None:
    single = ref["single"]
    batch = ref["batch"].get(8760)
    print("  reference targets (118-bus system):")
    for what, value, target in (("twin single", single, TARGETS_118["twin single"]),
                                ("twin batch B=8760", batch, TARGETS_118["twin batch B=8760"])):
        ok = value is not None and value <= target
        print(f"    {what:<22} {value:.4f} ms/point  target <= {target} ms  "
              f"{'met' if ok else 'MISSED'}")
    print("  reference figures measured earlier on this machine: "
          + "; ".join(f"{k} {v}" for k, v in REFERENCE_118.items()))


class Config:
    def __init__(self, repeat: int, quick: bool):
        self.repeat = repeat
        self.quick = quick
        self.single = 300 * repeat
        self.pp_repeats = max(3, 2 * repeat)

    def batch_repeats(self, B: int) -> int:
        if B >= 8760:
            return max(1, self.repeat // 2)
        if B >= 1024:
            return max(2, self.repeat)
        return max(5, 5 * self.repeat)


def _proc_stat() -> tuple[float, float] | None:
    """(busy, total) CPU seconds of the whole machine since boot (Linux), else None."""
    try:
        with open("/proc/stat") as fh:
            vals = [float(x) for x in fh.readline().split()[1:]]
        idle = vals[3] + (vals[4] if len(vals) > 4 else 0.0)
        hz = os.sysconf("SC_CLK_TCK")
        return (sum(vals) - idle) / hz, sum(vals) / hz
    except (OSError, ValueError, IndexError):
        return None


class CpuWatch:
    """How busy *other* processes kept the CPUs while a block ran (Linux).

    The machine's busy CPU time minus this process's own, over the wall time
    times the number of CPUs. Another process on the machine inflates every
    timing, the threaded ones most.
    """

    def __init__(self):
        self.stat = _proc_stat()
        self.own = sum(os.times()[:4])        # this process and the children it waited for
        self.wall = time.perf_counter()

    def others(self) -> float | None:
        now = _proc_stat()
        if self.stat is None or now is None:
            return None
        busy = (now[0] - self.stat[0]) - (sum(os.times()[:4]) - self.own)
        total = now[1] - self.stat[1]
        return max(0.0, busy / total) if total > 0 else None

    def text(self) -> str:
        frac = self.others()
        if frac is None:
            return f"load average {os.getloadavg()[0]:.2f}"
        text = f"other processes kept {100 * frac:.0f}% of the CPUs busy meanwhile"
        if frac > 0.05:
            text += " -- WARNING: timings (the threaded ones most) are inflated"
        return text


def machine() -> str:
    import numba

    bits = [f"os.cpu_count()={os.cpu_count()}", f"numba threads={numba.get_num_threads()}",
            platform.platform(), platform.processor() or platform.machine(),
            f"Python {platform.python_version()}"]
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    bits.insert(2, line.split(":", 1)[1].strip())
                    break
    except OSError:
        pass
    return ", ".join(bits)


def versions() -> str:
    out = []
    for mod in ("numpy", "numba", "pandapower", "lightsim2grid", "power_grid_model"):
        try:
            m = __import__(mod)
            v = getattr(m, "__version__", None)
            if v is None:
                from importlib.metadata import version

                v = version(mod.replace("_", "-"))
            out.append(f"{mod} {v}")
        except Exception:  # noqa: BLE001
            out.append(f"{mod} n/a")
    return ", ".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="33,69,118",
                    help="comma-separated bus counts out of 33, 69, 118 (default all)")
    ap.add_argument("--repeat", type=int, default=None,
                    help="repeats of each batch / pandapower measurement (default 6, quick 2)")
    ap.add_argument("--quick", action="store_true", help="fewer repeats (under ~60 s)")
    args = ap.parse_args(argv)
    tags = [s.strip() for s in args.systems.split(",") if s.strip()]
    bad = [t for t in tags if t not in SYSTEMS]
    if bad:
        ap.error(f"unknown system(s) {', '.join(bad)}; choose from {', '.join(SYSTEMS)}")
    repeat = args.repeat or (2 if args.quick else 6)
    cfg = Config(max(1, repeat), args.quick)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=FutureWarning)

    t_start = time.perf_counter()
    print("twin power-flow benchmark" + (" (quick)" if args.quick else ""))
    print(f"machine: {machine()}")
    print(yardstick_line("before"))
    print(f"versions: {versions()}")
    print(f"repeats: single solves {cfg.single}, batch B=1/64: {cfg.batch_repeats(64)}, "
          f"B=1024: {cfg.batch_repeats(1024)}, B=8760: {cfg.batch_repeats(8760)}, "
          f"pandapower {cfg.pp_repeats}; tolerance {TOL_MVA:g} MVA "
          f"(power-grid-model {PGM_TOL_PU:g} p.u. voltage), max {MAX_ITER} iterations")
    watch_all = CpuWatch()
    for tag in tags:
        watch = CpuWatch()
        t_sys = time.perf_counter()
        net, note = load_system(tag)
        pts = make_points(net, max(BATCH_SIZES), SEED)
        rows, ref = bench_twin(net, pts, cfg)
        rows += bench_pandapower(net, pts, cfg)
        rows += bench_lightsim(net, pts, ref, cfg)
        rows += bench_pgm(net, pts, ref, cfg)
        n_pv = int(net.gens.voltage_control.sum()) if net.n_gen else 0
        title = (f"{net.name}: {net.n_bus} buses, {int(net.in_service.sum())} in-service "
                 f"branches, {net.n_gen} generators ({n_pv} voltage-controlling), "
                 f"base {net.base_mva:g} MVA")
        print_table(title, rows, ref)
        if note:
            print(f"  note: {note}")
        print(f"  while measuring this system: {watch.text()}")
        if tag == "118":
            print_targets(ref)
        print(f"  ({time.perf_counter() - t_sys:.1f} s)")
    print(f"\ntotal wall time {time.perf_counter() - t_start:.1f} s; {watch_all.text()}")
    print(yardstick_line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
