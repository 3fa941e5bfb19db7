"""A MATPOWER case file is data: its conversion block is arithmetic, never Python.

The conversion statements are evaluated by walking their syntax tree; attribute
access, subscripts, strings, lambdas and comprehensions are refused with the file
and line. Each hostile file below ran code through the reader that used ``eval``.
"""

import os
import time

import pytest

from twin.errors import CaseError
from twin.grid import load_case
from twin.grid.cases import case_path
from twin.grid.matpower import parse_matpower

CASE33 = case_path("case33bw").read_text()

HOSTILE = {
    "subclasses_chain": [
        "sc = ().__class__.__base__.__subclasses__();",
        "k = 0;",
        "x = sc[k].__init__.__globals__['system']('touch {mark}');",
    ],
    "attribute_on_table": ["mpc.bus(:, PD) = mpc.bus(:, PD).__class__.__mro__;"],
    "attribute_on_number": ["x = (1).__class__;"],
    "string_literal": ["x = 'touch {mark}';"],
    "lambda": ["x = (lambda: 1)();"],
    "comprehension": ["x = [c for c in (1, 2)];"],
    "subscript": ["x = pi; y = x[0];"],
    "walrus_call": ["x = abs(y := 3);"],
    "keyword_call": ["x = abs(x=3);"],
    "builtin_name": ["x = open('{mark}', 'w');"],
}


def _mark(tmp_path):
    return tmp_path / "pwned"


@pytest.mark.parametrize("kind", sorted(HOSTILE))
def test_hostile_conversion_statement_is_refused_and_runs_nothing(tmp_path, kind):
    mark = _mark(tmp_path)
    lines = [ln.format(mark=mark) for ln in HOSTILE[kind]]
    path = tmp_path / "hostile.m"
    path.write_text(CASE33 + "\n" + "\n".join(lines) + "\n")
    with pytest.raises(CaseError) as err:
        load_case(path)
    msg = str(err.value)
    assert "hostile.m" in msg and "line" in msg
    assert not mark.exists()


def test_hostile_case_named_by_a_system_yaml_runs_nothing(tmp_path):
    from twin.grid import load_system

    mark = _mark(tmp_path)
    lines = [ln.format(mark=mark) for ln in HOSTILE["subclasses_chain"]]
    (tmp_path / "evil.m").write_text(CASE33 + "\n" + "\n".join(lines) + "\n")
    (tmp_path / "sys.yaml").write_text("system: evil\ncase: evil.m\n")
    with pytest.raises(CaseError, match=r"evil\.m"):
        load_system(tmp_path / "sys.yaml")
    assert not mark.exists()


def test_refusal_names_what_was_refused(tmp_path):
    path = tmp_path / "attr.m"
    path.write_text(CASE33 + "\nx = (1).__class__;\n")
    with pytest.raises(CaseError, match=r"attr\.m, line \d+: unsupported attribute access "
                                        r"'\.__class__'"):
        load_case(path)


def test_power_towers_and_deep_nesting_end_quickly(tmp_path):
    t0 = time.perf_counter()
    # float arithmetic: a power tower overflows to inf instead of building a huge integer
    case = parse_matpower(CASE33 + "\nx = 9^9^9^9^9;\n", path="tower.m")
    assert case.bus.shape == (33, 13)
    with pytest.raises(CaseError, match=r"deep\.m.*(nested|parse)"):
        parse_matpower(CASE33 + "\nx = " + "(" * 1000 + "1" + ")" * 1000 + ";\n", path="deep.m")
    with pytest.raises(CaseError, match=r"long\.m.*characters"):
        parse_matpower(CASE33 + "\nx = " + "+".join(["1"] * 20000) + ";\n", path="long.m")
    assert time.perf_counter() - t0 < 5.0


def test_conversion_arithmetic_still_evaluates(tmp_path):
    """The walker computes what MATLAB would: functions, powers, unary signs, constants."""
    extra = ("\nf = sqrt(4) + abs(-1) * 2^3 - cos(0) / 2 + pi - pi;"
             "\nmpc.bus(:, QD) = mpc.bus(:, QD) * 0 + f;\n")
    case = parse_matpower(CASE33 + extra, path="ok.m")
    assert case.bus[:, 3] == pytest.approx(2 + 8 - 0.5)
    base = parse_matpower(CASE33, path="base.m")
    assert base.bus[:, 2].sum() == pytest.approx(3.715)  # case33bw: 3715 kW of load, in MW
    assert os.path.basename(base.path) == "base.m"
