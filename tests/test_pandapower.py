"""twin's AC power flow against pandapower, an independent solver, at random operating points.

On each radial test system with generators, seeded random operating points are
solved by twin (``method="radial"`` and ``"newton"``) and by pandapower's
Newton-Raphson on the network exported by :func:`twin.grid.interop.to_pandapower`.
Loads are scaled by one factor per point or by one per bus (alternately),
generators run at random p within their limits. Voltage setpoints come two ways:

- *drawn*: uniform in [vm_min, vm_max], independently per unit. On these
  feeders most such points have no power-flow solution (two PV buses a short
  line apart at different voltages circulate many MVAr), so there both solvers
  must agree that they do not converge, and agree in value where they do.
- *feasible*: each unit's reactive power is drawn within its capability, the
  all-PQ flow is solved by pandapower, and the resulting bus voltages are the
  setpoints. The PV flow then has a solution (that state); where pandapower's
  flat-start Newton finds it (most draws; the rest are redrawn), twin must
  find it too, and each unit's reactive power must come back as drawn.

The modified test systems ``ieee33``/``ieee69``/``ieee118`` are used where
:func:`twin.grid.load_case` provides them; otherwise the plain cases get
random voltage-controlling generators (p in [0, 1] MW, v in [0.97, 1.03] p.u.).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pp = pytest.importorskip("pandapower")

from twin.errors import CaseError  # noqa: E402
from twin.grid import Generators, Network, load_case, solve  # noqa: E402
from twin.grid.interop import (generator_elements, set_operating_point,  # noqa: E402
                               to_pandapower)

CASES = {"case33bw": ("ieee33", 12), "case69": ("ieee69", 23), "case118zh": ("ieee118", 34)}
"""Plain case -> (modified system, number of its generators)."""
METHODS = ("radial", "newton")
N_POINTS = 5
SEED = 33_69_118
LOAD_FACTOR = (0.3, 1.3)
MAX_DRAWS = 30
MAX_ITER = 20
"""Newton iterations at most, twin's default, given to both solvers."""
PP_TOL_MVA = 1e-10

VM_TOL_PU = 1e-6
VA_TOL_RAD = 1e-6
LOSS_REL_TOL = 1e-4
GEN_Q_TOL_MVAR = 1e-4
SLACK_P_TOL_MW = 1e-6
BALANCE_TOL_MW = 1e-8
BRANCH_FLOW_TOL = 1e-6
"""MW / MVAr at either end of every branch."""
BRANCH_FLOWS = {"p_from_mw": "p_from_mw", "q_from_mvar": "q_from_mvar", "p_to_mw": "p_to_mw",
                "q_to_mvar": "q_to_mvar"}
"""twin result field -> pandapower res_line column."""

# Base case without generators, as in tests/data/summary_pandapower.csv
# (pandapower 3.5.6, tolerance 1e-8 MVA on the files' 10 MVA base).
REFERENCE = {  # case: (P_loss_kW, P_slack_MW, Vmin_pu)
    "case33bw": (202.67711696929084, 3.917677116969291, 0.9130904816081991),
    "case69": (224.99169415186824, 4.027091694151874, 0.9091877137071336),
    "case118zh": (1298.0916171187878, 24.007811617118787, 0.8687965409863575),
}


# -- the systems and their operating points -------------------------------------------


def _random_generators(net: Network, n_gen: int, rng: np.random.Generator) -> Network:
    """``net`` with ``n_gen`` voltage-controlling units on distinct random non-slack buses."""
    non_slack = np.delete(np.arange(net.n_bus), net.slack)
    buses = np.sort(rng.choice(non_slack, size=n_gen, replace=False))
    kinds = ("thermal", "wind", "pv")
    full = lambda v: np.full(n_gen, float(v))  # noqa: E731
    gens = Generators(
        name=tuple(f"RG{j + 1}" for j in range(n_gen)),
        kind=tuple(kinds[j % 3] for j in range(n_gen)), bus=buses,
        p_min_mw=full(0.0), p_max_mw=full(1.0), q_min_mvar=full(-0.3), q_max_mvar=full(0.3),
        s_max_mva=full(np.inf), vm_min_pu=full(0.97), vm_max_pu=full(1.03), p_set_mw=full(0.5),
        vm_set_pu=full(1.0), q_set_mvar=full(0.0), voltage_control=np.ones(n_gen, dtype=bool))
    return dataclasses.replace(net, gens=gens)


def _system(case: str, rng: np.random.Generator) -> tuple[Network, str]:
    """The modified system if twin ships it yet, else the case with random generators."""
    system, n_gen = CASES[case]
    try:
        return load_case(system), system
    except (ImportError, CaseError, FileNotFoundError, NotImplementedError):
        net = load_case(case, base_mva=100)
        return _random_generators(net, n_gen, rng), f"{case}+random generators"


def _loads(net: Network, rng: np.random.Generator, per_bus: bool) -> dict:
    factor = rng.uniform(*LOAD_FACTOR, size=net.n_bus if per_bus else 1)
    return dict(p_load_mw=net.p_load_mw * factor, q_load_mvar=net.q_load_mvar * factor)


def _one_voltage_per_bus(net: Network, gen_vm_pu: np.ndarray) -> np.ndarray:
    """Units sharing a bus hold one voltage: the first unit's, within all their limits."""
    g, vm = net.gens, gen_vm_pu.copy()
    for bus in np.unique(g.bus):
        on_bus = np.flatnonzero(g.bus == bus)
        vm[on_bus] = np.clip(vm[on_bus[0]], g.vm_min_pu[on_bus].max(), g.vm_max_pu[on_bus].min())
    return vm


def _drawn_point(net: Network, rng: np.random.Generator, per_bus: bool) -> dict:
    """Loads scaled, p and v of every unit uniform within its limits."""
    g = net.gens
    gen_p = rng.uniform(g.p_min_mw, g.p_max_mw)
    gen_vm = _one_voltage_per_bus(net, rng.uniform(g.vm_min_pu, g.vm_max_pu))
    return dict(**_loads(net, rng, per_bus), gen_p_mw=gen_p, gen_vm_pu=gen_vm)


def _feasible_point(net: Network, ppnets: tuple, rng: np.random.Generator,
                    per_bus: bool) -> tuple[dict, np.ndarray, dict]:
    """(point, drawn q, pandapower's solution): v setpoints from an all-PQ flow at random q.

    ``ppnets`` are the pandapower networks built with the units' own control
    and with every unit PQ. A draw is kept where pandapower solves both flows
    and its PV flow lands on the PQ state (gives back the drawn q): a PV flow
    far from flat start may diverge or find another of its solutions.
    """
    g = net.gens
    pv_net, pq_net = ppnets
    for _ in range(MAX_DRAWS):
        loads = _loads(net, rng, per_bus)
        gen_p = rng.uniform(g.p_min_mw, g.p_max_mw)
        q_lo, q_hi = g.q_limits_mvar(gen_p)
        gen_q = rng.uniform(q_lo, q_hi)
        set_operating_point(pq_net, net, **loads, gen_p_mw=gen_p, gen_q_mvar=gen_q,
                            voltage_control=np.zeros(len(g), dtype=bool))
        if not _runpp(pq_net):
            continue
        point = dict(**loads, gen_p_mw=gen_p, gen_vm_pu=pq_net.res_bus.vm_pu.to_numpy()[g.bus])
        ref = _run_pandapower(net, point, pv_net)
        if ref is not None and np.abs(ref["gen_q_mvar"] - gen_q).max() <= GEN_Q_TOL_MVAR:
            return point, gen_q, ref
    raise AssertionError(f"{net.name}: no feasible point in {MAX_DRAWS} draws")


def _runpp(ppnet) -> bool:
    """pandapower's Newton-Raphson, flat start, no q limits; False if it does not converge."""
    try:
        pp.runpp(ppnet, algorithm="nr", tolerance_mva=PP_TOL_MVA, init="flat",
                 enforce_q_lims=False, calculate_voltage_angles=True, max_iteration=MAX_ITER)
    except pp.LoadflowNotConverged:
        return False
    return bool(ppnet.converged)


def _run_pandapower(net: Network, point: dict, ppnet=None) -> dict | None:
    """pandapower's solution of ``point`` (on ``ppnet`` if given); None if it does not converge."""
    if ppnet is None:
        ppnet = to_pandapower(net, **point)
    else:
        set_operating_point(ppnet, net, **point)
    if not _runpp(ppnet):
        return None
    tables = {"gen": ppnet.res_gen, "sgen": ppnet.res_sgen}
    gen_q = np.array([tables[t].q_mvar.at[i] for t, i in generator_elements(net)])
    line = ppnet.res_line
    return dict(vm_pu=ppnet.res_bus.vm_pu.to_numpy(),
                va_rad=np.radians(ppnet.res_bus.va_degree.to_numpy()),
                p_loss_mw=float(line.pl_mw.sum()),
                branch_flows=line[list(BRANCH_FLOWS.values())].to_numpy(),
                slack_p_mw=float(ppnet.res_ext_grid.p_mw.sum()), gen_q_mvar=gen_q)


@pytest.fixture(scope="module", params=list(CASES))
def system(request) -> dict:
    """A system, its random operating points and pandapower's solution of each."""
    rng = np.random.default_rng([SEED, list(CASES).index(request.param)])
    net, label = _system(request.param, rng)
    ppnets = (to_pandapower(net), to_pandapower(net, voltage_control=np.zeros(net.n_gen, bool)))
    drawn = [_drawn_point(net, rng, per_bus=bool(i % 2)) for i in range(N_POINTS)]
    feasible = [_feasible_point(net, ppnets, rng, per_bus=bool(i % 2)) for i in range(N_POINTS)]
    return dict(net=net, label=label, drawn=drawn,
                drawn_ref=[_run_pandapower(net, p, ppnets[0]) for p in drawn],
                feasible=[p for p, _, _ in feasible], drawn_q=[q for _, q, _ in feasible],
                feasible_ref=[ref for _, _, ref in feasible])


@pytest.fixture(params=METHODS)
def method(request) -> str:
    return request.param


def _twin(net: Network, point: dict, method: str):
    return solve(net, method=method, max_iter=MAX_ITER, **point)


@pytest.fixture
def solved(system, method) -> list[tuple]:
    """(twin result, pandapower result) at every point pandapower solves, twin with ``method``."""
    net = system["net"]
    pairs = []
    for point, ref in zip(system["drawn"] + system["feasible"],
                          system["drawn_ref"] + system["feasible_ref"]):
        if ref is not None:
            res = _twin(net, point, method)
            assert res.converged, f"{system['label']}: pandapower converges, twin ({method}) not"
            pairs.append((res, ref))
    assert len(pairs) >= N_POINTS
    return pairs


# -- agreement with pandapower -----------------------------------------------------------


def test_convergence_agrees_with_pandapower_at_drawn_setpoints(system, method):
    net = system["net"]
    for point, ref in zip(system["drawn"], system["drawn_ref"]):
        assert bool(_twin(net, point, method).converged) == (ref is not None)


def test_bus_voltage_magnitudes_match_pandapower(solved):
    worst = max(np.abs(res.vm_pu - ref["vm_pu"]).max() for res, ref in solved)
    assert worst <= VM_TOL_PU


def test_bus_voltage_angles_match_pandapower(solved):
    worst = max(np.abs(res.va_rad - ref["va_rad"]).max() for res, ref in solved)
    assert worst <= VA_TOL_RAD


def test_active_losses_match_pandapower(solved):
    worst = max(abs(res.p_loss_mw - ref["p_loss_mw"]) / ref["p_loss_mw"] for res, ref in solved)
    assert worst <= LOSS_REL_TOL


def test_branch_flows_match_pandapower(solved):
    for res, ref in solved:
        twin_flows = np.column_stack([getattr(res, f) for f in BRANCH_FLOWS])
        assert np.abs(twin_flows - ref["branch_flows"]).max() <= BRANCH_FLOW_TOL


def test_generator_reactive_power_matches_pandapower(system, solved):
    """Per unit where alone on its bus, else per bus (how units share a bus is a convention)."""
    net = system["net"]
    shared = np.bincount(net.gens.bus, minlength=net.n_bus)[net.gens.bus] > 1
    for res, ref in solved:
        diff = res.gen_q_mvar - ref["gen_q_mvar"]
        assert np.abs(diff[~shared]).max(initial=0.0) <= GEN_Q_TOL_MVAR
        per_bus = np.bincount(net.gens.bus, weights=diff, minlength=net.n_bus)
        assert np.abs(per_bus).max() <= GEN_Q_TOL_MVAR


def test_generator_reactive_power_round_trips_at_feasible_setpoints(system, method):
    """Holding the voltages of the all-PQ state, every unit gives back the q it was drawn with."""
    net = system["net"]
    for point, q in zip(system["feasible"], system["drawn_q"]):
        res = _twin(net, point, method)
        assert np.abs(res.gen_q_mvar - q).max() <= GEN_Q_TOL_MVAR


def test_slack_active_power_matches_pandapower(solved):
    worst = max(abs(res.slack_p_mw - ref["slack_p_mw"]) for res, ref in solved)
    assert worst <= SLACK_P_TOL_MW


def test_active_power_balance_closes(solved):
    for res, _ in solved:
        assert abs(res.balance_error_mw) < BALANCE_TOL_MW


# -- the export itself -----------------------------------------------------------------------


@pytest.mark.parametrize("case", list(REFERENCE))
def test_exported_base_case_reproduces_reference_solution(case):
    net = load_case(case, base_mva=100)
    ref = _run_pandapower(net, {})
    loss_kw, slack_mw, vmin_pu = REFERENCE[case]
    assert ref["p_loss_mw"] * 1e3 == pytest.approx(loss_kw, rel=1e-6)
    assert ref["slack_p_mw"] == pytest.approx(slack_mw, abs=1e-6)
    assert ref["vm_pu"].min() == pytest.approx(vmin_pu, abs=1e-7)


def test_export_keeps_bus_and_branch_indices():
    net = load_case("case33bw", base_mva=100)
    ppnet = to_pandapower(net)
    assert list(ppnet.bus.index) == list(range(net.n_bus))
    assert list(ppnet.line.index) == list(range(net.n_branch))
    assert (ppnet.line.in_service.to_numpy() == net.in_service).all()
    assert ppnet.ext_grid.bus.tolist() == [net.slack]


def test_moving_an_export_to_another_point_equals_exporting_it_there():
    rng = np.random.default_rng(SEED)
    net, _ = _system("case33bw", rng)
    first, second = (_drawn_point(net, rng, per_bus=True) for _ in range(2))
    moved = to_pandapower(net, **first)
    set_operating_point(moved, net, **second)
    fresh = to_pandapower(net, **second)
    for table, columns in (("load", ["p_mw", "q_mvar"]), ("gen", ["p_mw", "vm_pu"]),
                           ("sgen", ["p_mw", "q_mvar"])):
        assert np.array_equal(moved[table][columns].to_numpy(), fresh[table][columns].to_numpy())


def test_export_refuses_transformers():
    net = load_case("case33bw", base_mva=100)
    tap = net.tap.copy()
    tap[0] = 1.05
    with pytest.raises(NotImplementedError, match="tap"):
        to_pandapower(dataclasses.replace(net, tap=tap))
