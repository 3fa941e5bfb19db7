"""The plant as data (twin.wiring): the default plant, a component added by the scenario's plant
section alone, and the wiring mistakes a user can make, each one message with its key path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from twin.build import build
from twin.components.base import Component, Port
from twin.run import main
from twin.scenario import load_scenario, parse_scenario
from twin.wiring import DEFAULT_ORDER, default_connections, plant_problems

SCENARIOS = Path(__file__).parents[1] / "scenarios"


class LoadProbe(Component):
    """A component known only to this file: the feeder's load, and last hour's slack import."""

    ports = (Port("p_load_mw", "MW", "input", ("bus",)),
             Port("slack_p_mw", "MW", "input", ()),
             Port("p_total_mw", "MW", "output", ()),
             Port("slack_seen_mw", "MW", "output", ()))

    def __init__(self, name: str, *, scale: float = 1.0) -> None:
        super().__init__(name)
        self.scale = scale

    def _setup(self) -> None:
        b = self.n_scenarios
        self._out = {"p_total_mw": np.zeros(b), "slack_seen_mw": np.zeros(b)}

    def _step(self, t_h: float, dt_h: float) -> None:
        self._out = {"p_total_mw": self.scale * np.asarray(self._in["p_load_mw"]).sum(axis=1),
                     "slack_seen_mw": np.asarray(self._in["slack_p_mw"], float).copy()}


PROBE = {"components": {"probe": {"model": "tests.test_wiring:LoadProbe",
                                  "params": {"scale": 1.0}}},
         "connections": [{"from": "load.p_load_mw", "to": "probe.p_load_mw"},
                         {"from": "grid.slack_p_mw", "to": "probe.slack_p_mw",
                          "delayed": True}]}


def short(**extra):
    return {"network": "ieee33", "hours": 24, "seed": 3, **extra}


def run_hours(scenario, hours=24):
    twin = build(scenario)
    twin.setup()
    seen = []
    twin.run(hours, [lambda t, o: seen.append({n: dict(v) for n, v in o.items()})])
    return twin, seen


@pytest.mark.parametrize("path", sorted(p for p in SCENARIOS.glob("*.yaml")
                                         if "fmu" not in p.stem), ids=lambda p: p.stem)
def test_shipped_scenarios_have_a_sound_plant(path):
    """(battery_fmu_33 needs its FMU built: tests/test_fmu_import.py checks it with the FMU.)"""
    assert plant_problems(load_scenario(path)) == []


def test_the_default_plant_is_the_papers_order_and_wiring():
    twin = build(parse_scenario(short()))
    assert tuple(twin.scheduler.order) == DEFAULT_ORDER
    assert list(twin.scheduler.connections) == default_connections()
    assert len(default_connections()) == 41
    assert sum(c.delayed for c in default_connections()) == 13


def test_a_component_of_this_file_runs_from_the_plant_section_alone():
    """Added by the scenario only; it sees the hour's load and last hour's import, and the
    other components' results are those of the run without it, bit for bit."""
    with_probe, seen = run_hours(parse_scenario(short(plant=PROBE)))
    assert "probe" in with_probe.scheduler.order
    assert with_probe.scheduler.order.index("probe") > with_probe.scheduler.order.index("load")
    _, plain = run_hours(parse_scenario(short()))
    for hour, (a, b) in enumerate(zip(seen, plain, strict=True)):
        np.testing.assert_array_equal(a["probe"]["p_total_mw"], a["metrics"]["p_load_mw"])
        if hour:                                  # delayed: last hour's slack
            np.testing.assert_array_equal(a["probe"]["slack_seen_mw"],
                                          seen[hour - 1]["grid"]["slack_p_mw"])
        for name in DEFAULT_ORDER:
            for port, value in b[name].items():
                np.testing.assert_array_equal(a[name][port], value, err_msg=f"{name}.{port}")


def cli_problems(tmp_path, capsys, plant):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(short(plant=plant)))
    out = tmp_path / "out"
    rc = main([str(path), "--out", str(out), "--quiet", "--no-eval"])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists(), err             # nothing written
    return [line[4:] for line in err.splitlines() if line.startswith("  - ")]


def test_a_wrong_port_name_is_one_message_with_its_key_path(tmp_path, capsys):
    plant = {**PROBE, "connections": [PROBE["connections"][0],
                                      {"from": "grid.slack_pmw", "to": "probe.slack_p_mw",
                                       "delayed": True}]}
    (msg,) = cli_problems(tmp_path, capsys, plant)
    assert msg.startswith("plant.connections[1].from: 'grid' has no output 'slack_pmw'")
    assert "did you mean 'slack_p_mw'" in msg


def test_a_unit_mismatch_is_one_message_with_its_key_path(tmp_path, capsys):
    plant = {**PROBE, "connections": [{"from": "load.q_load_mvar", "to": "probe.p_load_mw"},
                                      PROBE["connections"][1]]}
    (msg,) = cli_problems(tmp_path, capsys, plant)
    assert msg.startswith("plant.connections[0]: units disagree in load.q_load_mvar -> "
                          "probe.p_load_mw: MVAr into MW")


def test_a_shape_mismatch_is_named(tmp_path, capsys):
    plant = {**PROBE, "connections": [{"from": "grid.p_loss_mw", "to": "probe.p_load_mw"},
                                      PROBE["connections"][1]]}
    (msg,) = cli_problems(tmp_path, capsys, plant)
    assert msg.startswith("plant.connections[0]: shapes disagree")


def test_a_same_hour_cycle_says_to_mark_one_delayed(tmp_path, capsys):
    plant = {"components": PROBE["components"],
             "connections": [{"from": "load.p_load_mw", "to": "probe.p_load_mw"},
                             {"from": "grid.slack_p_mw", "to": "probe.slack_p_mw"},
                             {"from": "probe.slack_seen_mw", "to": "thermal.p_request_mw"}]}
    msgs = cli_problems(tmp_path, capsys, plant)
    assert any("same-hour connections form a cycle" in m and "delayed: true" in m
               for m in msgs), msgs


def test_an_unknown_model_and_an_unknown_parameter_are_named(tmp_path, capsys):
    plant = {"components": {"store": {"model": "batery"},
                            "probe": {"model": "tests.test_wiring:LoadProbe",
                                      "params": {"scael": 2.0}}}}
    msgs = cli_problems(tmp_path, capsys, plant)
    assert any(m.startswith("plant.components.store.model: unknown component model 'batery' "
                            "(did you mean 'battery'?)") for m in msgs), msgs
    assert any(m.startswith("plant.components.probe.params.scael: unknown key") for m in msgs)


def test_a_model_name_is_never_evaluated(tmp_path, capsys):
    plant = {"components": {"x": {"model": "__import__('os').system('false'):X"}}}
    (msg,) = cli_problems(tmp_path, capsys, plant)
    assert msg.startswith("plant.components.x.model:") and "is not 'module:Class'" in msg
