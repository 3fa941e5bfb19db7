"""The hour's exchange with a pythonfmu FMU twin exported, on both sides of the FMU boundary.

The slave (:class:`twin.fmu.slave.TwinSlave`) answers a host that sets and gets every scalar in
its own order in one copy, and any other call scalar by scalar: both give the same hours, bit
for bit, and the native battery's. A port all NaN is not given, one partly NaN is refused by
its scalars' names. twin's importer sends the whole row where every input is given and the
given ports only where not; either way its hours are the native battery's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pythonfmu")
pytest.importorskip("fmpy")

from fmpy import extract  # noqa: E402

from twin.build import build  # noqa: E402
from twin.fmu.component import FmuComponent  # noqa: E402
from twin.fmu.export import export  # noqa: E402
from twin.fmu.names import STEP_S  # noqa: E402
from twin.fmu.slave import TwinSlave  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

BATTERY = Path(__file__).parents[1] / "scenarios" / "battery_33.yaml"
SEED, START, HOURS = 7, 4000, 240


@pytest.fixture(scope="module")
def fmu(tmp_path_factory) -> Path:
    return export("battery", BATTERY, tmp_path_factory.mktemp("fmu") / "battery.fmu")


@pytest.fixture(scope="module")
def twin():
    return build(load_scenario(BATTERY))


def battery_hours(twin, hours: int, *, q_set: bool = True) -> list[dict[str, np.ndarray]]:
    """Seeded battery inputs around the case's operating point; a setpoint in every other
    hour (NaN, the battery's own rule, in the others)."""
    rng = np.random.default_rng(1515)
    net, thermal = twin.net, twin.index["thermal"]
    out = []
    for k in range(hours):
        inp = {"p_load_mw": net.p_load_mw[None] * rng.uniform(0.2, 1.2),
               "gen_p_mw": (net.gens.p_max_mw * rng.random(net.n_gen))[None],
               "thermal_p_mw": net.gens.p_max_mw[thermal][None] * rng.random(),
               "p_loss_mw": np.array([rng.uniform(0.0, 0.2)]),
               "p_set_mw": np.array([rng.uniform(-0.6, 0.6) if k % 2 else np.nan])}
        if q_set:
            inp["q_set_mvar"] = np.array([rng.uniform(-0.3, 0.3) if k % 3 else np.nan])
        out.append(inp)
    return out


def started_slave(fmu: Path, folder: Path) -> TwinSlave:
    """The FMU's slave class itself (as pythonfmu's runtime makes it), initialised."""
    slave = TwinSlave(instance_name=folder.name, resources=str(Path(extract(str(fmu), str(folder)))
                                                            / "resources"))
    vr = {v.name: k for k, v in slave.vars.items()}
    slave.set_integer([vr["seed"], vr["start_hour"]], [SEED, START])
    slave.exit_initialization_mode()
    return slave


def native_battery(twin):
    comp = twin.components["battery"]
    comp.setup([START], [SEED])
    return comp


def native_row(comp, slave: TwinSlave) -> np.ndarray:
    out = comp.outputs()
    return np.concatenate([np.ravel(out[x.port.name]) for x in slave.output_ports])


def test_every_order_of_the_scalars_gives_the_same_hours(fmu, twin, tmp_path):
    whole, scalar = started_slave(fmu, tmp_path / "whole"), started_slave(fmu, tmp_path / "one")
    vr = {v.name: k for k, v in whole.vars.items()}
    ins = [(x.port.name, [vr[n] for n in x.variables]) for x in whole.input_ports]
    outs = [vr[n] for x in whole.output_ports for n in x.variables]
    comp = native_battery(twin)
    got_whole, got_scalar, native = [], [], []
    for k, inp in enumerate(battery_hours(twin, HOURS)):
        values = {name: np.ravel(inp[name]).tolist() for name, _ in ins}
        whole.set_real([v for _, vrs in ins for v in vrs],        # one call, the FMU's order
                       [x for name, _ in ins for x in values[name]])
        for name, vrs in reversed(ins):                           # then scalar by scalar, reversed
            for v, x in reversed(list(zip(vrs, values[name], strict=True))):
                scalar.set_real([v], [x])
        whole.do_step(k * STEP_S, STEP_S)
        scalar.do_step(k * STEP_S, STEP_S)
        got_whole.append(whole.get_real(outs))
        got_scalar.append([scalar.get_real([v])[0] for v in outs])
        comp.set_inputs(inp)
        comp.do_step(float(k), 1.0)
        native.append(native_row(comp, whole))
    assert np.ptp(np.array(native), axis=0).max() > 0                   # the hours differ
    np.testing.assert_array_equal(np.array(got_whole), np.array(native))     # bit for bit
    np.testing.assert_array_equal(np.array(got_scalar), np.array(native))


def test_a_port_all_nan_is_not_given_and_one_partly_nan_is_refused(fmu, twin, tmp_path):
    slave = started_slave(fmu, tmp_path / "nan")
    vr = {v.name: k for k, v in slave.vars.items()}
    comp = native_battery(twin)
    inp = battery_hours(twin, 1)[0]
    thermal = next(x for x in slave.input_ports if x.port.name == "thermal_p_mw")
    for x in slave.input_ports:
        value = np.full(x.size, np.nan) if x is thermal else np.ravel(inp[x.port.name])
        slave.set_real([vr[n] for n in x.variables], value.tolist())
    slave.do_step(0.0, STEP_S)
    comp.set_inputs({k: v for k, v in inp.items() if k != "thermal_p_mw"})
    comp.do_step(0.0, 1.0)        # without thermal output: the battery's rule counts none
    np.testing.assert_array_equal(slave.get_real([vr[n] for x in slave.output_ports
                                                  for n in x.variables]),
                                  native_row(comp, slave))
    slave.set_real([vr[thermal.variables[0]]], [1.0])          # one set, the other still NaN
    with pytest.raises(ValueError, match=rf"input thermal_p_mw: {thermal.variables[1]} are NaN "
                                         "while other scalars of the port are set"):
        slave.do_step(STEP_S, STEP_S)


def test_the_importer_sends_the_whole_row_or_the_given_ports(fmu, twin):
    """q_set_mvar not given in the first hours (the given ports only, the FMU keeps its start
    value: NaN, no request), then given (the whole row)."""
    fmu_comp = FmuComponent("battery", twin.net, path=str(fmu))
    comp = native_battery(twin)
    hours = battery_hours(twin, HOURS // 2, q_set=False) + battery_hours(twin, HOURS // 2)
    try:
        fmu_comp.setup([START], [SEED])
        for k, inp in enumerate(hours):
            for c in (fmu_comp, comp):
                c.set_inputs(inp)
                c.do_step(float(k), 1.0)
            got, want = fmu_comp.outputs(), comp.outputs()
            assert set(got) == set(want)
            for name, value in want.items():
                np.testing.assert_array_equal(got[name], value, err_msg=f"hour {k}: {name}")
        rows = fmu_comp._exchanges[0]._plans
        assert len(rows) == 2 and all(len(g) in (5, 6) for g in rows)   # both ways were taken
    finally:
        fmu_comp.close()
