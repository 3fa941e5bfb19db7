"""Bad network data fails at load time with one message naming the file, table and row."""

import dataclasses
import re

import numpy as np
import pytest

from twin.errors import CaseError, TopologyError
from twin.grid import load_case, load_system, solve
from twin.grid.cases import case_path

CASE33 = case_path("case33bw").read_text()


def write(tmp_path, text, name="bad.m"):
    p = tmp_path / name
    p.write_text(text)
    return p


def replace_row(text, table, row, new):
    """Replace the 1-based data row ``row`` of ``mpc.<table>`` in a case file's text."""
    start = text.index(f"mpc.{table} = [")
    body_start = text.index("\n", start) + 1
    lines = text[body_start:].split("\n")
    data = [k for k, line in enumerate(lines) if line.strip() and not line.strip().startswith("%")]
    lines[data[row - 1]] = new
    return text[:body_start] + "\n".join(lines)


def test_truncated_file_names_the_open_table(tmp_path):
    cut = CASE33[: CASE33.index("mpc.branch = [") + 300]
    with pytest.raises(CaseError) as err:
        load_case(write(tmp_path, cut))
    msg = str(err.value)
    assert "bad.m" in msg and "table branch" in msg and "truncated" in msg


def test_non_numeric_entry_names_table_and_row(tmp_path):
    text = replace_row(CASE33, "bus", 5, "\t5\t1\t60\tabc\t0\t0\t1\t1\t0\t12.66\t1\t1.1\t0.9;")
    with pytest.raises(CaseError, match=r"bad\.m, table bus, row 5.*'abc'"):
        load_case(write(tmp_path, text))


def test_short_row_names_table_and_row(tmp_path):
    text = replace_row(CASE33, "branch", 7, "\t7\t8\t0.7114\t0.2351\t0;")
    with pytest.raises(CaseError, match=r"table branch, row 7.*columns"):
        load_case(write(tmp_path, text))


def test_branch_to_missing_bus_names_table_and_row(tmp_path):
    text = replace_row(CASE33, "branch", 3, "\t3\t99\t0.3660\t0.1864\t0\t0\t0\t0\t0\t0\t1\t-360\t360;")
    with pytest.raises(CaseError, match=r"table branch, row 3: to bus 99 is not a bus"):
        load_case(write(tmp_path, text))


def test_generator_on_missing_bus_names_table_and_row(tmp_path):
    text = CASE33.replace("\t1\t0\t0\t10\t-10\t1\t100\t1\t10\t0\t0",
                          "\t77\t0\t0\t10\t-10\t1\t100\t1\t10\t0\t0")
    with pytest.raises(CaseError, match=r"table gen, row 1: generator bus 77 is not a bus"):
        load_case(write(tmp_path, text))


def test_negative_rating_names_table_and_row(tmp_path):
    text = replace_row(CASE33, "branch", 4, "\t4\t5\t0.3811\t0.1941\t0\t-5\t0\t0\t0\t0\t1\t-360\t360;")
    with pytest.raises(CaseError, match=r"table branch, row 4: negative branch rating"):
        load_case(write(tmp_path, text))


def test_islanded_bus_names_the_bus(tmp_path):
    # open branch 32-33 (row 32): bus 33 loses its only in-service path
    text = replace_row(CASE33, "branch", 32, "\t32\t33\t0.3410\t0.5302\t0\t0\t0\t0\t0\t0\t0\t-360\t360;")
    with pytest.raises(TopologyError, match=r"table bus, row 33: bus 33 has no path to the slack"):
        load_case(write(tmp_path, text))


def test_unsupported_matlab_statement_is_rejected_with_its_line(tmp_path):
    text = CASE33 + "\nmpc.bus(:, PD) = myfun(mpc.bus(:, PD));\n"
    with pytest.raises(CaseError, match=r"line \d+: unknown name 'myfun'"):
        load_case(write(tmp_path, text))


def test_missing_file_and_unknown_name():
    with pytest.raises(CaseError, match="case file not found"):
        load_case("no/such/case.m")
    with pytest.raises(CaseError, match="did you mean 'case118zh'"):
        load_case("case118"),


def test_meshed_network_with_radial_method_names_the_loop():
    net = load_case("case33bw")
    closed = net.in_service.copy()
    closed[33] = True  # tie line 9-15 closes a loop
    meshed = dataclasses.replace(net, in_service=closed)
    assert not meshed.topology.is_radial
    with pytest.raises(TopologyError) as err:
        solve(meshed, method="radial")
    msg = str(err.value)
    assert "loop" in msg and "table branch, row" in msg
    rows = re.search(r"branch rows ([\d, ]+)", msg).group(1).split(", ")
    assert "34" in rows and len(rows) == 7  # tie 9-15 and the six branches 9-10-...-15
    # the general method solves it, and the loop lowers the losses
    res = solve(meshed)
    assert res.method == "newton" and res.converged
    assert res.p_loss_mw < solve(net).p_loss_mw


def test_loop_of_case118zh_with_every_tie_closed_is_detected():
    net = load_case("case118zh")
    meshed = dataclasses.replace(net, in_service=np.ones(net.n_branch, bool))
    assert len(meshed.topology.loops) == 15
    assert solve(meshed).converged


SYSTEM = """
system: tiny
case: case33bw
base_mva: 100
load_vm_pu: [0.95, 1.05]
branch_rating: {rule: peak_flow_margin, factor: 2.0, min_mva: 1.0}
generators:
  - {name: T1, kind: thermal, bus: 7, p_max_mw: 2.0, q_min_mvar: -1, q_max_mvar: 1}
"""


def test_system_file_problems_are_listed_together(tmp_path):
    text = SYSTEM.replace("base_mva: 100", "base_mva: 100\ncolour: blue").replace(
        "min_mva: 1.0}", "min_mva: 1.0, floor: 2}") + (
        "  - {name: W1, kind: wind, bus: 99, p_max_mw: 0.6, s_factor: 1.15}\n"
        "  - {name: S1, kind: solar, bus: 16, p_max_mw: 0.4}\n"
        "  - {name: S2, kind: pv, bus: 17, p_max_mw: -0.4, s_factor: 1.1}\n")
    with pytest.raises(CaseError) as err:
        load_system(write(tmp_path, text, "tiny.yaml"))
    msg = str(err.value)
    assert "5 problems" in msg
    assert "colour: unknown key" in msg
    assert "branch_rating.floor: unknown key" in msg
    assert "generators[1].bus: 99 is not a bus" in msg
    assert "generators[2].kind: must be one of" in msg
    assert "generators[3].p_max_mw: must be > 0" in msg


def test_system_file_negative_rating_override(tmp_path):
    text = SYSTEM.replace("min_mva: 1.0}", "min_mva: 1.0, overrides: {'3-4': -2}}")
    with pytest.raises(CaseError, match=r"branch_rating.overrides.3-4: rating must be a positive"):
        load_system(write(tmp_path, text, "tiny.yaml"))


def test_system_file_malformed_yaml_names_the_line(tmp_path):
    with pytest.raises(CaseError, match=r"tiny.yaml, line \d+: malformed YAML"):
        load_system(write(tmp_path, SYSTEM + "  - {name: [unclosed\n", "tiny.yaml"))


def test_system_unit_on_slack_bus_is_rejected(tmp_path):
    text = SYSTEM.replace("bus: 7,", "bus: 1,")
    with pytest.raises(CaseError, match=r"generators\[0\].bus: 1 is the slack bus"):
        load_system(write(tmp_path, text, "tiny.yaml"))


def test_rebasing_a_system_is_refused_not_ignored():
    with pytest.raises(ValueError, match="sets its own base"):
        load_case("ieee33", base_mva=10)
