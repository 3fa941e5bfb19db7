"""Scenario files as a new user writes them: every problem reported at once, exit status 2, nothing written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from twin.scenario import ScenarioError, load_scenario, parse_scenario

SCENARIOS = Path(__file__).parents[1] / "scenarios"


@pytest.mark.parametrize("name", ["year_33", "year_69", "year_118", "replay_118", "short_33"])
def test_shipped_scenarios_are_valid(name):
    sc = load_scenario(SCENARIOS / f"{name}.yaml")
    assert sc.name == name
    from twin.build import build
    build(sc)


def test_every_problem_is_listed_with_its_key_path(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("""
network: ieee33
hours: twelve
sed: 4
controller: {name: nominl}
wind: {model: weibull, weibull_k: two, hub_height_m: 80}
solar: {model: sunny}
thermal: {min_up_h: 2.5}
faults:
  - {generator: T9, start_h: 3, duration_h: 2}
outputs: {tables: [metrics, voltages]}
""")
    with pytest.raises(ScenarioError) as err:
        load_scenario(bad)
    msg = str(err.value)
    for fragment in ("hours: expected an integer, got 'twelve'",
                     "sed: unknown key (did you mean 'seed'?)",
                     "wind.weibull_k: expected a number or a list of numbers, got 'two'",
                     "wind.hub_height_m: unknown key",
                     "solar.model: unknown model 'sunny'",
                     "thermal.min_up_h: expected an integer, got 2.5"):
        assert fragment in msg, fragment
    # the references are checked too, though other values have the wrong type
    assert "controller.name: unknown controller 'nominl' (did you mean 'nominal'?)" in msg
    assert "faults[0].generator: no generator 'T9' in ieee33" in msg
    # and the ranges in the same pass: no second round of problems once the types are fixed
    assert "outputs.tables[1]: unknown table 'voltages'" in msg
    assert len(err.value.problems) == 9
    # once the types are right, the cross-checks against the network and registry run
    bad.write_text("""
network: ieee33
controller: {name: nominl}
faults:
  - {generator: T9, start_h: 3, duration_h: 2}
  - {generator: W1, start_h: -1, duration_h: 0}
outputs: {tables: [metrics, voltages]}
""")
    with pytest.raises(ScenarioError) as err:
        load_scenario(bad)
    msg = str(err.value)
    for fragment in ("controller.name: unknown controller 'nominl' (did you mean 'nominal'?)",
                     "faults[0].generator: no generator 'T9' in ieee33; generators: T1, T2, W1",
                     "faults[1].start_h: must be >= 0", "faults[1].duration_h: must be >= 1",
                     "outputs.tables[1]: unknown table 'voltages'"):
        assert fragment in msg, fragment


def test_component_parameters_are_checked_by_their_constructor():
    with pytest.raises(ScenarioError) as err:
        from twin.build import build
        build(parse_scenario({"network": "ieee33", "wind": {"weibull_k": -1.0},
                              "solar": {"latitude_deg": 123.0}}))
    msg = str(err.value)
    assert "wind:" in msg and "weibull_k" in msg
    assert "solar:" in msg and "latitude_deg" in msg


def test_malformed_yaml_names_the_line(tmp_path):
    bad = tmp_path / "broken.yaml"
    bad.write_text("network: ieee33\nhours: [1, 2\nseed: 3\n")
    with pytest.raises(ScenarioError, match=r"not valid YAML at line \d+"):
        load_scenario(bad)


def test_missing_network_file_and_negative_rating(tmp_path):
    sc = tmp_path / "s.yaml"
    sc.write_text("network: grids/nowhere.yaml\n")
    with pytest.raises(ScenarioError, match="network: 'grids/nowhere.yaml' is neither"):
        load_scenario(sc)
    system = (Path(__file__).parents[1] / "twin/data/systems/ieee33.yaml").read_text()
    assert "min_mva: 1.0" in system
    (tmp_path / "neg.yaml").write_text(system.replace("min_mva: 1.0", "min_mva: -1.0")
                                       .replace("case: case33bw", "case: case33bw"))
    sc.write_text("network: neg.yaml\n")
    with pytest.raises(ScenarioError, match="network: .*min_mva"):
        load_scenario(sc)


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "twin.run", *args], capture_output=True,
                          text=True, cwd=cwd)


def test_cli_bad_scenario_exits_2_and_writes_nothing(tmp_path, monkeypatch, capsys):
    """The command's exit status once in a process of its own; the other cases call its
    ``main`` here (the status the command exits with), in the same directory."""
    from twin.run import main

    def in_process(*args):
        capsys.readouterr()
        code = main(list(args))
        return code, capsys.readouterr().err

    bad = tmp_path / "bad.yaml"
    bad.write_text("network: ieee33\nhours: 24\ncontroller: nominl\nfaults:\n"
                   "  - {generator: X1, start_h: 1}\nspeed: fast\n")
    res = _cli(str(bad), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert res.returncode == 2
    assert "speed: unknown key" in res.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "results").exists()
    monkeypatch.chdir(tmp_path)
    bad.write_text("network: ieee33\nhours: 24\ncontroller: nominl\nfaults:\n"
                   "  - {generator: X1, start_h: 1}\n")
    code, err = in_process(str(bad), "--out", str(tmp_path / "out"))
    assert code == 2
    assert "2 problems" in err and "nominl" in err and "X1" in err
    assert not (tmp_path / "out").exists()
    code, err = in_process(str(tmp_path / "absent.yaml"))
    assert code == 2 and "scenario file not found" in err
    code, err = in_process(str(bad), "--controller", "no.such:Thing")
    assert code == 2 and "cannot import" in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "results").exists()


def test_cli_short_run_writes_the_results_folder(short_cli_runs):
    """30 hours of short_33 by ``python -m twin.run`` in a fresh process, from an empty
    directory (the run of ``short_cli_runs`` as a user starts it, no flags)."""
    out = short_cli_runs["beside"]
    import json

    import pandas as pd
    names = {p.name for p in out.iterdir()}
    assert {"metrics.csv", "buses.csv", "generators.csv", "renewables.csv", "summary.json",
            "events.csv", "voltage_heatmap.png", "daily_renewables.png", "generation_mix.png",
            "violations.png", "voltage_profile.png"} <= names
    assert not any(n.startswith(".") or n == "checkpoint" for n in names)
    s = json.loads((out / "summary.json").read_text())
    assert s["hours"] == 30 and s["seeds"] == [3]
    assert s["versions"]["numpy"] and s["versions"]["simpy"]
    assert set(s["evaluation"]) >= {"score", "alpha_vol_percent", "alpha_rer_percent"}
    m = pd.read_csv(out / "metrics.csv")
    assert len(m) == 30 and abs(m.reward.sum() - s["run"]["score"]) < 1e-6
