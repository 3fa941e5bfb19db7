"""Every bad input gets one clear message; results stay in their folder; resume explains itself.

One test (or a few) per class of what a new user's and an adversary's files did to twin:
YAML that is not plain data, scenario names that are paths, a user's folders in the
results folder, silently wrong results, tracebacks and vague messages.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from twin.controllers.nominal import NominalController
from twin.errors import CaseError
from twin.grid import load_case, load_system
from twin.grid.cases import case_path
from twin.results import LOCK_NAME, MARKER, ResultsError, ResultsFolder
from twin.scenario import ScenarioError, load_scenario, parse_scenario

ROOT = Path(__file__).parents[1]
SCENARIOS = ROOT / "scenarios"
CASE33 = case_path("case33bw").read_text()
SYSTEM33 = (ROOT / "twin/data/systems/ieee33.yaml").read_text()
SHORT = "network: ieee33\nhours: 6\nstart_hour: 4000\noutputs: {format: csv, checkpoint_every_h: 2}\n"


def scenario_file(tmp_path, text, name="s.yaml"):
    p = tmp_path / name
    p.write_text(text) if isinstance(text, str) else p.write_bytes(text)
    return p


def problems_of(path, **kw) -> list[str]:
    with pytest.raises(ScenarioError) as err:
        load_scenario(path, **kw)
    return err.value.problems


def run_quiet(path, out, *extra):
    from twin.run import main
    return main([str(path), "--out", str(out), "--quiet", "--no-eval", "--no-plots", *extra])


# -- YAML is plain, bounded data --------------------------------------------------------------
def test_duplicate_keys_are_refused_with_both_lines(tmp_path):
    p = scenario_file(tmp_path, "network: ieee33\nhours: 24\nseed: 1\nhours: 48\n")
    (msg,) = problems_of(p)
    assert "line 4" in msg and "key 'hours' given twice (first at line 2)" in msg
    assert SYSTEM33.count("\nbase_kv:") == 1
    (tmp_path / "sys.yaml").write_text(SYSTEM33.replace("\nbase_mva:", "\nbase_kv: 11\nbase_mva:"))
    with pytest.raises(CaseError, match=r"sys\.yaml, line 19: malformed YAML: key "
                                        r"'base_kv' given twice \(first at line 17\)"):
        load_system(tmp_path / "sys.yaml")
    # a duplicate inside a generator's mapping too
    (tmp_path / "sys.yaml").write_text(SYSTEM33.replace("generators:\n", "generators:\n"
                                       "  - {name: X, kind: pv, bus: 5, p_max_mw: 1, bus: 6}\n", 1))
    with pytest.raises(CaseError, match="key 'bus' given twice"):
        load_system(tmp_path / "sys.yaml")


def test_bytes_that_are_not_utf8_name_the_line(tmp_path):
    p = scenario_file(tmp_path, b"network: ieee33\ndescription: caf\xe9\n")
    (msg,) = problems_of(p)
    assert "byte 0xe9 is not UTF-8" in msg and "line 2, column 17" in msg
    (tmp_path / "sys.yaml").write_bytes(b"system: x\n# \xff\xfe\ncase: case33bw\n")
    with pytest.raises(CaseError, match=r"sys\.yaml, line 2: byte 0xff is not UTF-8"):
        load_system(tmp_path / "sys.yaml")


BOMB = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join([f'*{chr(97 + i)}'] * 10)}]\n" for i in range(9))


def test_alias_bomb_deep_nesting_and_size_are_refused_at_once(tmp_path):
    (msg,) = problems_of(scenario_file(tmp_path, "network: ieee33\n" + BOMB))
    assert "expands to more than 100000 values" in msg
    (msg,) = problems_of(scenario_file(tmp_path, "network: ieee33\nx: " + "[" * 500 + "]" * 500))
    assert "nested more than 64 levels" in msg
    (msg,) = problems_of(scenario_file(tmp_path, "network: ieee33\n#" + "x" * (2 << 20)))
    assert "larger than 1024 KiB" in msg
    (msg,) = problems_of(scenario_file(tmp_path, "network: ieee33\nx: &x [*x]\n"))
    assert "refers to the node that contains it" in msg
    (tmp_path / "sys.yaml").write_text("system: x\ncase: case33bw\n" + BOMB)
    with pytest.raises(CaseError, match="expands to more than"):
        load_system(tmp_path / "sys.yaml")


def test_memory_and_time_stay_bounded_for_hostile_files_under_10_mb(tmp_path):
    """Alias bombs, deep nesting and long files, scenario, system and case: < 20 s, < 1 GB each.

    The time bound guards against blow-ups, not for speed (that is a benchmark's job): the old
    reader took 7 s on a 40 kB expression (quadratic) and never finished ``9^9^9^9^9``, while
    these files take 0.1-3 s each; 20 s leaves room for a loaded CI machine (5.6 s seen once)."""
    files = {
        "bomb.yaml": "network: ieee33\n" + BOMB,
        "deep.yaml": "network: ieee33\nx: " + "[" * 400_000 + "]" * 400_000 + "\n",
        "deep_big.yaml": "network: ieee33\nx: " + "{a: " * 1_900_000 + "1" + "}" * 1_900_000,
        "sys_bomb.yaml": "system: x\ncase: case33bw\n" + BOMB,
        "deep.m": CASE33 + "\nx = " + "(" * 4_500_000 + "1" + ")" * 4_500_000 + ";\n",
        "deep_small.m": CASE33 + "\nx = " + "(" * 4000 + "1" + ")" * 4000 + ";\n",
        "long.m": CASE33 + "\nx = " + "+".join(["1"] * 3_000_000) + ";\n",
    }
    start = CASE33.index("mpc.bus = [") + len("mpc.bus = [\n")
    end = CASE33.index("];", start)
    rows = CASE33[start:end]
    files["huge_table.m"] = CASE33[:start] + rows * (9_500_000 // len(rows)) + CASE33[end:]
    files["3mb_table.m"] = CASE33[:start] + rows * (3_500_000 // len(rows)) + CASE33[end:]
    for name, text in files.items():
        assert len(text.encode()) < 10_000_000
        (tmp_path / name).write_text(text)
    script = """
import json, sys, time
from twin.errors import TwinError
from twin.grid import load_case
from twin.scenario import load_scenario
out = {}
for name in sys.argv[1:]:
    t0 = time.perf_counter()
    try:
        (load_case if name.startswith("sys") or name.endswith(".m") else load_scenario)(name)
        what = "accepted"
    except TwinError as exc:
        what = type(exc).__name__ + ": " + str(exc)[:200]
    out[name] = [time.perf_counter() - t0, what]
# the peak resident memory of this process: VmHWM (ru_maxrss would carry over the pytest
# parent's across fork and exec)
status = open("/proc/self/status").read()
out["maxrss_kb"] = int(status.split("VmHWM:")[1].split()[0])
print(json.dumps(out))
"""
    res = subprocess.run([sys.executable, "-c", script, *files], cwd=tmp_path, text=True,
                         capture_output=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    print(json.dumps(out, indent=1))                    # the measurement, for -s
    assert out.pop("maxrss_kb") < 1_000_000            # peak resident memory < 1 GB
    for name, (seconds, what) in out.items():
        assert seconds < 20.0, (name, seconds, what)
        assert what.startswith(("ScenarioError", "CaseError", "TopologyError")), (name, what)


# -- a scenario's name is a plain name ------------------------------------------------------
@pytest.mark.parametrize("name", ["../../x", "/abs/path", "a/b", "..", ".hidden", "x" * 300,
                                  "a\\b", "a\x00b"])
def test_a_scenario_name_is_never_a_path(tmp_path, name):
    p = scenario_file(tmp_path, f"network: ieee33\nname: {json.dumps(name)}\n")
    (msg,) = problems_of(p)
    assert msg.startswith("name: ")
    assert "plain name" in msg or "at most 64 characters" in msg


def test_without_out_results_go_to_results_slash_name_under_the_working_folder(tmp_path):
    from twin.run import main
    p = scenario_file(tmp_path, SHORT + "name: mine\n")
    work = tmp_path / "work"
    work.mkdir()
    cwd = os.getcwd()
    os.chdir(work)
    try:
        assert main([str(p), "--quiet", "--no-eval", "--no-plots"]) == 0
    finally:
        os.chdir(cwd)
    assert (work / "results" / "mine" / "summary.json").is_file()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.yaml", "work"]


# -- twin deletes only what it created ----------------------------------------------------------
def test_nothing_twin_did_not_create_is_ever_removed(tmp_path):
    p = scenario_file(tmp_path, SHORT)
    out = tmp_path / "out"
    out.mkdir()
    mine = {tmp_path / "beside.txt": "beside", out / "inside.txt": "inside",
            out / "notes" / "n.txt": "notes"}
    for f, text in mine.items():
        f.parent.mkdir(exist_ok=True)
        f.write_text(text)
    assert run_quiet(p, out) == 0
    for f, text in mine.items():
        assert f.read_text() == text
    assert not (out / "checkpoint").exists() and not (out / LOCK_NAME).exists()
    # a folder of a checkpoint's name that is the user's stops the run before any hour
    for name in ("checkpoint", "checkpoint.old", "checkpoint.tmp"):
        (out / name).mkdir()
        (out / name / "thesis.tex").write_text("mine")
        with pytest.raises(ResultsError, match=rf"{name} exists and was not written by twin"):
            from twin.run import run_scenario
            run_scenario(load_scenario(p), out, progress=False, evaluate=False, plots=False)
        assert (out / name / "thesis.tex").read_text() == "mine"
        assert run_quiet(p, out) == 2
        assert (out / name / "thesis.tex").read_text() == "mine"
        (out / name / "thesis.tex").unlink()
        (out / name).rmdir()


def test_a_users_file_put_into_twins_checkpoint_folder_survives(tmp_path):
    from twin.checkpoint import remove_checkpoints, save_state
    ck = tmp_path / "checkpoint"
    save_state(ck, {"x": 1}, keep_previous=True)
    save_state(ck, {"x": 2}, keep_previous=True)
    assert (ck / MARKER).is_file() and (tmp_path / "checkpoint.old" / MARKER).is_file()
    (ck / "mine.txt").write_text("mine")
    remove_checkpoints(ck)
    assert (ck / "mine.txt").read_text() == "mine"
    assert not (tmp_path / "checkpoint.old").exists()


# -- the folder is locked, checked writable, before computing ---------------------------------
def test_a_second_run_into_the_same_folder_fails_at_once_naming_the_other(tmp_path, capsys):
    p = scenario_file(tmp_path, SHORT)
    out = tmp_path / "out"
    with ResultsFolder(out):
        assert run_quiet(p, out) == 2
        err = capsys.readouterr().err
        assert "in use by another twin run" in err and f"pid {os.getpid()}" in err
        assert not (out / "metrics.csv").exists()
    assert run_quiet(p, out) == 0 and not (out / LOCK_NAME).exists()


def test_an_unusable_results_folder_is_found_before_computing(tmp_path, capsys):
    p = scenario_file(tmp_path, SHORT)
    (tmp_path / "file").write_text("a file, not a folder")
    assert run_quiet(p, tmp_path / "file") == 2
    assert "a file of that name is in the way" in capsys.readouterr().err
    assert run_quiet(p, tmp_path / "file" / "sub") == 2
    assert "cannot create the results folder" in capsys.readouterr().err
    # a folder the process may not write into (as root, chmod cannot show it: the refusal
    # is simulated where the lock file is created)
    import twin.results

    def refused(path, *a, **k):
        raise PermissionError(13, "Permission denied", str(path))
    real_open = twin.results.os.open
    twin.results.os.open = refused
    try:
        assert run_quiet(p, tmp_path / "denied") == 2
    finally:
        twin.results.os.open = real_open
    assert "results folder" in (err := capsys.readouterr().err) and "not writable: Permission " \
           "denied" in err
    assert not (tmp_path / "denied" / "metrics.csv").exists()
    if os.geteuid() != 0:                       # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        assert run_quiet(p, ro) == 2
        assert "not writable" in capsys.readouterr().err


# -- silently wrong: now a message, or the documented result ----------------------------------
def test_silently_wrong_scenarios_are_refused_or_said(tmp_path, capsys):
    msgs = problems_of(scenario_file(tmp_path, SHORT + "reward: {w_vol: .nan, w_rer: .inf}\n"))
    assert "reward.w_vol: expected a finite number, got nan" in msgs
    assert "reward.w_rer: expected a finite number, got inf" in msgs
    # a fault after the end of the run (one shortened by --hours, say) is valid: it does not
    # happen, and the run says so, on the terminal and in the summary
    p = scenario_file(tmp_path, SHORT + "faults: [{generator: T1, start_h: 60}]\n")
    assert run_quiet(p, tmp_path / "out") == 0
    said = "faults[0]: T1 fails at 60 h, after the run ends (hours: 6); this fault does not happen"
    assert f"note: {said}" in capsys.readouterr().err
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["notes"] == [said] and summary["events"] == []


def test_controller_flag_of_the_same_name_keeps_the_scenarios_parameters(tmp_path):
    p = scenario_file(tmp_path, "network: ieee33\ncontroller: {name: gwo, params: {n_pop: 5}}\n")
    same = load_scenario(p, cli={"controller.name": ("--controller", "gwo")})
    assert dict(same.controller.params) == {"n_pop": 5}
    other = load_scenario(p, cli={"controller.name": ("--controller", "nominal")})
    assert other.controller.name == "nominal" and dict(other.controller.params) == {}


def test_a_controller_checkpoint_path_is_read_against_the_scenario(tmp_path):
    p = scenario_file(tmp_path, "network: ieee33\ncontroller: {name: ddpg, params: "
                                "{checkpoint: policies/mine.safetensors}}\n")
    with pytest.raises(ScenarioError) as err:
        from twin.build import build
        build(load_scenario(p))
    assert str(tmp_path / "policies" / "mine.safetensors") in str(err.value)
    sc = load_scenario(SCENARIOS / "year_118.yaml")
    assert sc.controller.params["checkpoint"] == "ieee118"          # a shipped name stays
    # --controller ddpg on a ddpg scenario keeps its checkpoint (it used the shipped policy)
    again = load_scenario(p, cli={"controller.name": ("--controller", "ddpg")})
    assert again.controller.params["checkpoint"] == str(tmp_path / "policies/mine.safetensors")


def test_case_files_that_ran_with_wrong_physics_are_refused(tmp_path):
    from tests.test_bad_input import replace_row
    slack2 = CASE33.replace("mpc.gen = [\n", "mpc.gen = [\n\t1\t0\t0\t10\t-10\t1.05\t100\t1\t10\t0"
                                             "\t0\t0\t0\t0\t0\t0\t0\t0\t0\t0\t0;\n")
    (tmp_path / "slack2.m").write_text(slack2)
    with pytest.raises(CaseError, match=r"table gen, row 2: a second in-service generator at "
                                        r"the slack bus \(row 1"):
        load_case(tmp_path / "slack2.m")
    neg = replace_row(CASE33, "branch", 4, "\t4\t5\t-0.3811\t0.1941\t0\t0\t0\t0\t0\t0\t1\t-360\t360;")
    (tmp_path / "neg.m").write_text(neg)
    with pytest.raises(CaseError, match=r"table branch, row 4: BR_R = -[\d.]+: a branch's resistance"):
        load_case(tmp_path / "neg.m")
    with pytest.raises(CaseError, match="base_mva must be a positive number"):
        load_case("case33bw", base_mva=-100)
    from twin.grid.__main__ import main
    assert main(["case33bw", "--base-mva", "-100"]) == 2


# -- tracebacks and vague messages: one clear message ----------------------------------------
def test_validation_reports_every_problem_in_one_pass(tmp_path):
    msgs = problems_of(scenario_file(tmp_path, """
network: ieee33
hours: 100000000000
name: a/b
controller: {name: gwo, params: {n_pop: five, n_popp: 3}}
wind: {weibull_k: -1.0}
thermal: {ramp_fraction: 2.0}
evaluation: {episode_hours: 9000, seed: -1}
faults: [{generator: T9, start_h: 1}]
"""))
    for fragment in ("hours: must be in 1..87600", "name: must be a plain name",
                     "controller.params.n_pop: expected an integer, got 'five'",
                     "controller.params.n_popp: unknown key (did you mean 'n_pop'?)",
                     "thermal.ramp_fraction: must be in (0, 1], got 2.0",
                     "evaluation.episode_hours: must be in 1..8760",
                     "evaluation.seed: must be in 0..", "faults[0].generator: no generator 'T9'",
                     "wind: "):
        assert any(fragment in m for m in msgs), (fragment, msgs)


def test_cli_values_are_blamed_on_their_flag(tmp_path, capsys):
    from twin.compare import main as compare
    p = scenario_file(tmp_path, "network: ieee33\nhours: 24\n")
    msgs = problems_of(p, cli={"hours": ("--hours", 0), "controller.name": ("--controller", ":")})
    assert "--hours: must be in 1..87600, got 0" in msgs
    assert any(m.startswith("--controller: ':' is not 'module:Class'") for m in msgs)
    assert compare([str(p), "--episode-hours", "9000", "--controllers", "nominal",
                    "--out", str(tmp_path / "c")]) == 2
    assert "--episode-hours: must be in 1..8760, got 9000" in capsys.readouterr().err
    assert compare([str(p), "--controllers", "nominal,nominl", "--out", str(tmp_path / "c")]) == 2
    assert "--controllers[1].name: unknown controller 'nominl'" in capsys.readouterr().err


def test_comparison_controllers_are_checked_by_compare_only(tmp_path, capsys):
    from twin.compare import main as compare
    p = scenario_file(tmp_path, "network: ieee33\ncomparison: {controllers: [nominal, nope]}\n")
    assert load_scenario(p).comparison.controllers[1].name == "nope"
    assert compare([str(p), "--out", str(tmp_path / "c"), "--quiet"]) == 2
    assert "comparison.controllers[1].name: unknown controller 'nope'" in capsys.readouterr().err


def test_a_base_install_without_torch_runs_year_33_under_nominal(tmp_path):
    """One process without torch: the nominal run, then the ddpg one refused (each main's
    status printed in turn)."""
    script = ("import sys; sys.modules['torch'] = None; sys.modules['safetensors'] = None\n"
              "from twin.run import main\n"
              "*base, out_a, out_b = sys.argv[1:]\n"
              "print(main([*base, out_a]))\n"
              "print(main([*base, out_b, '--controller', 'ddpg']))\n")
    args = [str(SCENARIOS / "year_33.yaml"), "--hours", "3", "--quiet", "--no-eval",
            "--no-plots", "--out"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-c", script, *args, str(tmp_path / "a"),
                          str(tmp_path / "b")], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[-2:] == ["0", "2"], res.stdout + res.stderr
    assert (tmp_path / "a" / "summary.json").is_file() and not (tmp_path / "b").exists()
    assert "--controller: controller 'ddpg' needs the package 'torch'" in res.stderr
    assert "pip install" in res.stderr and "Traceback" not in res.stderr


def test_ctrl_c_while_the_scenario_loads_exits_130(tmp_path, monkeypatch, capsys):
    import twin.run as twin_run

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(twin_run, "load_scenario", interrupted)
    assert twin_run.main([str(tmp_path / "s.yaml")]) == 130
    assert "no checkpoint was saved yet" in capsys.readouterr().err


class FailsAtHour0(NominalController):
    def act(self, obs):
        raise RuntimeError("no setpoint at all")


def test_a_controller_failing_at_hour_0_is_named_not_a_reshape_error(tmp_path):
    from twin.run import RunError, run_scenario
    sc = parse_scenario({"network": "ieee33", "hours": 4, "outputs": {"format": "csv"},
                         "controller": "tests.test_safe_by_construction:FailsAtHour0"})
    with pytest.raises(RunError, match="no setpoint at all; the 0 hours before it"):
        run_scenario(sc, tmp_path, progress=False, evaluate=False, plots=False)


# -- resume explains itself --------------------------------------------------------------------
def _interrupted_run(tmp_path, text=SHORT, stop_at=5):
    """A run stopped at ``stop_at`` h with checkpoints every 2 h: checkpoint (4 h), .old (2 h)."""
    import twin.run as twin_run
    p = scenario_file(tmp_path, text)
    out = tmp_path / "out"
    original = twin_run.Recorder.__call__

    def boom(self, t_h, outputs):
        if t_h >= stop_at:
            raise KeyboardInterrupt
        original(self, t_h, outputs)
    twin_run.Recorder.__call__ = boom
    try:
        with pytest.raises(KeyboardInterrupt):
            twin_run.run_scenario(load_scenario(p), out, progress=False, evaluate=False,
                                  plots=False)
    finally:
        twin_run.Recorder.__call__ = original
    return p, out


@pytest.mark.parametrize("damage", ["truncate_json", "empty_npz", "truncate_npz"])
def test_a_damaged_checkpoint_names_the_file_and_falls_back(tmp_path, damage, capsys):
    import pandas as pd
    p, out = _interrupted_run(tmp_path)
    ck = out / "checkpoint"
    f = ck / ("state.json" if damage == "truncate_json" else "arrays.npz")
    data = f.read_bytes()
    f.write_bytes(b"" if damage == "empty_npz" else data[:len(data) // 2])
    assert run_quiet(p, out, "--resume") == 0
    err = capsys.readouterr().err
    assert f"{f}: truncated or corrupt" in err and "using the previous checkpoint" in err
    assert "resuming" in err and "at hour 2 of 6" in err
    assert run_quiet(p, tmp_path / "full") == 0
    pd.testing.assert_frame_equal(pd.read_csv(out / "metrics.csv"),
                                  pd.read_csv(tmp_path / "full" / "metrics.csv"))
    # both copies damaged: a message naming both, exit 1, nothing removed
    (tmp_path / "two").mkdir()
    p, out = _interrupted_run(tmp_path / "two")
    for name in ("checkpoint", "checkpoint.old"):
        (out / name / "state.json").write_text("{")
    assert run_quiet(p, out, "--resume") == 1
    err = capsys.readouterr().err
    assert str(out / "checkpoint" / "state.json") in err
    assert str(out / "checkpoint.old" / "state.json") in err
    assert (out / "checkpoint").is_dir()


def test_resume_with_changed_options_names_the_keys(tmp_path, capsys):
    p, out = _interrupted_run(tmp_path)
    p.write_text(SHORT.replace("{format: csv", "{tables: [metrics], format: csv")
                 + "seed: 4\n")
    assert run_quiet(p, out, "--resume") == 1
    err = capsys.readouterr().err
    assert "outputs.tables:" in err and "seed: 0 in the checkpoint, 4 now" in err
    assert "KeyError" not in err


# -- a case file is data, wherever it is named from --------------------------------------------
VARIANTS = {
    "chain_on_table": "mpc.bus(:, PD) = mpc.bus(:, PD).T.__class__;",
    "fullwidth_name": "x = ().__ｃlass__;",          # NFKC-normalised to __class__ by Python
    "import_call": "x = __import__('os');",
    "eval_name": "x = eval(1);",
    "getattr_name": "x = getattr(pi, 'real');",
    "starred": "x = abs(*[1]);",
    "fstring": "x = f'{pi}';",
    "conditional": "x = 1 if pi else 2;",
    "compare_chain": "x = (1 < 2) + pi;",
    "power_of_attribute": "x = 2 ^ pi.real;",
}


@pytest.mark.parametrize("kind", sorted(VARIANTS))
def test_more_hostile_conversion_statements_are_refused(tmp_path, kind):
    (tmp_path / "v.m").write_text(CASE33 + "\n" + VARIANTS[kind] + "\n")
    with pytest.raises(CaseError, match=r"v\.m, line \d+"):
        load_case(tmp_path / "v.m")


def test_a_hostile_case_behind_a_rejected_scenario_runs_nothing(tmp_path):
    mark = tmp_path / "pwned"
    chain = ["sc = ().__class__.__base__.__subclasses__();", "k = 0;",
             f"x = sc[k].__init__.__globals__['system']('touch {mark}');"]
    (tmp_path / "evil.m").write_text(CASE33 + "\n" + "\n".join(chain) + "\n")
    (tmp_path / "sys.yaml").write_text("system: evil\ncase: evil.m\n")
    p = scenario_file(tmp_path, "network: sys.yaml\nhours: nope\ncontroller: nominl\n")
    msgs = problems_of(p)
    assert any(m.startswith("network: ") and "evil.m" in m for m in msgs)
    assert any(m.startswith("hours: ") for m in msgs) and len(msgs) == 3
    from twin.grid.__main__ import main
    assert main([str(tmp_path / "evil.m")]) == 2
    assert not mark.exists()
