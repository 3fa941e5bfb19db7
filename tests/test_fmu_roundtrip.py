"""The round trip: each component twin exports (python -m twin.fmu export), imported again as a
plant component of model fmu in place of the native one, gives the native component's run in
every recorded column, bit for bit (the issue asks 1e-12). The default suite runs a month per
kind; ``-m slow`` runs the year."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("pythonfmu")
pytest.importorskip("fmpy")

from twin.build import build  # noqa: E402
from twin.fmu.export import export  # noqa: E402
from twin.recorder import Recorder  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

SCENARIOS = Path(__file__).parents[1] / "scenarios"
TABLES = ["metrics", "buses", "generators", "renewables", "devices"]
KINDS = {"wind": "year_33", "solar": "year_33", "load": "year_33", "thermal": "year_33",
         "battery": "battery_33", "grid": "year_33"}
BATTERY_DEVICE = {"observe": ["soc", "e_mwh", "p_lo_mw", "p_hi_mw", "at_bus"],
                  "settable": ["p_set_mw", "q_set_mvar"]}


def swapped(kind: str, fmu: Path, tmp_path: Path) -> Path:
    """The kind's scenario with its ``kind`` role played by the FMU (no ports given: the FMU's
    own annotation says them)."""
    data = yaml.safe_load((SCENARIOS / f"{KINDS[kind]}.yaml").read_text())
    plant = data.setdefault("plant", {})
    comps = plant.setdefault("components", {})
    params = {"path": str(fmu)}
    if kind == "battery":
        params["device"] = BATTERY_DEVICE
    comps[kind] = {"model": "fmu", "params": params}
    path = tmp_path / f"{kind}_fmu.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def record(path: Path, hours: int) -> dict:
    with build(load_scenario(path, hours=hours)) as twin:
        twin.setup()
        rec = Recorder(twin, TABLES, hours)
        twin.run(hours, [rec])
        return {t: rec.table(t) for t in TABLES}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("exported")
    return {kind: export(kind, SCENARIOS / f"{name}.yaml", out / f"{kind}.fmu")
            for kind, name in KINDS.items()}


@pytest.mark.parametrize("hours", [720, pytest.param(8760, marks=pytest.mark.slow)])
@pytest.mark.parametrize("kind", list(KINDS))
def test_an_exported_component_imported_again_gives_the_native_run(exported, kind, hours,
                                                                   tmp_path):
    native = record(SCENARIOS / f"{KINDS[kind]}.yaml", hours)
    via_fmu = record(swapped(kind, exported[kind], tmp_path), hours)
    for name in TABLES:
        assert list(native[name].columns) == list(via_fmu[name].columns), name
        for col in native[name]:
            a, b = native[name][col].to_numpy(), via_fmu[name][col].to_numpy()
            if a.dtype.kind in "fc" or b.dtype.kind in "fc":
                np.testing.assert_allclose(b.astype(float), a.astype(float), rtol=0, atol=1e-12,
                                           err_msg=f"{kind}: {name}.{col}")
            else:
                np.testing.assert_array_equal(a, b, err_msg=f"{kind}: {name}.{col}")
