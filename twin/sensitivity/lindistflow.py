"""LinDistFlow sensitivities of a radial feeder: voltages and branch flows linear in the units'
injections, built once per network (see docs/sensitivity.md for the derivation).

With ``A[k, i] = 1`` where branch k (the one into bus k from its parent) lies on the path from
the substation to bus i, an injection at bus j changes the flow into every branch on its path
by ``-A[k, j]`` and ``U_c = |V_c|^2`` by ``2 (R[c, j] dp_j + X[c, j] dq_j)``, with
``R = A^T diag(r) A`` and ``X = A^T diag(x) A``. :func:`sensitivities` builds these once (the
path matrix is the only tree walk); :func:`state_of` reads the operating point they are
linearised around from a batched AC power flow.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from twin.grid import Network


def rowmat(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``x @ m`` for x (B, i), m (i, j), each row as its own product.

    A plain ``(B, i) @ (i, j)`` goes to one BLAS call whose blocking over B
    changes the last bit of a row with B; a stack of (1, i) products gives
    every row the bits it has alone (the twin's batched-equals-lone rule, see
    :mod:`twin.arrays`), and is no slower at these sizes.
    """
    return np.matmul(np.ascontiguousarray(x)[:, None, :], m)[:, 0, :]


@dataclass(frozen=True, eq=False)
class Sensitivities:
    """First-order responses of a radial feeder to the units' injections (built once per network).

    Voltages are those of the load buses (``load_bus``: every bus but the
    slack, the reward's N_L); flows those of the rated in-service branches
    (``branch``, rows of the network's branch table), as the flow sent from
    the parent end into the branch.
    """

    load_bus: np.ndarray
    """(N_L,) bus indices, as :attr:`twin.hour.HourModel.load_bus`."""
    vm_per_q: np.ndarray
    """(n_gen, N_L) p.u. of voltage per MVAr injected by each unit."""
    vm_per_p: np.ndarray
    """(n_gen, N_L) p.u. of voltage per MW injected by each unit."""
    branch: np.ndarray
    """(K,) rated in-service branch rows."""
    flow_per_unit: np.ndarray
    """(n_gen, K) MW (MVAr) less sent into each branch per MW (MVAr) a unit injects:
    1 where the unit is downstream of the branch (its share, for parallel branches)."""
    parent_is_from: np.ndarray
    """(K,) True where the branch's from bus is the parent end."""
    vm_lo_pu: np.ndarray
    vm_hi_pu: np.ndarray
    """(N_L,) voltage limits of the load buses, the limits of the units a bus holds included
    (one bus, one voltage: the controller stage clips a setpoint to its unit's limits)."""
    rate_mva: np.ndarray
    """(K,) ratings of the branches in :attr:`branch`."""
    path: np.ndarray
    """(n_bus, n_bus) 1 where the branch into bus k lies on the path to bus i (row k, column
    i; the slack's row and column are 0)."""


_CACHE: "weakref.WeakKeyDictionary[Network, Sensitivities]" = weakref.WeakKeyDictionary()


def sensitivities(net: Network) -> Sensitivities:
    """The :class:`Sensitivities` of ``net`` (a radial network), built on first use and kept."""
    got = _CACHE.get(net)
    if got is None:
        got = _CACHE[net] = _build(net)
    return got


def _build(net: Network) -> Sensitivities:
    topo = net.topology
    if not topo.is_radial:
        raise ValueError(f"sensitivities: LinDistFlow needs a radial feeder; {net.name} has "
                         f"{len(topo.loops)} loop(s) of in-service branches")
    n, slack, base = net.n_bus, net.slack, float(net.base_mva)
    parent = np.asarray(topo.parent, dtype=np.int64)
    path = np.zeros((n, n))
    r_eq, x_eq = np.zeros(n), np.zeros(n)
    for i in (int(b) for b in topo.order):          # root first: a parent before its children
        if i == slack:
            continue
        ks = list(topo.parent_branches[i])
        z_eq = 1.0 / np.sum(1.0 / (net.r_pu[ks] + 1j * net.x_pu[ks]))
        r_eq[i], x_eq[i] = z_eq.real, z_eq.imag
        path[:, i] = path[:, parent[i]]
        path[i, i] = 1.0
    shared_r = path.T @ (r_eq[:, None] * path)       # R[c, j]: resistance of the common path
    shared_x = path.T @ (x_eq[:, None] * path)
    gens = net.gens
    load_bus = np.setdiff1d(np.arange(n), [slack])
    gb = np.asarray(gens.bus, dtype=np.int64)
    vm_per_p = shared_r[np.ix_(gb, load_bus)] / base
    vm_per_q = shared_x[np.ix_(gb, load_bus)] / base
    # branches: the child end is the one whose parent is the other end
    rated = np.flatnonzero(np.asarray(net.in_service, bool) & np.isfinite(net.rate_mva))
    f, t = np.asarray(net.f_bus)[rated], np.asarray(net.t_bus)[rated]
    from_parent = parent[t] == f
    child = np.where(from_parent, t, f)
    y = np.abs(1.0 / (net.r_pu + 1j * net.x_pu))
    share = np.array([y[k] / sum(y[j] for j in topo.parent_branches[c])
                      for k, c in zip(rated, child)]) if rated.size else np.zeros(0)
    flow = path[np.ix_(child, gb)].T * share[None, :]
    lo = np.asarray(net.vm_min_pu, float).copy()
    hi = np.asarray(net.vm_max_pu, float).copy()
    np.maximum.at(lo, gb, gens.vm_min_pu)
    np.minimum.at(hi, gb, gens.vm_max_pu)
    out = Sensitivities(load_bus=load_bus, vm_per_q=vm_per_q, vm_per_p=vm_per_p,
                        branch=rated, flow_per_unit=flow, parent_is_from=from_parent,
                        vm_lo_pu=lo[load_bus], vm_hi_pu=hi[load_bus],
                        rate_mva=np.asarray(net.rate_mva, float)[rated], path=path)
    for a in vars(out).values():
        a.setflags(write=False)
    return out




@dataclass(frozen=True, eq=False)
class State:
    """An AC operating point seen through the sensitivities, per row (the linearisation point)."""

    vm_pu: np.ndarray
    """(B, N_L) load-bus voltages."""
    p_mw: np.ndarray
    q_mvar: np.ndarray
    """(B, K) flow at the more loaded end of each rated branch, as it leaves that end."""
    sign: np.ndarray
    """(B, K) +1 where that end is the child's (a downstream injection raises its flow), -1
    where it is the parent's."""
    converged: np.ndarray


def state_of(sens: Sensitivities, result) -> State:
    """The :class:`State` of a batched power-flow result."""
    k = sens.branch
    sf = np.asarray(result.p_from_mw)[:, k] + 1j * np.asarray(result.q_from_mvar)[:, k]
    st = np.asarray(result.p_to_mw)[:, k] + 1j * np.asarray(result.q_to_mvar)[:, k]
    use_from = np.abs(sf) >= np.abs(st)
    s = np.where(use_from, sf, st)
    parent_end = use_from == sens.parent_is_from[None, :]
    return State(vm_pu=np.ascontiguousarray(np.asarray(result.vm_pu)[:, sens.load_bus]),
                 p_mw=np.ascontiguousarray(s.real), q_mvar=np.ascontiguousarray(s.imag),
                 sign=np.where(parent_end, -1.0, 1.0),
                 converged=np.asarray(result.converged, bool))

