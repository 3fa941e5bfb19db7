"""FMU export (issue 15): every kind builds, validates, and runs twin's own component.

Each kind is exported once per session. Driven through fmpy, each component FMU reproduces
the native component that twin's own build makes (same scenario, seed, start hour, inputs) bit
for bit; the grid FMU matches the native power flow at 100 random operating points; the wind
FMU runs a year stand-alone under ``fmpy.simulate_fmu``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("pythonfmu")
fmpy = pytest.importorskip("fmpy")

from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from twin.build import build  # noqa: E402
from twin.components.base import HOURS_PER_YEAR  # noqa: E402
from twin.fmu.export import ExportError, export, export_all, register  # noqa: E402
from twin.fmu.names import ANNOTATION_TOOL, STEP_S  # noqa: E402
from twin.fmu.slave import load_target  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

ROOT = Path(__file__).parents[1]
YEAR = ROOT / "scenarios" / "year_33.yaml"
BATTERY = ROOT / "scenarios" / "battery_33.yaml"
SCENARIO_OF = {"wind": YEAR, "solar": YEAR, "load": YEAR, "thermal": YEAR, "grid": YEAR,
               "battery": BATTERY}
SEED, START = 5, 1234            # not the scenario's own: the parameters must reach the component
HOURS = 500


@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("fmus")
    return {kind: export(kind, path, out / f"{kind}.fmu") for kind, path in SCENARIO_OF.items()}


@pytest.fixture(scope="module")
def native():
    """The components as twin.run builds them, per scenario file."""
    return {path: build(load_scenario(path)) for path in {YEAR, BATTERY}}


def twin_ports(path: Path) -> list[dict]:
    """twin's annotation of an FMU's ports."""
    md = zipfile.ZipFile(path).read("modelDescription.xml").decode()
    tool = ET.fromstring(md).find(f"VendorAnnotations/Tool[@name='{ANNOTATION_TOOL}']")
    assert tool is not None
    return json.loads(tool[0].text)


class Slave:
    """An exported FMU driven through fmpy's FMI 2.0 co-simulation API."""

    def __init__(self, path: Path, tmp: Path, *, seed=SEED, start_hour=START, **params):
        self.md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.ports = twin_ports(path)
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=extract(str(path), str(tmp)),
                             modelIdentifier=self.md.coSimulation.modelIdentifier,
                             instanceName=path.stem)
        self.fmu.instantiate(loggingOn=True)
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.setInteger([self.vr["seed"], self.vr["start_hour"]], [seed, start_hour])
        for name, value in params.items():
            self.fmu.setReal([self.vr[name]], [float(value)])
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()

    def step(self, k: int, inputs: dict[str, np.ndarray]) -> np.ndarray:
        """Hour ``k`` with the given input ports; every output scalar after it."""
        names, values = [], []
        for rec in self.ports:
            if rec["causality"] == "input" and rec["name"] in inputs:
                names += rec["variables"]
                values += np.asarray(inputs[rec["name"]], float).ravel().tolist()
        if names:
            self.fmu.setReal([self.vr[n] for n in names], values)
        self.fmu.doStep(currentCommunicationPoint=k * STEP_S, communicationStepSize=STEP_S)
        return self.outputs()

    def outputs(self) -> np.ndarray:
        names = [n for rec in self.ports if rec["causality"] == "output" for n in rec["variables"]]
        return np.array(self.fmu.getReal([self.vr[n] for n in names]))

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()


def native_outputs(comp, ports: list[dict]) -> np.ndarray:
    out = comp.outputs()
    return np.concatenate([np.asarray(out[rec["name"]], float)[0].ravel() for rec in ports
                           if rec["causality"] == "output"])


def native_inputs(comp, inp: dict) -> dict:
    """What the FMU hands its component: a port all NaN is not given (unset), except a
    device's setpoint, for which NaN is the value "no setpoint"."""
    settable = comp.device.settable if comp.device else ()
    missing = {k for k, v in inp.items()
               if k not in settable and np.isnan(np.asarray(v, float)).all()}
    comp.unset_inputs(missing)
    return {k: v for k, v in inp.items() if k not in missing}


def hourly_inputs(kind: str, twin, rng: np.random.Generator, hours: int) -> list[dict]:
    """Seeded inputs of each hour, around the case's own operating point, with faults."""
    net, idx = twin.net, twin.index
    n_th = idx["thermal"].size
    comp = twin.components[kind]
    hours_in = []
    for k in range(hours):
        if kind in ("wind", "solar"):
            n = comp.n_units
            hours_in.append({"available": rng.random((1, n)) > 0.05})
        elif kind == "thermal":
            p_min, p_max = comp.p_min_mw, comp.p_max_mw
            inp = {"p_request_mw": rng.uniform(p_min, p_max)[None],
                   "commit_request": (rng.random((1, n_th)) > 0.1).astype(float),
                   "available": rng.random((1, n_th)) > 0.02}
            # now and then not given (NaN): the units hold their output, keep their commitment
            if k % 7 == 3:
                inp["p_request_mw"] = np.full((1, n_th), np.nan)
            if k % 11 == 5:
                inp["commit_request"] = np.full((1, n_th), np.nan)
            hours_in.append(inp)
        elif kind == "battery":
            inp = {"p_load_mw": net.p_load_mw[None] * rng.uniform(0.3, 1.0),
                   "gen_p_mw": (net.gens.p_max_mw * rng.random(net.n_gen))[None],
                   "thermal_p_mw": net.gens.p_max_mw[idx["thermal"]][None] * rng.random(),
                   "p_loss_mw": np.array([rng.uniform(0.0, 0.2)])}
            # a setpoint in half the hours, the battery's own rule (NaN) in the others
            inp["p_set_mw"] = np.array([rng.uniform(-0.6, 0.6) if k % 2 else np.nan])
            hours_in.append(inp)
        else:
            hours_in.append({})
    return hours_in


@pytest.mark.parametrize("kind", list(SCENARIO_OF))
def test_exported_fmu_validates(fmus, kind):
    assert validate_fmu(str(fmus[kind])) == []


def test_model_description_declares_units_causality_and_starts(fmus):
    md = read_model_description(str(fmus["wind"]))
    var = {v.name: v for v in md.modelVariables}
    p = var["p_avail_mw_W3"]
    assert (p.causality, p.variability, p.unit, p.type) == ("output", "discrete", "MW", "Real")
    assert var["wind_speed_m_s_W1"].unit == "m/s"
    assert var["p_quantiles_mw_W5_q32"].causality == "output"
    a = var["available_W1"]
    assert (a.causality, a.unit, float(a.start)) == ("input", "1", 1.0)
    seed = var["seed"]
    assert (seed.type, seed.causality, seed.variability, int(seed.start)) == (
        "Integer", "parameter", "fixed", 33)
    k = var["weibull_k"]
    assert (k.causality, k.variability, float(k.start)) == ("parameter", "fixed", 2.0)
    assert var["cut_in_m_s"].unit == "m/s"
    assert "n_quantiles" not in var                     # it shapes the ports
    assert {u.name for u in md.unitDefinitions} >= {"MW", "m/s", "1"}
    ex = md.defaultExperiment
    assert (float(ex.stepSize), float(ex.stopTime)) == (3600.0, 8760 * 3600.0)
    outputs = [v for v in md.modelVariables if v.causality == "output"]
    assert [u.variable for u in md.initialUnknowns] == outputs == [u.variable for u in md.outputs]
    # twin's annotation lists every port's scalars, in the model's order
    ports = twin_ports(fmus["wind"])
    named = [n for rec in ports for n in rec["variables"]]
    assert named == [v.name for v in md.modelVariables if v.causality in ("input", "output")]
    assert ports[2]["name"] == "p_avail_mw" and ports[2]["shape"] == ["unit"]


def test_grid_and_battery_name_their_ports_as_a_grid_engineer_reads_them(fmus):
    grid = {v.name: v for v in read_model_description(str(fmus["grid"])).modelVariables}
    assert grid["vm_pu_B18"].unit == "p.u." and grid["vm_pu_B18"].causality == "output"
    assert grid["gen_p_mw_W1"].causality == "input"
    assert grid["gen_p_mw_out_W1"].causality == "output"      # the same port name, out
    assert float(grid["bus_p_inj_mw_B18"].start) == 0.0
    assert float(grid["p_load_mw_B18"].start) > 0             # the case's own load
    assert grid["vm_violation_B18"].unit == "1" and grid["p_loss_mw"].unit == "MW"
    assert grid["max_iter"].type == "Integer"
    bat = {v.name: v for v in read_model_description(str(fmus["battery"])).modelVariables}
    assert np.isnan(float(bat["p_set_mw"].start))             # NaN: no setpoint
    assert float(bat["e_max_mwh"].start) == 2.0 and bat["e_max_mwh"].unit == "MWh"
    assert bat["q_mvar_param"].causality == "parameter"       # q_mvar is an output too
    assert bat["q_mvar"].causality == "output"


@pytest.mark.parametrize("kind", ["wind", "solar", "load", "thermal", "battery"])
def test_component_fmu_reproduces_the_native_component(fmus, native, kind, tmp_path):
    twin = native[SCENARIO_OF[kind]]
    comp = twin.components[kind]
    inputs = hourly_inputs(kind, twin, np.random.default_rng(15), HOURS)
    slave = Slave(fmus[kind], tmp_path)
    comp.setup([START], [SEED])
    fmu_rows, native_rows = [], []
    try:
        for k, inp in enumerate(inputs):
            fmu_rows.append(slave.step(k, inp))
            comp.set_inputs(native_inputs(comp, inp))
            comp.do_step(float(k), 1.0)
            native_rows.append(native_outputs(comp, slave.ports))
    finally:
        slave.close()
    fmu_year, native_year = np.array(fmu_rows), np.array(native_rows)
    assert fmu_year.shape == native_year.shape and fmu_year.shape[1] > 0
    assert np.ptp(native_year, axis=0).max() > 0              # the hours differ
    np.testing.assert_array_equal(fmu_year, native_year)      # bit for bit


def test_grid_fmu_matches_the_native_power_flow_at_random_points(fmus, native, tmp_path):
    twin = native[YEAR]
    net, idx, grid = twin.net, twin.index, twin.components["grid"]
    g = net.gens
    rng = np.random.default_rng(2026)
    slave = Slave(fmus["grid"], tmp_path)
    grid.setup([START], [SEED])
    names = [n for rec in slave.ports if rec["causality"] == "output" for n in rec["variables"]]
    vm = [i for i, n in enumerate(names) if n.startswith("vm_pu_B")]
    loss = names.index("p_loss_mw"), names.index("q_loss_mvar")
    seen = []
    try:
        for k in range(100):
            on = rng.random(idx["thermal"].size) > 0.2
            inp = {"p_load_mw": net.p_load_mw * rng.uniform(0.4, 1.2, net.n_bus),
                   "q_load_mvar": net.q_load_mvar * rng.uniform(0.4, 1.2, net.n_bus),
                   "gen_p_mw": g.p_max_mw * rng.random(net.n_gen),
                   "gen_vm_pu": g.vm_set_pu + rng.uniform(-0.03, 0.03, net.n_gen),
                   "thermal_p_mw": np.where(on, rng.uniform(g.p_min_mw, g.p_max_mw)
                                            [idx["thermal"]], 0.0),
                   "thermal_on": on.astype(float)}
            got = slave.step(k, inp)
            grid.set_inputs({key: (v[None] != 0) if key == "thermal_on" else v[None]
                             for key, v in inp.items()})
            grid.do_step(float(k), 1.0)
            want = native_outputs(grid, slave.ports)
            assert grid.outputs()["converged"][0]
            np.testing.assert_allclose(got[vm], want[vm], rtol=0, atol=1e-9)
            np.testing.assert_allclose(got[list(loss)] / net.base_mva,
                                       want[list(loss)] / net.base_mva, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(got, want)          # in fact bit for bit
            seen.append(want[vm])
    finally:
        slave.close()
    assert np.ptp(np.array(seen), axis=0).max() > 1e-3        # the points differ


def test_wind_fmu_runs_a_year_stand_alone(fmus):
    t0 = time.perf_counter()
    res = fmpy.simulate_fmu(str(fmus["wind"]), stop_time=HOURS_PER_YEAR * STEP_S,
                            step_size=STEP_S, output_interval=STEP_S)
    took = time.perf_counter() - t0
    assert len(res) == HOURS_PER_YEAR + 1 and res["time"][-1] == HOURS_PER_YEAR * STEP_S
    scenario = load_scenario(YEAR)
    comp = build(scenario).components["wind"]
    comp.setup([scenario.start_hour], [scenario.seed])
    names = [f"p_avail_mw_W{i + 1}" for i in range(comp.n_units)]
    want = []
    for k in range(HOURS_PER_YEAR):
        comp.do_step(float(k), 1.0)
        want.append(comp.outputs()["p_avail_mw"][0].copy())
    got = np.column_stack([res[n] for n in names])[1:]        # row k + 1: after hour k
    np.testing.assert_array_equal(got, np.array(want))
    print(f"wind FMU, 8760 steps under fmpy.simulate_fmu: {took:.1f} s")


@pytest.mark.parametrize("kind", ["wind", "battery", "grid"])
def test_saved_state_continues_the_same(fmus, native, kind, tmp_path):
    twin = native[SCENARIO_OF[kind]]
    inputs = (hourly_inputs(kind, twin, np.random.default_rng(3), 60) if kind != "grid"
              else [{} for _ in range(60)])
    slave = Slave(fmus[kind], tmp_path / "a")
    try:
        for k in range(30):
            slave.step(k, inputs[k])
        state = slave.fmu.getFMUstate()
        blob = slave.fmu.serializeFMUstate(state)
        first = [slave.step(k, inputs[k]) for k in range(30, 60)]
        slave.fmu.setFMUstate(state)
        again = [slave.step(k, inputs[k]) for k in range(30, 60)]
        slave.fmu.freeFMUstate(state)
    finally:
        slave.close()
    fresh = Slave(fmus[kind], tmp_path / "b", seed=SEED + 1)   # another seed, then restored
    try:
        restored = fresh.fmu.deSerializeFMUstate(blob)
        fresh.fmu.setFMUstate(restored)
        serialized = [fresh.step(k, inputs[k]) for k in range(30, 60)]
    finally:
        fresh.close()
    np.testing.assert_array_equal(np.array(again), np.array(first))
    np.testing.assert_array_equal(np.array(serialized), np.array(first))


def test_a_tunable_parameter_reaches_the_component(fmus, tmp_path):
    scenario = load_scenario(YEAR)
    scaled = scenario.replace(load=scenario.load.__class__(
        scenario.load.model, {**scenario.load.params, "peak_scale": 0.9}))
    comp = build(scaled).components["load"]
    comp.setup([START], [SEED])
    slave = Slave(fmus["load"], tmp_path, peak_scale=0.9)
    try:
        for k in range(24):
            got = slave.step(k, {})
            comp.do_step(float(k), 1.0)
            np.testing.assert_array_equal(got, native_outputs(comp, slave.ports))
    finally:
        slave.close()


def test_two_kinds_run_side_by_side_in_one_process(fmus, native, tmp_path):
    """pythonfmu imports each FMU's script by its file name (issue #228): the names differ, and
    both FMUs step in one process, each giving its own component's outputs."""
    modules = {zipfile.ZipFile(fmus[k]).read("resources/slavemodule.txt").decode()
               for k in SCENARIO_OF}
    assert len(modules) == len(SCENARIO_OF)
    slaves = [Slave(fmus["wind"], tmp_path / "w"), Slave(fmus["solar"], tmp_path / "s"),
              Slave(fmus["wind"], tmp_path / "w2", seed=SEED + 1)]   # and one FMU twice
    comps = [native[YEAR].components[k] for k in ("wind", "solar")]
    comps.append(build(load_scenario(YEAR)).components["wind"])
    for comp, seed in zip(comps, (SEED, SEED, SEED + 1), strict=True):
        comp.setup([START], [seed])
    try:
        for k in range(48):
            for slave, comp in zip(slaves, comps, strict=True):
                got = slave.step(k, {})
                comp.do_step(float(k), 1.0)
                np.testing.assert_array_equal(got, native_outputs(comp, slave.ports))
    finally:
        for slave in slaves:
            slave.close()
    assert not np.array_equal(native_outputs(comps[0], slaves[0].ports),
                              native_outputs(comps[2], slaves[2].ports))   # the seeds differ


def test_export_all_builds_the_scenarios_set(tmp_path):
    paths = export_all(BATTERY, tmp_path / "fmus")           # the folder is made
    assert [p.name for p in paths] == [f"battery_33_{k}.fmu" for k in SCENARIO_OF]
    assert all(validate_fmu(str(p)) == [] for p in paths[-1:])


def test_bad_requests_name_what_and_where(tmp_path):
    with pytest.raises(ExportError, match=r"unknown kind 'wnd' \(did you mean 'wind'\?\)"):
        export("wnd", YEAR, tmp_path / "w.fmu")
    with pytest.raises(ExportError, match=r"year_33\.yaml: the scenario has no battery"):
        export("battery", YEAR, tmp_path / "b.fmu")
    with pytest.raises(ExportError, match="the folder .*missing does not exist"):
        export("wind", YEAR, tmp_path / "missing" / "w.fmu")
    assert list(tmp_path.iterdir()) == []


def test_a_parameter_the_model_refuses_fails_initialization(fmus, tmp_path):
    with pytest.raises(Exception, match="ExitInitializationMode"):
        Slave(fmus["wind"], tmp_path, weibull_k=-1.0)


def test_the_fmu_carries_the_scenario_and_its_network_file(tmp_path):
    """A scenario with a network file of its own: the FMU runs after the file is gone."""
    folder = tmp_path / "case"
    folder.mkdir()
    shutil.copyfile(ROOT / "tests" / "data" / "case85.m", folder / "case85.m")
    (folder / "own.yaml").write_text("name: own\nnetwork: case85.m\nseed: 4\n")
    path = export("grid", folder / "own.yaml", tmp_path / "grid.fmu")
    native_grid = load_target(folder / "own.yaml", "grid").build()   # the wiring's factory
    shutil.rmtree(folder)
    assert "resources/case85.m" in zipfile.ZipFile(path).namelist()
    res = fmpy.simulate_fmu(str(path), stop_time=3 * STEP_S, step_size=STEP_S,
                            output_interval=STEP_S)
    net = native_grid.net
    native_grid.setup([0], [4])
    native_grid.set_inputs({"p_load_mw": net.p_load_mw[None], "q_load_mvar": net.q_load_mvar[None],
                            "gen_p_mw": net.gens.p_set_mw[None],
                            "gen_vm_pu": net.gens.vm_set_pu[None]})
    native_grid.do_step(0.0, 1.0)
    assert res["converged"][1:].tolist() == [1.0, 1.0, 1.0]
    assert res["p_loss_mw"][1] == native_grid.outputs()["p_loss_mw"][0]


def test_the_export_command(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="twin.fmu")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["export", "load", "--scenario", "year_33", "-o",
                              str(tmp_path / "load.fmu")])
    assert args.run(args) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "load.fmu")
    assert validate_fmu(str(tmp_path / "load.fmu")) == []
    args = parser.parse_args(["export", "battery", "--scenario", "year_33", "-o",
                              str(tmp_path / "battery.fmu")])
    assert args.run(args) == 2
    assert "the scenario has no battery" in capsys.readouterr().err
    args = parser.parse_args(["export", "--all", "year_33", "wind"])
    assert args.run(args) == 2
    assert "--all SCENARIO takes no KIND" in capsys.readouterr().err
