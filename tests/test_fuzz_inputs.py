"""Property-based tests of the three readers of files from elsewhere: scenario, system YAML, MATPOWER.

Thousands of generated and mutated inputs: each is either accepted, and then
valid, or refused with a :class:`~twin.errors.TwinError` (a message) — never
another exception, never a hang (each example has a deadline), and never a
file written anywhere (the test's folder holds only the input afterwards).
Derandomized, so CI runs the same examples every time; no example database
is written.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from twin.errors import TwinError
from twin.grid import load_case, load_system
from twin.grid.cases import case_path
from twin.scenario import MAX_HOURS, Scenario, load_scenario

ROOT = Path(__file__).parents[1]
SCENARIO_TEXT = (ROOT / "scenarios" / "short_33.yaml").read_text()
SYSTEM_TEXT = (ROOT / "twin/data/systems/ieee33.yaml").read_text()
CASE_TEXT = case_path("case33bw").read_text()


def fuzz(examples: int):
    """Settings of one property: ``examples`` inputs, 5 s at most each, the same inputs every run."""
    return settings(max_examples=examples, deadline=5000, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck), print_blob=False)

# -- strategies -------------------------------------------------------------------------------
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 12, 10 ** 12),
                    st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=12), st.sampled_from(
                        ["ieee33", "nominal", "T1", "W2", "../x", "/etc", "a" * 80, ":",
                         "no.such:Thing", "twin.controllers.nominal:NominalController", "ddpg",
                         "metrics", "csv", "weibull", "replay", "x.yaml", "case33bw"]))
KEYS = st.sampled_from(
    ["network", "name", "hours", "seed", "start_hour", "scenarios", "controller", "load",
     "wind", "solar", "thermal", "costs", "reward", "power_flow", "faults", "evaluation",
     "comparison", "outputs", "model", "params", "generator", "start_h", "duration_h",
     "weibull_k", "n_pop", "tables", "format", "w_vol", "min_up_h", "method", "checkpoint",
     "latitude_deg", "episodes", "episode_hours", "kind", "bus", "p_max_mw", "q_min_mvar",
     "s_factor", "vm_pu", "case", "base_mva", "rule", "factor", "overrides", "defaults"])
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.one_of(KEYS, st.text(max_size=6)), inner,
                                                 max_size=4)), max_leaves=10)
NASTY = st.sampled_from(["&a ", "*a", "!!python/object:os.system ", "<<: ", "{", "}", "[", "]",
                         "\t", "\xff", "%YAML 1.1\n", "---\n", "? ", ": ", "|\n", ">", "!!binary ",
                         "0o777", "1e11", ".nan", "~", "- ", "\n  ", "#", "'", '"', "\x00",
                         "\ufeff", "@", "`", ",", "\r\n", "9" * 5000])


def _edits(text: str):
    """Random splices of ``text``: characters deleted, nasty fragments or random text inserted."""
    n = len(text)
    edit = st.tuples(st.integers(0, n), st.integers(0, 8),
                     st.one_of(NASTY, st.text(max_size=6)))
    return st.lists(edit, min_size=1, max_size=6).map(lambda es: _apply(text, es))


def _apply(text: str, edits) -> str:
    for at, cut, new in edits:
        at = min(at, len(text))
        text = text[:at] + new + text[at + cut:]
    return text


def _mutated_mapping(base: dict):
    """``base`` with some keys (top level, or inside a section) replaced by generated values."""
    return st.lists(st.tuples(KEYS, st.one_of(st.none(), KEYS), VALUES), max_size=4).map(
        lambda changes: _change(base, changes))


def _change(base: dict, changes) -> dict:
    out = yaml.safe_load(yaml.safe_dump(base))
    for key, inner, value in changes:
        if inner is not None and isinstance(out.get(key), dict):
            out[key][inner] = value
        elif inner is not None and isinstance(out.get(key), list) and out[key]:
            item = out[key][0]
            if isinstance(item, dict):
                item[inner] = value
        else:
            out[key] = value
    return out


@pytest.fixture(autouse=True, scope="module")
def _nothing_written_outside():
    """Neither the repository nor the working folder gains a file while these tests run."""
    def listing():
        return sorted(os.listdir(ROOT)), sorted(os.listdir(os.getcwd()))
    before = listing()
    yield
    assert listing() == before


def _write(folder: Path, name: str, text: str) -> Path:
    p = folder / name
    p.write_bytes(text.encode("utf-8", "surrogatepass"))
    return p


def _only_input(folder: Path, name: str) -> None:
    assert sorted(x.name for x in folder.iterdir()) == [name], "a reader wrote a file"


# -- the scenario loader ----------------------------------------------------------------------
def _check_scenario(folder: Path, text: str) -> None:
    path = _write(folder, "s.yaml", text)
    try:
        sc = load_scenario(path)
    except TwinError as exc:
        event(f"refused: {type(exc).__name__}")
    else:
        event("accepted")
        assert isinstance(sc, Scenario)
        assert isinstance(sc.hours, int) and 1 <= sc.hours <= MAX_HOURS
        assert "/" not in sc.name and ".." not in sc.name and len(sc.name) <= 64
        assert all(math.isfinite(v) for v in (sc.reward.w_vol, sc.reward.w_rer, sc.reward.w_gen))
        assert all(f.start_h >= 0 and f.duration_h >= 1 for f in sc.faults)
    _only_input(folder, "s.yaml")


@fuzz(200)
@given(data=_mutated_mapping(yaml.safe_load(SCENARIO_TEXT)))
def test_generated_scenarios_are_valid_or_refused_with_a_message(tmp_path_factory, data):
    folder = tmp_path_factory.mktemp("scenario")
    _check_scenario(folder, yaml.safe_dump(data, allow_unicode=True))


@fuzz(300)
@given(text=_edits(SCENARIO_TEXT))
def test_mutated_scenario_files_are_valid_or_refused_with_a_message(tmp_path_factory, text):
    _check_scenario(tmp_path_factory.mktemp("scenario"), text)


# -- the system YAML reader -------------------------------------------------------------------
def _check_system(folder: Path, text: str) -> None:
    path = _write(folder, "sys.yaml", text)
    try:
        net = load_system(path)
    except TwinError as exc:
        event(f"refused: {type(exc).__name__}")
    else:
        event("accepted")
        assert net.n_gen == len(net.gens.name)
        assert np.all(np.isfinite(net.gens.p_max_mw)) and np.all(net.gens.p_max_mw > 0)
        assert np.all(net.gens.bus != net.slack)
    _only_input(folder, "sys.yaml")


@fuzz(250)
@given(data=_mutated_mapping(yaml.safe_load(SYSTEM_TEXT)))
def test_generated_system_files_are_valid_or_refused_with_a_message(tmp_path_factory, data):
    _check_system(tmp_path_factory.mktemp("system"), yaml.safe_dump(data, allow_unicode=True))


@fuzz(250)
@given(text=_edits(SYSTEM_TEXT))
def test_mutated_system_files_are_valid_or_refused_with_a_message(tmp_path_factory, text):
    _check_system(tmp_path_factory.mktemp("system"), text)


# -- the MATPOWER reader ----------------------------------------------------------------------
TOKENS = st.sampled_from(["mpc", ".", "bus", "branch", "gen", "baseMVA", "(", ")", ":", ",",
                          "PD", "QD", "BR_R", "[", "]", "=", ";", "+", "-", "*", "/", "^", ".^",
                          "'", "pi", "abs", "sqrt", "x", "__class__", "__import__", "lambda",
                          "1", "0", "1e308", "Inf", "NaN", "3", "\n", " ", "...", "%", "end"])
STATEMENTS = st.lists(TOKENS, min_size=1, max_size=14).map("".join)
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                    st.integers(-10 ** 6, 10 ** 6).map(str), st.sampled_from(["-0", "1e999", "0"]))


def _renumbered(text: str):
    """Some numbers of the tables replaced by other numbers (negative, zero, huge, NaN)."""
    spans = [(m.start(), m.end()) for m in re.finditer(r"(?<![\w.])\d+(\.\d+)?", text)]
    pick = st.lists(st.tuples(st.integers(0, len(spans) - 1), NUMBERS), min_size=1, max_size=5)

    def apply(changes):
        out = text
        for i, new in sorted(changes, key=lambda c: -spans[c[0]][0]):
            a, b = spans[i]
            out = out[:a] + new + out[b:]
        return out
    return pick.map(apply)


def _check_case(folder: Path, text: str) -> None:
    path = _write(folder, "case.m", text)
    try:
        net = load_case(path)
    except TwinError as exc:
        event(f"refused: {type(exc).__name__}")
    else:
        event("accepted")
        assert net.n_bus >= 1 and net.base_mva > 0
        assert np.all(net.r_pu >= 0) and np.all(net.x_pu >= 0)
    _only_input(folder, "case.m")


@fuzz(500)
@given(extra=st.lists(STATEMENTS, min_size=1, max_size=4))
def test_generated_conversion_statements_are_evaluated_or_refused(tmp_path_factory, extra):
    _check_case(tmp_path_factory.mktemp("case"), CASE_TEXT + "\n" + "\n".join(extra) + "\n")


@fuzz(500)
@given(text=st.one_of(_edits(CASE_TEXT), _renumbered(CASE_TEXT),
                      st.integers(0, len(CASE_TEXT)).map(lambda n: CASE_TEXT[:n])))
def test_mutated_case_files_are_read_or_refused_with_a_message(tmp_path_factory, text):
    _check_case(tmp_path_factory.mktemp("case"), text)
