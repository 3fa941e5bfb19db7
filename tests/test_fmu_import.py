"""FMUs as plant components (twin.fmu.component, model: fmu): the battery written in C, as an FMI
2.0 and an FMI 3.0 FMU, gives the native battery's year in every recorded column, one scenario
and four at once; its state is checkpointed; and every bad FMU or mapping is named, with the
run stopped cleanly, its instances freed and what it had computed kept."""

from __future__ import annotations

import glob
import os
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

pytest.importorskip("fmpy")

from twin.build import build  # noqa: E402
from twin.components.base import ComponentError  # noqa: E402
from twin.recorder import Recorder  # noqa: E402
from twin.scenario import ScenarioError, load_scenario  # noqa: E402

SCENARIOS = Path(__file__).parents[1] / "scenarios"
TABLES = ["metrics", "buses", "generators", "renewables", "devices"]


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    """The C battery built for FMI 2.0 and 3.0 by the project's own build (twin.fmu.cbuild)."""
    if shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("no C compiler (cc) on this machine")
    from twin.fmu.cbuild import build_battery
    out = tmp_path_factory.mktemp("fmus")
    return {v: build_battery(v, out) for v in (2, 3)}


def fmu_scenario(tmp_path: Path, fmu: Path, **edit) -> Path:
    """battery_fmu_33 in ``tmp_path`` with its FMU there (the scenario's folder is looked in first)."""
    data = yaml.safe_load((SCENARIOS / "battery_fmu_33.yaml").read_text())
    (tmp_path / "fmus").mkdir(exist_ok=True)
    shutil.copy(fmu, tmp_path / "fmus" / "battery-fmi2.fmu")
    params = data["plant"]["components"]["battery"]["params"]
    for key, value in edit.items():
        params[key] = value
    path = tmp_path / "battery_fmu_33.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def record(path: Path, hours: int, seeds=None) -> pd.DataFrame:
    scenario = load_scenario(path, hours=hours)
    with build(scenario, seeds=seeds) as twin:
        twin.setup()
        rec = Recorder(twin, TABLES, hours)
        twin.run(hours, [rec])
        return {t: rec.table(t) for t in TABLES}


def assert_same_tables(a: dict, b: dict, atol: float) -> None:
    for name in TABLES:
        assert list(a[name].columns) == list(b[name].columns), name
        for col in a[name]:
            x, y = a[name][col].to_numpy(), b[name][col].to_numpy()
            if x.dtype.kind in "fc":
                np.testing.assert_allclose(x, y, rtol=0, atol=atol, err_msg=f"{name}.{col}")
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"{name}.{col}")


def test_the_shipped_fmu_scenario_has_a_sound_plant_with_its_fmu_built(fmus, tmp_path):
    from twin.wiring import describe_plant
    plant = describe_plant(load_scenario(fmu_scenario(tmp_path, fmus[2])))
    bat = plant.role("battery")
    assert bat is not None and bat.cls.device is not None
    assert {p.name for p in bat.ports} >= {"p_load_mw", "bus_p_mw", "soc", "p_set_mw"}
    assert "battery" in plant.devices


@pytest.fixture(scope="module")
def native_year():
    return record(SCENARIOS / "battery_33.yaml", 8760)


def test_the_c_battery_fmi2_gives_the_native_batterys_year(fmus, native_year, tmp_path):
    path = fmu_scenario(tmp_path, fmus[2])
    year = record(path, 8760)
    assert year["devices"]["battery_soc"].max() - year["devices"]["battery_soc"].min() > 0.5
    assert_same_tables(native_year, year, atol=1e-9)


@pytest.mark.parametrize("version,hours", [(3, 2000), pytest.param(3, 8760, marks=pytest.mark.slow)])
def test_the_c_battery_fmi3_gives_the_native_batterys_hours(fmus, tmp_path, version, hours):
    native = record(SCENARIOS / "battery_33.yaml", hours)
    year = record(fmu_scenario(tmp_path, fmus[version]), hours)
    assert_same_tables(native, year, atol=1e-9)


@pytest.mark.parametrize("version,hours", [(2, 600), (3, 600),
                                           pytest.param(2, 8760, marks=pytest.mark.slow),
                                           pytest.param(3, 8760, marks=pytest.mark.slow)])
def test_four_scenarios_run_as_four_instances_of_one_fmu(fmus, tmp_path, version, hours):
    seeds = [33, 34, 35, 36]
    native = record(SCENARIOS / "battery_33.yaml", hours, seeds)
    path = fmu_scenario(tmp_path, fmus[version])
    year = record(path, hours, seeds)
    assert_same_tables(native, year, atol=1e-9)
    d = year["devices"]
    # the rows differ (each its own weather), so each instance kept its own state
    assert d[d.scenario == 0]["battery_e_mwh"].to_numpy().tolist() != \
        d[d.scenario == 3]["battery_e_mwh"].to_numpy().tolist()


def test_the_fmus_state_is_checkpointed_and_a_resumed_run_continues_exactly(fmus, tmp_path):
    from twin.checkpoint import load_state, save_state
    path = fmu_scenario(tmp_path, fmus[2])
    scenario = load_scenario(path, hours=300)
    with build(scenario) as straight:
        straight.setup()
        seen = []
        straight.run(300, [lambda t, o: seen.append(dict(o["battery"]))])
    with build(scenario) as first:
        first.setup()
        first.run(120)
        save_state(tmp_path / "ckpt", first.scheduler.get_state())
    with build(scenario) as second:
        second.setup()
        second.scheduler.set_state(load_state(tmp_path / "ckpt"))
        rest = []
        second.run(180, [lambda t, o: rest.append(dict(o["battery"]))])
    for hour, outputs in enumerate(rest):
        for port, value in outputs.items():
            np.testing.assert_array_equal(seen[120 + hour][port], value, err_msg=port)


def unpacked(name: str) -> list[str]:
    return glob.glob(os.path.join(tempfile.gettempdir(), f"twin-fmu-{name}-*"))


def test_instances_are_freed_and_the_unpacked_fmu_removed_after_ctrl_c(fmus, tmp_path):
    path = fmu_scenario(tmp_path, fmus[2])
    before = set(unpacked("battery"))
    twin = build(load_scenario(path, hours=50))

    def interrupt(t, outputs):
        if t >= 10:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        with twin:
            twin.setup()
            assert set(unpacked("battery")) - before        # unpacked while it runs
            twin.run(50, [interrupt])
    bat = twin.components["battery"]
    assert bat._instances == [] and set(unpacked("battery")) == before
    bat.close()                                              # twice: nothing


# -- what is refused, and how it is named ---------------------------------------------------------
def problems(path: Path) -> str:
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    return str(err.value)


def test_a_missing_fmu_is_named_with_where_it_was_looked_for(fmus, tmp_path):
    path = fmu_scenario(tmp_path, fmus[2], path="fmus/nowhere.fmu")
    text = problems(path)
    assert "plant.components.battery.params.path" in text and "nowhere.fmu" in text
    assert "not found" in text


def test_a_corrupt_fmu_is_named(fmus, tmp_path):
    path = fmu_scenario(tmp_path, fmus[2])
    (tmp_path / "fmus" / "battery-fmi2.fmu").write_bytes(b"PK\x03\x04 not really a zip")
    text = problems(path)
    assert "battery-fmi2.fmu" in text and "not an FMU" in text


def rewrite(fmu: Path, out: Path, *, xml=None, rename=None) -> Path:
    """A copy of ``fmu`` with its model description edited or its files renamed."""
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            name = item.filename
            if xml is not None and name == "modelDescription.xml":
                data = xml(data.decode()).encode()
            if rename is not None:
                name = rename(name)
            dst.writestr(name, data)
    return out


def test_a_model_exchange_only_fmu_is_refused(fmus, tmp_path):
    def to_me(text: str) -> str:
        import re
        return re.sub(r"<CoSimulation\b[^>]*[^/]>.*?</CoSimulation>|<CoSimulation\b[^>]*/>",
                      '<ModelExchange modelIdentifier="battery"/>', text, count=1, flags=re.S)
    path = fmu_scenario(tmp_path, fmus[2])
    rewrite(fmus[2], tmp_path / "fmus" / "battery-fmi2.fmu", xml=to_me)
    text = problems(path)
    assert "model exchange only" in text and "battery-fmi2.fmu" in text


def test_a_binary_for_another_platform_is_refused(fmus, tmp_path):
    path = fmu_scenario(tmp_path, fmus[2])
    rewrite(fmus[2], tmp_path / "fmus" / "battery-fmi2.fmu",
            rename=lambda n: n.replace("binaries/linux64/battery.so", "binaries/win64/battery.dll"))
    text = problems(path)
    assert "no binary for this platform" in text and "win64" in text


def test_a_port_that_does_not_exist_and_a_unit_mismatch_are_named(fmus, tmp_path):
    data = yaml.safe_load((SCENARIOS / "battery_fmu_33.yaml").read_text())
    ports = data["plant"]["components"]["battery"]["params"]["ports"]
    ports["p_set_mw"] = "p_setpoint"
    ports["p_mw"] = {"var": "p_mw", "unit": "kW"}
    path = fmu_scenario(tmp_path, fmus[2], ports=ports)
    text = problems(path)
    assert "ports.p_set_mw: the FMU has no variable 'p_setpoint'" in text
    assert "ports.p_mw" in text and "unit mismatch" in text and "'MW'" in text and "'kW'" in text


def test_a_failing_dostep_names_the_fmu_the_row_and_the_hour(fmus, tmp_path):
    from twin.fmu.component import FmuComponent
    from twin.grid.systems import load_system
    net = load_system("ieee33")
    spec = yaml.safe_load((SCENARIOS / "battery_fmu_33.yaml").read_text())
    params = spec["plant"]["components"]["battery"]["params"]
    comp = FmuComponent("battery", net, path=str(fmus[2]), parameters=params["parameters"],
                        ports=params["ports"], device=params["device"])
    try:
        comp.setup([0], [1])
        inputs = {"p_load_mw": np.full((1, net.n_bus), 0.1), "gen_p_mw": np.zeros((1, net.n_gen)),
                  "thermal_p_mw": np.zeros((1, 2)), "p_loss_mw": np.zeros(1)}
        comp.set_inputs(inputs)
        comp.do_step(0.0, 1.0)
        comp.set_inputs({**inputs, "p_load_mw": np.full((1, net.n_bus), np.nan)})
        with pytest.raises(ComponentError) as err:
            comp.do_step(1.0, 1.0)
        text = str(err.value)
        assert "battery-fmi2.fmu" in text and "row 0" in text and "doStep" in text
        assert "t = 1 h" in text and "load_mw" in text           # the FMU's own log message
    finally:
        comp.close()
    assert comp._instances == []


def test_a_run_whose_fmu_fails_keeps_the_hours_before_and_frees_the_fmu(fmus, tmp_path,
                                                                     monkeypatch):
    """The FMU's doStep returns an error at hour 30 (it refuses the NaN input it is fed from
    then on): the command names the FMU and the hour, writes the 30 hours before, frees it."""
    from twin.fmu.component import FmuComponent
    from twin.run import main
    step = FmuComponent._step

    def poisoned(self, t_h, dt_h):
        if t_h >= 30:
            self._in = {**self._in, "p_loss_mw": np.full(self.n_scenarios, np.nan)}
        step(self, t_h, dt_h)
    monkeypatch.setattr(FmuComponent, "_step", poisoned)
    path = fmu_scenario(tmp_path, fmus[2])
    before = set(unpacked("battery"))
    out = tmp_path / "out"
    rc = main([str(path), "--out", str(out), "--hours", "48", "--quiet", "--no-eval",
               "--no-plots"])
    assert rc != 0
    assert len(pd.read_parquet(out / "devices.parquet")) == 30
    assert set(unpacked("battery")) == before


@pytest.fixture(scope="session")
def meter(tmp_path_factory):
    """A pythonfmu FMU that cannot save its state (tests/data/fmu/twin_test_meter.py)."""
    builder = pytest.importorskip("pythonfmu.builder")
    out = tmp_path_factory.mktemp("meter")
    script = Path(__file__).parent / "data" / "fmu" / "twin_test_meter.py"
    return Path(builder.FmuBuilder.build_FMU(script, dest=out))


def meter_scenario(tmp_path: Path, fmu: Path, **params) -> Path:
    data = yaml.safe_load((SCENARIOS / "year_33.yaml").read_text())
    data["outputs"] = {"tables": ["metrics"], "format": "csv", "plots": False,
                       "checkpoint_every_h": 24}
    data["plant"] = {"components": {"meter": {"model": "fmu", "params": {
        "path": str(fmu), "validate": False, "parameters": {"gain": 2.0},
        "ports": {"p_load_mw": {"sum": "x", "shape": ["bus"], "unit": "MW"},
                  "total": {"var": "total", "unit": "MWh"}}, **params}}},
        "connections": [{"from": "load.p_load_mw", "to": "meter.p_load_mw"}]}
    path = tmp_path / "meter_33.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_an_fmu_that_fails_validation_is_refused_unless_told(meter, tmp_path):
    path = meter_scenario(tmp_path, meter, validate=True)
    text = problems(path)
    assert "does not validate" in text and "InitialUnknowns" in text and "validate: false" in text


def test_the_meter_meters_what_it_is_fed_with_its_parameters_and_its_seed(meter, tmp_path):
    """Parameters reach the FMU; its integer parameter seed is each row's seed; the sum of a
    vector input is what it is fed."""
    scenario = load_scenario(meter_scenario(tmp_path, meter), hours=30)
    with build(scenario, seeds=[5, 6]) as twin:
        twin.setup()
        loads = []
        twin.run(30, [lambda t, o: loads.append(o["load"]["p_load_mw"].sum(axis=1))])
        total = twin.components["meter"].outputs()["total"]
    np.testing.assert_allclose(total, 2.0 * np.sum(loads, axis=0), rtol=1e-12)


def test_resume_is_refused_where_the_fmu_cannot_save_its_state(meter, tmp_path, monkeypatch,
                                                             capsys):
    from twin.components.load import Load
    from twin.run import main
    path = meter_scenario(tmp_path, meter)
    out = tmp_path / "out"
    step = Load._step

    def fails_at_30(self, t_h, dt_h):
        if t_h >= 30:
            raise RuntimeError("a load that fails at hour 30")
        step(self, t_h, dt_h)
    monkeypatch.setattr(Load, "_step", fails_at_30)
    assert main([str(path), "--out", str(out), "--hours", "48", "--quiet", "--no-eval"]) == 1
    monkeypatch.setattr(Load, "_step", step)
    assert (out / "checkpoint").is_dir()
    capsys.readouterr()
    rc = main([str(path), "--out", str(out), "--hours", "48", "--quiet", "--no-eval",
               "--resume"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "--resume" in err and "twin_test_meter.fmu cannot save and restore its state" in err
    assert len(pd.read_csv(out / "metrics.csv")) == 30          # what it had is still there
