"""The modified test systems of the paper (Table ieee_model) and the graph views."""

import subprocess
import sys

import numpy as np
import pytest

from twin.grid import (adjacency, chebyshev_polynomials, load_case, normalized_laplacian,
                       scaled_laplacian, solve)

# system: (case, kV, thermal, wind, pv, peak load MW)
TABLE = {
    "ieee33": ("case33bw", 12.66, 2, 5, 5, 3.715),
    "ieee69": ("case69", 12.66, 3, 10, 10, 3.8021),
    "ieee118": ("case118zh", 11.0, 4, 15, 15, 22.70972),
}


@pytest.mark.parametrize("name", sorted(TABLE))
def test_system_matches_the_papers_table(name):
    case, kv, n_t, n_w, n_s, peak = TABLE[name]
    net = load_case(name)
    assert net.base_mva == 100
    assert net.base_kv[net.slack] == kv
    kinds = net.gens.kind
    assert (kinds.count("thermal"), kinds.count("wind"), kinds.count("pv")) == (n_t, n_w, n_s)
    assert net.p_load_mw.sum() == pytest.approx(peak)
    assert len(set(net.gens.bus.tolist())) == net.n_gen  # one unit per bus
    assert net.slack not in net.gens.bus


@pytest.mark.parametrize("name", sorted(TABLE))
def test_sizing_rules_hold(name):
    net = load_case(name)
    g = net.gens
    kinds = np.array(g.kind)
    renewable = np.isin(kinds, ["wind", "pv"])
    thermal = kinds == "thermal"
    peak = net.p_load_mw.sum()
    losses = solve(load_case(TABLE[name][0], base_mva=100)).p_loss_mw
    assert g.p_max_mw[renewable].sum() > peak  # renewables can exceed the peak load
    assert g.p_max_mw[thermal].sum() > peak + losses  # thermal units carry it alone
    assert np.all(g.p_min_mw[renewable] == 0)
    # inverter units: |q| <= sqrt(S^2 - p^2) with S 1.1-1.2 x rated p
    ratio = g.s_max_mva[renewable] / g.p_max_mw[renewable]
    assert np.all((ratio >= 1.1) & (ratio <= 1.2))
    assert np.all(np.isinf(g.s_max_mva[thermal]))
    assert np.all(np.isfinite(g.q_min_mvar) & np.isfinite(g.q_max_mvar))
    assert np.all((g.vm_min_pu == 0.95) & (g.vm_max_pu == 1.05))


@pytest.mark.parametrize("name", sorted(TABLE))
def test_every_branch_and_load_bus_has_limits(name):
    net = load_case(name)
    assert np.all(np.isfinite(net.rate_mva) & (net.rate_mva > 0))
    others = np.arange(net.n_bus) != net.slack
    assert np.all(net.vm_min_pu[others] == 0.95) and np.all(net.vm_max_pu[others] == 1.05)
    # the rule: twice the published base-case flow, at least the floor
    base = solve(load_case(TABLE[name][0], base_mva=100))
    flow = np.maximum(base.s_from_mva, base.s_to_mva)
    on = net.in_service
    assert np.all(net.rate_mva[on] >= 2 * flow[on] - 1e-12)
    assert np.all(net.rate_mva[on] <= np.maximum(2 * flow[on], net.rate_mva[on].min()) + 1e-12)


@pytest.mark.parametrize("name", sorted(TABLE))
def test_graph_views(name):
    net = load_case(name)
    a = adjacency(net)
    assert np.array_equal(a, a.T)
    assert a.sum() == 2 * (net.n_bus - 1)  # a tree: n - 1 edges
    lap = normalized_laplacian(net)
    eig = np.linalg.eigvalsh(lap)
    assert eig[0] == pytest.approx(0, abs=1e-10) and eig[-1] <= 2 + 1e-12
    lt = scaled_laplacian(net)
    eig = np.linalg.eigvalsh(lt)
    assert eig[0] >= -1 - 1e-12 and eig[-1] == pytest.approx(1)
    cheb = chebyshev_polynomials(lt, 3)
    assert np.allclose(cheb[0], np.eye(net.n_bus))
    assert np.allclose(cheb[2], 2 * lt @ lt - np.eye(net.n_bus))


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "twin.grid", *args], capture_output=True,
                          text=True, timeout=120)


def test_cli_prints_summary_and_writes_csv(tmp_path):
    out = run_cli("case118zh", "--csv", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert "Converged in 4 iterations" in out.stdout
    assert "1298.09 kW" in out.stdout
    assert "Minimum voltage  0.86880 p.u. at bus 77" in out.stdout
    import pandas as pd

    bus = pd.read_csv(tmp_path / "bus.csv")
    branch = pd.read_csv(tmp_path / "branch.csv")
    assert len(bus) == 118 and len(branch) == 132
    assert branch.p_loss_mw.sum() == pytest.approx(1.29809, abs=1e-5)


def test_cli_exit_codes_for_divergence_and_bad_input(capsys):
    """The statuses its ``main`` returns, which the command exits with (the process itself is
    started by the test above)."""
    from twin.grid.__main__ import main

    assert main(["case118zh", "--load-scale", "4"]) == 1
    assert "DID NOT CONVERGE" in capsys.readouterr().out
    assert main(["case999"]) == 2
    assert "unknown case 'case999'" in capsys.readouterr().err


def test_a_system_loaded_again_is_its_own_copy_of_the_same_network(tmp_path, monkeypatch):
    """A second load of an unchanged file (the scenario's check, then the build) skips the
    ratings' power flow and gives equal data bit for bit, sharing nothing mutable; a file whose
    bytes or whose case file's bytes changed is read again."""
    from twin.grid import powerflow, systems

    shipped = systems.system_path("ieee33")
    system = tmp_path / "mine.yaml"
    case = tmp_path / "mine.m"
    case.write_bytes(systems.case_path("case33bw").read_bytes())
    text = shipped.read_text(encoding="utf-8")
    assert "case: case33bw" in text and "rule: peak_flow_margin" in text
    system.write_text(text.replace("case: case33bw", "case: mine.m"), encoding="utf-8")
    solves = []
    real = powerflow.solve
    monkeypatch.setattr(powerflow, "solve", lambda *a, **k: solves.append(1) or real(*a, **k))

    first = load_case(system)
    first.notes["scribbled"] = True         # what one caller does to its copy ...
    first.bus_index[-1] = -1
    second = load_case(system)
    assert len(solves) == 1
    assert second is not first and "scribbled" not in second.notes   # ... the next never sees
    assert -1 not in second.bus_index and second.gens is not first.gens
    for name in ("bus_id", "p_load_mw", "r_pu", "x_pu", "rate_mva", "vm_min_pu", "vm_max_pu"):
        a, b = getattr(first, name), getattr(second, name)
        assert a.tobytes() == b.tobytes() and a is not b and not b.flags.writeable, name
    assert second.gens.name == first.gens.name
    assert second.gens.p_max_mw.tobytes() == first.gens.p_max_mw.tobytes()

    case.write_text(case.read_text() + "\n% changed\n")
    load_case(system)
    assert len(solves) == 2                 # the case file changed: read again
    system.write_text(system.read_text(encoding="utf-8") + "\n# changed\n", encoding="utf-8")
    third = load_case(system)
    assert len(solves) == 3                 # the system file changed: read again
    assert third.rate_mva.tobytes() == load_case(system).rate_mva.tobytes()
    assert len(solves) == 3
