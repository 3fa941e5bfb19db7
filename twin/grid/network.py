"""The network model every part of twin solves: buses, branches, generators, topology.

A :class:`Network` is immutable once built: its arrays are read-only, and the
admittance data and the tree ordering the power flow needs are derived once,
at construction, and reused for every solve (a year is 8760 solves on the same
network). Per-operating-point quantities (loads, generator setpoints) are
arguments of :func:`twin.grid.solve`, not state of the network.

Units are in the names: ``p_mw``, ``q_mvar``, ``vm_pu``, ``rate_mva``. Branch
impedances are in p.u. on ``base_mva`` and the base voltage of their buses.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from twin.errors import CaseError, TopologyError

GENERATOR_KINDS = ("thermal", "wind", "pv", "other")


def _frozen(a, dtype=float) -> np.ndarray:
    arr = np.array(a, dtype=dtype)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Generators:
    """The controllable generators of a network (the substation's grid infeed is the slack, not here).

    Every array has one entry per generator, in the order of the system file;
    that order is the order of the action vector ``[p, v]`` (paper Eq. action).
    """

    name: tuple[str, ...]
    kind: tuple[str, ...]
    """``thermal``, ``wind``, ``pv`` or ``other``."""
    bus: np.ndarray
    """Internal bus index (0-based position in :attr:`Network.bus_id`)."""
    p_min_mw: np.ndarray
    p_max_mw: np.ndarray
    q_min_mvar: np.ndarray
    """Fixed reactive limits; for inverter units (``s_max_mva`` finite) the outer bound."""
    q_max_mvar: np.ndarray
    s_max_mva: np.ndarray
    """Apparent-power rating of an inverter unit (|q| <= sqrt(S^2 - p^2)); ``inf`` for a fixed q range."""
    vm_min_pu: np.ndarray
    vm_max_pu: np.ndarray
    p_set_mw: np.ndarray
    """Default active-power setpoint."""
    vm_set_pu: np.ndarray
    """Default voltage setpoint (PV control)."""
    q_set_mvar: np.ndarray
    """Default reactive setpoint (PQ control)."""
    voltage_control: np.ndarray
    """True: the unit holds its bus voltage (PV bus); False: it injects a set q (PQ)."""

    def __len__(self) -> int:
        return len(self.name)

    def q_limits_mvar(self, p_mw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reactive limits at active output ``p_mw`` (any leading batch axes).

        For an inverter unit the capability circle |q| <= sqrt(S^2 - p^2),
        clipped to the fixed range; for the others the fixed range.
        """
        p = np.asarray(p_mw, dtype=float)
        circle = np.sqrt(np.maximum(self._s_max_sq - p ** 2, 0.0))
        q_max = np.minimum(self.q_max_mvar, circle)
        q_min = np.maximum(self.q_min_mvar, -circle)
        return q_min, q_max

    @cached_property
    def _s_max_sq(self) -> np.ndarray:
        """``s_max_mva ** 2``, once."""
        return self.s_max_mva ** 2

    @staticmethod
    def empty() -> "Generators":
        e = _frozen([])
        return Generators((), (), _frozen([], int), e, e, e, e, e, e, e, e, e, e,
                          _frozen([], bool))


@dataclass(frozen=True, eq=False)
class Topology:
    """The tree of a radial network, rooted at the slack bus (or the loops of a meshed one).

    ``order`` lists buses root first so that every bus comes after its parent
    (breadth-first); reversed, it visits children before parents, the
    elimination order in which a tree-structured Jacobian factors without fill-in.
    """

    order: np.ndarray
    parent: np.ndarray
    """Parent bus of each bus, -1 at the root."""
    depth: np.ndarray
    parent_branches: tuple[tuple[int, ...], ...]
    """Branch rows (0-based) joining each bus to its parent (several if parallel)."""
    loops: tuple[tuple[int, ...], ...]
    """For a meshed network, one loop per extra branch, as branch rows; empty if radial."""

    @property
    def is_radial(self) -> bool:
        return not self.loops


@dataclass(frozen=True, eq=False)
class Network:
    """A power network: MATPOWER data plus the generators of a modified test system."""

    name: str
    source: str
    """Where the data came from (file path), for messages."""
    base_mva: float
    bus_id: np.ndarray
    """Bus numbers as in the source file."""
    base_kv: np.ndarray
    p_load_mw: np.ndarray
    q_load_mvar: np.ndarray
    gs_mw: np.ndarray
    """Shunt conductance, MW consumed at 1.0 p.u."""
    bs_mvar: np.ndarray
    """Shunt susceptance, MVAr injected at 1.0 p.u."""
    vm_min_pu: np.ndarray
    vm_max_pu: np.ndarray
    slack: int
    """Internal index of the slack (substation) bus."""
    slack_vm_pu: float
    f_bus: np.ndarray
    t_bus: np.ndarray
    r_pu: np.ndarray
    x_pu: np.ndarray
    b_pu: np.ndarray
    tap: np.ndarray
    """Off-nominal turns ratio (1.0 for lines)."""
    shift_rad: np.ndarray
    in_service: np.ndarray
    rate_mva: np.ndarray
    """Branch rating (apparent power); ``inf`` where the branch is unrated."""
    gens: Generators = field(default_factory=Generators.empty)
    notes: dict = field(default_factory=dict)
    """Free-form provenance (system file, rating rule, ...)."""
    topology: Topology = field(init=False, repr=False)
    """The tree from the slack (or the loops), built from the branches on construction."""

    def __post_init__(self) -> None:
        _freeze_fields(self)
        _freeze_fields(self.gens)
        self._check()
        object.__setattr__(self, "topology", _topology(self))

    # -- sizes and lookup -------------------------------------------------
    @property
    def n_bus(self) -> int:
        return len(self.bus_id)

    @property
    def n_branch(self) -> int:
        return len(self.f_bus)

    @property
    def n_gen(self) -> int:
        return len(self.gens)

    @cached_property
    def bus_index(self) -> dict[int, int]:
        """Map from the file's bus number to the internal index."""
        return {int(b): i for i, b in enumerate(self.bus_id)}

    # -- admittances --------------------------------------------------------
    @cached_property
    def branch_admittance(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(Yff, Yft, Ytf, Ytt) of every branch, MATPOWER's pi model; zero when out of service."""
        ys = 1.0 / (self.r_pu + 1j * self.x_pu)
        t = self.tap * np.exp(1j * self.shift_rad)
        ytt = ys + 0.5j * self.b_pu
        yff = ytt / (t * np.conj(t))
        yft = -ys / np.conj(t)
        ytf = -ys / t
        on = self.in_service.astype(float)
        return yff * on, yft * on, ytf * on, ytt * on

    @cached_property
    def y_shunt(self) -> np.ndarray:
        return (self.gs_mw + 1j * self.bs_mvar) / self.base_mva

    @cached_property
    def ybus(self):
        """Sparse bus admittance matrix (CSR), in-service branches only."""
        from scipy.sparse import csr_matrix

        yff, yft, ytf, ytt = self.branch_admittance
        f, t, n = self.f_bus, self.t_bus, self.n_bus
        rows = np.concatenate([f, f, t, t, np.arange(n)])
        cols = np.concatenate([f, t, f, t, np.arange(n)])
        vals = np.concatenate([yff, yft, ytf, ytt, self.y_shunt])
        return csr_matrix((vals, (rows, cols)), shape=(n, n))

    # -- solver data (derived once, reused by every solve) --------------------
    @cached_property
    def _gen_incidence(self) -> np.ndarray:
        """(n_gen, n_bus) 0/1 matrix: which bus each generator is on."""
        c = np.zeros((self.n_gen, self.n_bus))
        c[np.arange(self.n_gen), self.gens.bus] = 1.0
        c.setflags(write=False)
        return c

    @cached_property
    def _shared_gen_buses(self) -> bool:
        return len(set(self.gens.bus.tolist())) < self.n_gen

    @cached_property
    def _gen_bus_int64(self) -> np.ndarray:
        """The units' buses as the kernels take them (contiguous int64)."""
        return np.ascontiguousarray(self.gens.bus, np.int64)

    @cached_property
    def _solver_rows(self) -> dict[int, dict[str, np.ndarray]]:
        """The power flow's defaults laid out by number of rows
        (:func:`twin.grid.powerflow._network_rows` fills it)."""
        return {}

    @cached_property
    def _prepared_rows(self) -> dict:
        """The hourly power flows prepared by rows and options
        (:func:`twin.grid.powerflow._prepared`)."""
        return {}

    @cached_property
    def _q_terms_kept(self) -> dict:
        """The results' reactive terms by pattern of units (:func:`twin.grid.results._q_terms`)."""
        return {}

    @cached_property
    def _injection_rows(self):
        """(buses, rows): the slack bus and then each unit's bus, and those rows of
        :attr:`ybus` (CSR, each row's entries in the full matrix's order), whose product
        with the voltages gives each of those buses' current bit for bit as the full one."""
        buses = np.concatenate([[self.slack], self.gens.bus]).astype(np.int64)
        return buses, self.ybus[buses]

    # -- the limits as the results compare against them (computed once, the same bits) ----
    @cached_property
    def _vm_limits_pu(self) -> tuple[np.ndarray, np.ndarray]:
        """The load buses' voltage limits widened by 1e-9 p.u. (a voltage at its limit keeps
        to it); the slack's are -inf and inf (it holds its own voltage: no load bus)."""
        low, high = self.vm_min_pu - 1e-9, self.vm_max_pu + 1e-9
        low[self.slack], high[self.slack] = -np.inf, np.inf
        return low, high

    @cached_property
    def _rate_limit_mva(self) -> np.ndarray:
        """The branch ratings widened by 1e-9 of themselves."""
        return self.rate_mva * (1 + 1e-9)

    @cached_property
    def _branch_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(rate_mva, :attr:`_rate_limit_mva`) as the results' compiled pass takes them
        (writable C arrays of its own: one argument type, whoever built the network)."""
        return (np.array(self.rate_mva, dtype=float, order="C"),
                np.array(self._rate_limit_mva, dtype=float, order="C"))

    @cached_property
    def _unit_pass(self) -> tuple[np.ndarray, ...]:
        """The units' buses (int64), ``s_max_mva ** 2``, ``q_min_mvar`` and ``q_max_mvar`` as
        the results' compiled pass takes them (writable C arrays of its own, like
        :attr:`_branch_limits`)."""
        g = self.gens
        return (np.array(g.bus, dtype=np.int64, order="C"),
                *(np.array(a, dtype=float, order="C")
                  for a in (g._s_max_sq, g.q_min_mvar, g.q_max_mvar)))

    @cached_property
    def _has_shunt_conductance(self) -> bool:
        return bool(np.any(self.gs_mw != 0.0))

    @cached_property
    def _gen_q_span_finite(self) -> bool:
        """Every unit's reactive range finite (its share of a shared bus is by range)."""
        gens = self.gens
        return bool(np.all(np.isfinite(gens.q_max_mvar - gens.q_min_mvar)))

    @cached_property
    def _radial_arrays(self) -> tuple[np.ndarray, ...]:
        """Tree order, parents and the admittances along the tree for the radial kernel.

        Parallel branches between a bus and its parent are summed.
        """
        topo = self.topology
        yff, yft, ytf, ytt = self.branch_admittance
        n = self.n_bus
        y_diag = self.y_shunt.astype(complex).copy()
        y_cp = np.zeros(n, dtype=complex)  # Ybus[i, parent(i)]
        y_pc = np.zeros(n, dtype=complex)  # Ybus[parent(i), i]
        for i in range(n):
            for k in topo.parent_branches[i]:
                f = int(self.f_bus[k])
                if f == i:
                    y_diag[i] += yff[k]
                    y_diag[int(self.t_bus[k])] += ytt[k]
                    y_cp[i] += yft[k]
                    y_pc[i] += ytf[k]
                else:
                    y_diag[i] += ytt[k]
                    y_diag[f] += yff[k]
                    y_cp[i] += ytf[k]
                    y_pc[i] += yft[k]
        # by tree position: position k holds bus order[k]; the root is position 0
        order = np.asarray(topo.order, dtype=np.int64)
        pos = np.empty(n, dtype=np.int64)
        pos[order] = np.arange(n)
        parent = np.where(topo.parent[order] < 0, 0, pos[np.maximum(topo.parent[order], 0)])
        return (order, np.ascontiguousarray(parent, dtype=np.int64),
                np.ascontiguousarray(y_diag[order]), np.ascontiguousarray(y_cp[order]),
                np.ascontiguousarray(y_pc[order]))

    # -- validation ---------------------------------------------------------
    def _check(self) -> None:
        n = len(self.bus_id)
        src = self.source
        if len(set(int(b) for b in self.bus_id)) != n:
            seen: set[int] = set()
            for row, b in enumerate(self.bus_id, start=1):
                if int(b) in seen:
                    raise CaseError(f"bus number {int(b)} appears twice", file=src,
                                    table="bus", row=row)
                seen.add(int(b))
        for name in ("r_pu", "x_pu", "b_pu", "tap", "shift_rad"):
            arr = getattr(self, name)
            bad = np.flatnonzero(~np.isfinite(arr))
            if bad.size:
                raise CaseError(f"{name} is not finite", file=src, table="branch",
                                row=int(bad[0]) + 1)
        zero = np.flatnonzero(self.in_service & (np.abs(self.r_pu + 1j * self.x_pu) == 0))
        if zero.size:
            raise CaseError("in-service branch with zero impedance (r = x = 0)", file=src,
                            table="branch", row=int(zero[0]) + 1)
        neg = np.flatnonzero(~(self.rate_mva > 0))
        if neg.size:
            raise CaseError(f"branch rating must be positive, got {self.rate_mva[neg[0]]} MVA",
                            file=src, table="branch", row=int(neg[0]) + 1)
        g = self.gens
        for i in range(len(g)):
            where: dict[str, Any] = dict(file=src, table="generators", row=i + 1)
            if g.kind[i] not in GENERATOR_KINDS:
                raise CaseError(f"generator {g.name[i]!r}: kind {g.kind[i]!r} is not one of "
                                f"{', '.join(GENERATOR_KINDS)}", **where)
            if not 0 <= g.bus[i] < n:
                raise CaseError(f"generator {g.name[i]!r} is on a bus that does not exist", **where)
            if g.bus[i] == self.slack:
                raise CaseError(f"generator {g.name[i]!r} is on the slack bus; the slack is "
                                "the grid infeed and holds its own voltage", **where)
            for lo, hi, what in ((g.p_min_mw, g.p_max_mw, "p"), (g.vm_min_pu, g.vm_max_pu, "vm"),
                                 (g.q_min_mvar, g.q_max_mvar, "q")):
                if not lo[i] <= hi[i]:
                    raise CaseError(f"generator {g.name[i]!r}: {what} lower limit {lo[i]} "
                                    f"exceeds upper limit {hi[i]}", **where)
            if not g.s_max_mva[i] > 0:
                raise CaseError(f"generator {g.name[i]!r}: s_max_mva must be positive", **where)


def _freeze_fields(obj) -> None:
    """Replace every array field by a read-only copy: a network is shared by many solves."""
    for name, value in vars(obj).items():
        if isinstance(value, np.ndarray):
            arr = np.array(value)
            arr.setflags(write=False)
            object.__setattr__(obj, name, arr)


def _topology(net: Network) -> Topology:
    """Breadth-first tree from the slack over in-service branches; islands are an error."""
    n = net.n_bus
    adj: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for k in np.flatnonzero(net.in_service).tolist():
        f, t = int(net.f_bus[k]), int(net.t_bus[k])
        if f == t:
            raise CaseError("branch connects a bus to itself", file=net.source,
                            table="branch", row=int(k) + 1)
        adj[f].append((t, int(k)))
        adj[t].append((f, int(k)))
    parent = np.full(n, -1, dtype=int)
    depth = np.full(n, -1, dtype=int)
    parent_branch: list[list[int]] = [[] for _ in range(n)]
    order = [net.slack]
    depth[net.slack] = 0
    queue = deque([net.slack])
    tree_edge: set[int] = set()
    while queue:
        u = queue.popleft()
        for v, k in adj[u]:
            if depth[v] < 0:
                depth[v] = depth[u] + 1
                parent[v] = u
                parent_branch[v].append(k)
                tree_edge.add(k)
                order.append(v)
                queue.append(v)
    extra: list[int] = []
    for k in np.flatnonzero(net.in_service).tolist():
        if k in tree_edge:
            continue
        f, t = int(net.f_bus[k]), int(net.t_bus[k])
        if parent[t] == f:
            parent_branch[t].append(k)  # parallel to the tree branch: still a tree of buses
        elif parent[f] == t:
            parent_branch[f].append(k)
        elif depth[f] >= 0 and depth[t] >= 0:
            extra.append(k)
    islanded = np.flatnonzero(depth < 0)
    if islanded.size:
        ids = ", ".join(str(int(net.bus_id[i])) for i in islanded[:10])
        more = "" if islanded.size <= 10 else f" and {islanded.size - 10} more"
        raise TopologyError(f"bus {ids}{more} has no path to the slack bus "
                            f"{int(net.bus_id[net.slack])} through in-service branches (islanded)",
                            file=net.source, table="bus", row=int(islanded[0]) + 1)
    loops = tuple(_loop(net, parent, depth, parent_branch, k) for k in extra)
    return Topology(order=_frozen(order, int), parent=_frozen(parent, int),
                    depth=_frozen(depth, int),
                    parent_branches=tuple(tuple(p) for p in parent_branch), loops=loops)


def _loop(net: Network, parent, depth, parent_branch, k: int) -> tuple[int, ...]:
    """The branch rows of the loop closed by non-tree branch ``k``."""
    a, b = int(net.f_bus[k]), int(net.t_bus[k])
    left, right = [], []
    while a != b:
        if depth[a] >= depth[b]:
            left.append(parent_branch[a][0])
            a = parent[a]
        else:
            right.append(parent_branch[b][0])
            b = parent[b]
    return tuple([k] + left + right[::-1])


def describe_loop(net: Network, loop: tuple[int, ...]) -> str:
    """Human-readable loop: bus numbers and branch rows (1-based, as in the file)."""
    rows = ", ".join(str(k + 1) for k in loop)
    buses = []
    for k in loop:
        for b in (int(net.f_bus[k]), int(net.t_bus[k])):
            bid = int(net.bus_id[b])
            if bid not in buses:
                buses.append(bid)
    return f"buses {'-'.join(map(str, buses))} (branch rows {rows})"
