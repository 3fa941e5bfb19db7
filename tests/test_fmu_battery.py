"""The battery written in C (fmus/src/battery/) as FMI 2.0 and 3.0 co-simulation FMUs: both
build and validate, equal the native battery (twin.components.battery) hour by hour over
thousands of seeded random hours, checkpoint and resume, refuse bad parameters and inputs by
name, and run under fmpy's own simulator."""

from __future__ import annotations

import argparse
import ctypes
import inspect
import os
import platform
import re
import shutil
import zipfile
from ctypes import byref
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy", reason="the FMU tests need the fmu extra (fmpy)")
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi2 import FMU2Slave, defaultCallbacks, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

from twin.arrays import row_sum
from twin.components.battery import Battery
from twin.fmu.cbuild import PARAMETERS, BuildError, build_battery, register
from twin.grid.systems import load_system

pytestmark = [
    pytest.mark.skipif(shutil.which(os.environ.get("CC") or "cc") is None,
                       reason="no C compiler ($CC or cc) to build the C battery FMU"),
    pytest.mark.skipif((platform.system(), platform.machine()) != ("Linux", "x86_64"),
                       reason="the C battery FMU is built for x86-64 Linux only"),
]

VERSIONS = (2, 3)
OUTPUTS = ("p_mw", "q_mvar", "p_charge_mw", "p_discharge_mw", "self_discharge_mw", "e_mwh",
           "soc", "p_lo_mw", "p_hi_mw")
INPUTS = ("load_mw", "renewable_mw", "thermal_mw", "p_loss_mw", "p_set_mw", "q_set_mvar")
HOURS = 3000
CASES = {
    "defaults": {},
    "lossy": {"eta_charge": 0.9, "eta_discharge": 0.92, "self_discharge_per_h": 0.001,
              "soc_min": 0.2, "soc_max": 0.95, "soc_initial": 0.3, "e_max_mwh": 2.5,
              "p_charge_max_mw": 0.8, "p_discharge_max_mw": 1.2, "s_max_mva": 1.0,
              "peak_import_mw": 1.5, "q_mvar": 0.1},
}


@pytest.fixture(scope="session")
def fmus(tmp_path_factory) -> dict[int, Path]:
    out = tmp_path_factory.mktemp("fmus")
    return {v: build_battery(v, out) for v in VERSIONS}


_KEEP_ALIVE: list = []


class Driven:
    """One FMU instance driven through fmpy's FMU2Slave / FMU3Slave, its log captured."""

    def __init__(self, path: Path, version: int, unzip: Path, parameters: dict | None = None):
        md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.version, self.messages = version, []
        kwargs = dict(guid=md.guid, unzipDirectory=extract(str(path), unzip),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bat")
        if version == 2:
            self.fmu = FMU2Slave(**kwargs)
            self.callbacks = fmi2CallbackFunctions()
            logger = fmi2CallbackLoggerTYPE(self._log2)
            self.callbacks.logger = logger
            self.callbacks.allocateMemory = defaultCallbacks.allocateMemory
            self.callbacks.freeMemory = defaultCallbacks.freeMemory
            from fmpy.logging import addLoggerProxy        # formats the variadic message
            addLoggerProxy(byref(self.callbacks))
            # the proxy keeps calling the last logger it was given, for the whole process:
            # it must outlive this instance (a freed one crashes the next FMU that logs)
            _KEEP_ALIVE.append((logger, self))
            self.fmu.instantiate(callbacks=self.callbacks)
            self.fmu.setupExperiment(startTime=0.0)
            self.fmu.enterInitializationMode()
        else:
            self.fmu = FMU3Slave(**kwargs)
            self.fmu.instantiate(logMessage=self._log3)
            self.fmu.enterInitializationMode(startTime=0.0)
        for key, value in (parameters or {}).items():
            self.set({_fmu_name(key): value})

    def _log2(self, env, name, status, category, message):
        self.messages.append(message.decode())

    def _log3(self, env, status, category, message):
        self.messages.append(message.decode())

    def set(self, values: dict) -> None:
        vrs, xs = [self.vr[k] for k in values], [float(x) for x in values.values()]
        (self.fmu.setReal if self.version == 2 else self.fmu.setFloat64)(vrs, xs)

    def get(self, names=OUTPUTS) -> np.ndarray:
        vrs = [self.vr[k] for k in names]
        return np.array((self.fmu.getReal if self.version == 2 else self.fmu.getFloat64)(vrs))

    def step(self, t_s: float, h_s: float = 3600.0) -> None:
        self.fmu.doStep(t_s, h_s)

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()


def _fmu_name(keyword: str) -> str:
    return {native: fmu for fmu, native in PARAMETERS.items()}[keyword]


def _hours(seed: int, net, renewable: np.ndarray, n: int = HOURS):
    """Seeded random hours in blocks of export (it charges to soc_max), peak (it discharges
    to soc_min) and quiet load, with setpoints that are NaN in some hours and numbers, also
    outside the window, in others: the native battery's inputs of each hour."""
    rng = np.random.default_rng(seed)
    n_bus, n_gen, n_th = net.n_bus, len(net.gens.kind), int(np.sum(np.array(net.gens.kind) == "thermal"))
    regime = np.repeat(rng.integers(0, 3, n // 12 + 1), 12)[:n]
    load_total = np.choose(regime, [rng.uniform(0.5, 1.5, n), rng.uniform(3.0, 5.0, n),
                                    rng.uniform(1.5, 2.5, n)])
    ren_total = np.choose(regime, [rng.uniform(2.0, 3.5, n), rng.uniform(0.0, 0.8, n),
                                   rng.uniform(0.0, 0.5, n)])
    hours = []
    for k in range(n):
        load = rng.dirichlet(np.ones(n_bus)) * load_total[k]
        gen = rng.uniform(0.0, 0.3, n_gen)
        gen[renewable] = rng.dirichlet(np.ones(renewable.size)) * ren_total[k]
        p_set = rng.uniform(-1.5, 1.5) if rng.random() < 0.5 else np.nan
        q_set = rng.uniform(-1.2, 1.2) if rng.random() < 0.5 else np.nan
        hours.append({"p_load_mw": load[None], "gen_p_mw": gen[None],
                      "thermal_p_mw": rng.uniform(0.0, 0.2, n_th)[None],
                      "p_loss_mw": np.array([rng.uniform(0.0, 0.15)]),
                      "p_set_mw": np.array([p_set]), "q_set_mvar": np.array([q_set])})
    return hours


def _fmu_inputs(hour: dict, renewable: np.ndarray) -> dict[str, float]:
    """The sums twin feeds the FMU, taken as the native rule takes them."""
    return {"load_mw": row_sum(hour["p_load_mw"])[0],
            "renewable_mw": row_sum(hour["gen_p_mw"][:, renewable])[0],
            "thermal_mw": row_sum(hour["thermal_p_mw"])[0], "p_loss_mw": hour["p_loss_mw"][0],
            "p_set_mw": hour["p_set_mw"][0], "q_set_mvar": hour["q_set_mvar"][0]}


@pytest.fixture(scope="module", params=sorted(CASES))
def native_year(request):
    """The native battery's outputs after setup and after each of HOURS random hours."""
    parameters = CASES[request.param]
    net = load_system("ieee33")
    bat = Battery("battery", net, bus=18, **parameters)
    bat.setup([0], [0])
    hours = _hours(15, net, bat.renewable)
    rows = [[bat.outputs()[name][0] for name in OUTPUTS]]
    for k, hour in enumerate(hours):
        bat.set_inputs(hour)
        bat.do_step(float(k), 1.0)
        rows.append([bat.outputs()[name][0] for name in OUTPUTS])
    return parameters, [_fmu_inputs(h, bat.renewable) for h in hours], np.array(rows), bat


def test_both_versions_build_and_validate(fmus):
    for version, path in fmus.items():
        assert path.name == f"battery-fmi{version}.fmu"
        assert validate_fmu(str(path)) == []
        md = read_model_description(str(path))
        assert md.fmiVersion == f"{version}.0" and md.coSimulation.modelIdentifier == "battery"
        assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
        assert (md.defaultExperiment.stepSize, md.defaultExperiment.stopTime) == ("3600.0",
                                                                                 "31536000.0")
        by_name = {v.name: v for v in md.modelVariables}
        native = inspect.signature(Battery.__init__).parameters
        for fmu_name, keyword in PARAMETERS.items():       # starts: the native defaults
            v = by_name[fmu_name]
            assert (v.causality, v.variability) == ("parameter", "fixed")
            assert float(v.start) == native[keyword].default
        assert {v.name for v in md.modelVariables if v.causality == "input"} == set(INPUTS)
        assert [u.variable.name for u in md.outputs] == list(OUTPUTS)
    # the same interface, the same token; a rebuild gives the same file
    mds = [read_model_description(str(p)) for p in fmus.values()]
    assert mds[0].guid == mds[1].guid
    again = build_battery(2, fmus[2].parent / "again")
    assert again.read_bytes() == fmus[2].read_bytes()


@pytest.mark.parametrize("version", VERSIONS)
def test_the_binary_exports_every_function_of_its_fmi_version(fmus, version, tmp_path):
    """All the functions the version's header declares, and (hidden visibility) no others."""
    header = Path(fmpy.__file__).parent / "c-code" / f"fmi{version}Functions.h"
    declared = set(re.findall(rf"FMI{version}_Export\s+\w+TYPE\s+(\w+);", header.read_text()))
    assert len(declared) == (44 if version == 2 else 75)
    with zipfile.ZipFile(fmus[version]) as fmu:
        so = next(n for n in fmu.namelist() if n.endswith("/battery.so"))
        library = tmp_path / "battery.so"
        library.write_bytes(fmu.read(so))
    binary = ctypes.CDLL(str(library))
    assert [name for name in sorted(declared) if not hasattr(binary, name)] == []
    assert not hasattr(binary, "battery_do_step")


@pytest.mark.parametrize("version", VERSIONS)
def test_the_fmu_equals_the_native_battery_hour_by_hour(fmus, native_year, version, tmp_path):
    parameters, inputs, native, bat = native_year
    fmu = Driven(fmus[version], version, tmp_path, parameters)
    fmu.fmu.exitInitializationMode()
    rows = [fmu.get()]
    for k, values in enumerate(inputs):
        fmu.set(values)
        fmu.step(k * 3600.0)
        rows.append(fmu.get())
    fmu.close()
    got = np.array(rows)
    np.testing.assert_allclose(got, native, rtol=0, atol=1e-12)
    assert np.array_equal(got, native), "equal to 1e-12 but not bit for bit"
    # the hours did what they are for: both limits reached, setpoints outside the window
    soc = native[:, OUTPUTS.index("soc")]
    assert soc.min() <= bat.e_min_mwh / bat.e_max_mwh + 1e-9
    assert soc.max() >= bat.e_hi_mwh / bat.e_max_mwh - 1e-9
    p_set = np.array([h["p_set_mw"] for h in inputs])
    lo, hi = native[:-1, OUTPUTS.index("p_lo_mw")], native[:-1, OUTPUTS.index("p_hi_mw")]
    assert np.sum(p_set > hi) > 50 and np.sum(p_set < lo) > 50 and np.isnan(p_set).sum() > 500
    assert np.sum(hi < 0) > 10                 # hours at soc_min where it must charge


@pytest.mark.parametrize("version", VERSIONS)
def test_steps_of_other_lengths_are_native_hours_of_h_over_3600(fmus, version, tmp_path):
    net = load_system("ieee33")
    bat = Battery("battery", net, bus=18, **CASES["lossy"])
    bat.setup([0], [0])
    fmu = Driven(fmus[version], version, tmp_path, CASES["lossy"])
    fmu.fmu.exitInitializationMode()
    steps = np.random.default_rng(4).choice([900.0, 1800.0, 3600.0, 7200.0, 10800.0], 400)
    t_s = 0.0
    for h_s, hour in zip(steps, _hours(16, net, bat.renewable, steps.size)):
        bat.set_inputs(hour)
        bat.do_step(t_s / 3600.0, h_s / 3600.0)
        fmu.set(_fmu_inputs(hour, bat.renewable))
        fmu.step(t_s, h_s)
        t_s += h_s
        assert np.array_equal(fmu.get(), [bat.outputs()[name][0] for name in OUTPUTS])
    assert fmu.get(["time"])[0] == t_s
    fmu.close()


@pytest.mark.parametrize("version", VERSIONS)
def test_a_restored_state_steps_on_as_without(fmus, version, tmp_path):
    inputs = _random_inputs(np.random.default_rng(3), 300)
    fmu = Driven(fmus[version], version, tmp_path / "a", CASES["lossy"])
    fmu.fmu.exitInitializationMode()
    for k, values in enumerate(inputs[:150]):
        fmu.set(values)
        fmu.step(k * 3600.0)
    state = fmu.fmu.getFMUState()
    saved = fmu.fmu.serializeFMUState(state)
    copy = fmu.fmu.deserializeFMUState(saved)
    assert fmu.fmu.serializeFMUState(copy) == saved      # the bytes are the state, no more
    fmu.fmu.freeFMUState(copy)

    def rest(driven):
        rows = []
        for k, values in enumerate(inputs[150:], start=150):
            driven.set(values)
            driven.step(k * 3600.0)
            rows.append(driven.get(OUTPUTS + ("time",)))
        return np.array(rows)

    straight = rest(fmu)
    fmu.fmu.setFMUState(state)                           # back in the same instance
    assert np.array_equal(rest(fmu), straight)
    fmu.fmu.deserializeFMUState(saved, state)            # from the bytes
    fmu.fmu.setFMUState(state)
    assert np.array_equal(rest(fmu), straight)
    fmu.fmu.freeFMUState(state)
    fmu.close()
    other = Driven(fmus[version], version, tmp_path / "b", CASES["lossy"])   # resumed elsewhere
    other.fmu.exitInitializationMode()
    resumed = other.fmu.deserializeFMUState(saved)
    other.fmu.setFMUState(resumed)
    other.fmu.freeFMUState(resumed)
    assert np.array_equal(rest(other), straight)
    with pytest.raises(Exception):                       # bytes that are no state are refused
        other.fmu.deserializeFMUState(saved[:-8])
    assert "not a state of this battery" in other.messages[-1]
    other.close()


def _random_inputs(rng, n):
    return [{"load_mw": rng.uniform(0, 4), "renewable_mw": rng.uniform(0, 3),
             "thermal_mw": rng.uniform(0, 0.3), "p_loss_mw": rng.uniform(0, 0.1),
             "p_set_mw": rng.uniform(-1, 1) if rng.random() < 0.5 else np.nan,
             "q_set_mvar": np.nan} for _ in range(n)]


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("keyword, value", [("eta_charge", 1.5), ("soc_initial", 0.95),
                                            ("e_max_mwh", 0.0), ("p_charge_max_mw", -0.1),
                                            ("self_discharge_per_h", float("nan"))])
def test_a_bad_parameter_is_refused_by_name(fmus, version, keyword, value, tmp_path):
    fmu = Driven(fmus[version], version, tmp_path, {keyword: value})
    with pytest.raises(Exception):
        fmu.fmu.exitInitializationMode()
    with pytest.raises(ValueError) as native:
        Battery("battery", load_system("ieee33"), bus=18, **{keyword: value})
    message = fmu.messages[-1]
    assert message.startswith(f"{keyword}: ")
    # the native constructor's words, up to the value (Python and C write numbers alike
    # but for trailing zeros)
    assert message.split(" got ")[0] == str(native.value).split(" got ")[0]
    fmu.fmu.freeInstance()


@pytest.mark.parametrize("version", VERSIONS)
def test_a_nan_input_or_a_bad_step_is_refused_by_name_and_time(fmus, version, tmp_path):
    fmu = Driven(fmus[version], version, tmp_path)
    fmu.fmu.exitInitializationMode()
    fmu.set({"load_mw": 1.0})
    fmu.step(0.0)
    fmu.step(3600.0)
    before = fmu.get()
    fmu.set({"load_mw": np.nan, "p_loss_mw": np.inf})
    with pytest.raises(Exception):
        fmu.step(7200.0)
    assert "load_mw is nan" in fmu.messages[-1] and "p_loss_mw is inf" in fmu.messages[-1]
    assert "t = 7200 s" in fmu.messages[-1]
    assert np.array_equal(fmu.get(), before)             # a refused step changes nothing
    fmu.set({"load_mw": 1.0, "p_loss_mw": 0.0})
    with pytest.raises(Exception):
        fmu.step(7200.0, 0.0)
    assert "h = 0" in fmu.messages[-1]
    with pytest.raises(Exception):                       # a fixed parameter, after initialisation
        fmu.set({"eta_charge": 0.9})
    assert fmu.messages[-1].startswith("eta_charge: a fixed parameter")
    fmu.close()


@pytest.mark.parametrize("version", VERSIONS)
def test_fmpy_simulates_a_year(fmus, version):
    result = simulate_fmu(str(fmus[version]), stop_time=8760 * 3600, step_size=3600,
                          output_interval=3600)
    assert len(result) == 8761 and result["time"][-1] == 8760 * 3600
    # no load, no setpoint: it only self-discharges, e' = e - sd * dt_h * e, as the native does
    e = 0.5
    for _ in range(8760):
        e = e - 0.0001 * 1.0 * e
    assert result["e_mwh"][-1] == e and result["p_mw"].max() == 0.0


def test_a_compiler_that_fails_or_is_missing_is_named(tmp_path):
    with pytest.raises(BuildError, match="no-such-cc"):
        build_battery(2, tmp_path, cc="no-such-cc")
    fake = tmp_path / "fake-cc"
    fake.write_text("#!/bin/sh\necho 'fake-cc: cannot compile' >&2\nexit 3\n")
    fake.chmod(0o755)
    with pytest.raises(BuildError) as failed:
        build_battery(3, tmp_path / "out", cc=str(fake))
    assert str(fake) in str(failed.value) and "fake-cc: cannot compile" in str(failed.value)
    assert "exit 3" in str(failed.value) and not (tmp_path / "out").exists()


def test_the_build_battery_command(tmp_path):
    parser = argparse.ArgumentParser(prog="twin.fmu")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["build-battery", "--fmi", "3", "-o", str(tmp_path)])
    assert args.run(args) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["battery-fmi3.fmu"]
    assert parser.parse_args(["build-battery"]).out == Path("fmus")
