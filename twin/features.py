"""Node features of the grid graph, paper Eqs. (node_feature_vec) and (graph_feature_vec).

For each bus n, at hour t::

    x_{t,n} = [|V_n|, delta_n, p_n^L, q_n^L, p_b1, q_b1, p_b2, q_b2, ...]

the voltage magnitude (p.u.) and angle (rad), the bus's load (p.u. of the
system base), and the active and reactive flow of each branch connected to it,
seen from the bus: the branch's from-end flow, with its sign turned for the bus
at the to end (so a positive value always leaves the bus; the loss along the
branch is not in it). Buses with fewer branches than the best-connected bus
are padded with zeros to F' = 4 + 2 max_degree (Eq. graph_feature_vec); the
incident branches of a bus are in branch order. :func:`node_features` turns
the power flow's outputs of B scenarios into X of shape (B, N, F').

X_t is the grid as it was solved in the hour before the one a controller acts
for. What that controller knows of its own hour, the controller observation's
load, available power and windows, is :func:`hour_features`, Z_t of shape
(B, N, F_h): for each bus, summed over the units at it where there are any

    z_{t,n} = [p^L, q^L, p_avail, p_lo, p_hi, 5 quantiles of p_avail,
               q_min, q_max (at p_hi), last q, last q's place in its window,
               sin and cos of the hour of day]

powers in p.u. of the system base; "last q's place" is 2 (q - q_min) / (q_max
- q_min) - 1 of last hour's output and window (+-1 at the limits, beyond them
outside), averaged over the bus's units, 0 at a bus without any.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numba
import numpy as np

from twin.grid import Network

if TYPE_CHECKING:
    from twin.control import Observation

__all__ = ["node_feature_size", "node_features", "incidence", "hour_feature_size", "hour_features"]


def incidence(net: Network) -> tuple[np.ndarray, np.ndarray]:
    """``(branch, sign)``, each (N, max_degree): each bus's in-service branches, -1 padded,
    and +1 where the bus is the from end, -1 where it is the to end, 0 in the padding."""
    cached = net.__dict__.get("_node_incidence")      # networks are frozen; derived once
    if cached is None:
        cached = net.__dict__["_node_incidence"] = _incidence(net)
    return cached


def _incidence(net: Network) -> tuple[np.ndarray, np.ndarray]:
    lists: list[list[tuple[int, float]]] = [[] for _ in range(net.n_bus)]
    for k in np.flatnonzero(net.in_service).tolist():
        lists[int(net.f_bus[k])].append((int(k), 1.0))
        lists[int(net.t_bus[k])].append((int(k), -1.0))
    width = max((len(x) for x in lists), default=0)
    branch = np.full((net.n_bus, width), -1, dtype=np.int64)
    sign = np.zeros((net.n_bus, width))
    for n, items in enumerate(lists):
        for j, (k, s) in enumerate(items):
            branch[n, j], sign[n, j] = k, s
    branch.setflags(write=False)
    sign.setflags(write=False)
    return branch, sign


def node_feature_size(net: Network) -> int:
    """F' = 4 + 2 x the largest number of in-service branches at one bus."""
    return 4 + 2 * incidence(net)[0].shape[1]


def node_features(net: Network, *, vm_pu, va_rad, p_load_mw, q_load_mvar, branch_p_mw,
                  branch_q_mvar) -> np.ndarray:
    """X of B scenarios, (B, N, F'), float64; powers in p.u. of ``net.base_mva``.

    Arguments are the grid's outputs of one hour, each (B, N) or (B, n_branch).
    """
    branch, sign = incidence(net)
    vm = np.asarray(vm_pu, float)
    b = vm.shape[0]
    base = net.base_mva
    x = np.zeros((b, net.n_bus, node_feature_size(net)))
    x[:, :, 0] = vm
    x[:, :, 1] = va_rad
    x[:, :, 2] = np.asarray(p_load_mw, float) / base
    x[:, :, 3] = np.asarray(q_load_mvar, float) / base
    take = np.maximum(branch, 0)
    p = np.asarray(branch_p_mw, float)[:, take] * sign / base       # (B, N, deg)
    q = np.asarray(branch_q_mvar, float)[:, take] * sign / base
    x[:, :, 4::2] = p
    x[:, :, 5::2] = q
    return x


HOUR_QUANTILES = 5
"""Forecast quantiles in Z_t: this many, evenly spaced over the observation's."""


def hour_feature_size(n_quantiles: int = HOUR_QUANTILES) -> int:
    """F_h of :func:`hour_features`: 11 + the number of forecast quantiles."""
    return 11 + int(n_quantiles)


def hour_features(net: Network, obs: "Observation", n_quantiles: int = HOUR_QUANTILES
                  ) -> np.ndarray:
    """Z_t of B scenarios, (B, N, F_h), float64: what the controller knows of the hour it acts for.

    ``n_quantiles`` of the observation's forecast quantiles are kept, evenly spaced
    (first and last included).
    """
    base = float(net.base_mva)
    gens = net.gens
    p_load = _read_only(obs.p_load_mw)
    b = p_load.shape[0]
    n_q = int(n_quantiles)
    z = np.empty((b, net.n_bus, hour_feature_size(n_q)))
    hour = np.asarray(obs.hour_of_year, float) % 24.0
    angle = 2 * np.pi * hour / 24.0
    units, buses, count = _bus_order(net)
    if gens.name:
        p_hi = _read_only(obs.p_hi_mw)
        quant = _read_only(obs.p_quantiles_mw)                         # (B, n_gen, Q)
        pick = _quantile_pick(quant.shape[-1], n_q)
        q_lo, q_hi = (_read_only(a) for a in gens.q_limits_mvar(p_hi))
        seen_q = obs.gen_q_mvar is not None
        q = _read_only(obs.gen_q_mvar) if seen_q else q_lo
        unit_rows = (_read_only(obs.p_avail_mw), _read_only(obs.p_lo_mw), p_hi, quant, pick,
                     q_lo, q_hi, q, seen_q)
    else:
        empty = _read_only(np.zeros((b, 0)))
        unit_rows = (empty, empty, empty, _read_only(np.zeros((b, 0, 1))),
                     _quantile_pick(1, n_q), empty, empty, empty, False)
    _hour_rows(z, p_load, _read_only(obs.q_load_mvar), *unit_rows, base, units, buses, count,
               np.sin(angle), np.cos(angle))
    return z


def _read_only(a) -> np.ndarray:
    """``a`` as a read-only, C-ordered float view (a copy only where it is not float64 or
    not C-ordered): the kernel below then has one compiled signature whatever the caller's
    arrays are (numba compiles read-only and writable arrays apart)."""
    v = np.ascontiguousarray(a, dtype=float).view()
    v.flags.writeable = False
    return v


def _bus_order(net: Network) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The units and their buses in the order their values are added to a bus's
    (:func:`_units_at_bus`' rounds one after the other), and each bus's number of units (at
    least 1), read-only."""
    cached = net.__dict__.get("_bus_order")            # networks are frozen; derived once
    if cached is None:
        rounds, count = _units_at_bus(net)
        units = np.concatenate([u for u, _ in rounds] + [np.zeros(0, np.int64)])
        buses = np.concatenate([b for _, b in rounds] + [np.zeros(0, np.int64)])
        for x in (units, buses):
            x.setflags(write=False)
        cached = net.__dict__["_bus_order"] = (units, buses, count)
    return cached


@numba.njit(cache=True, error_model="numpy")
def _hour_rows(z, p_load, q_load, avail, p_lo, p_hi, quant, pick, q_lo, q_hi, q, seen_q,
               base, units, buses, count, sin_h, cos_h):  # pragma: no cover (compiled)
    """Z_t into ``z`` (B, N, F_h): numpy's expressions of the version before, element by
    element in their order (each unit's column divided by the base, then added to its bus's,
    0 first, in :func:`_bus_order`; the place clipped as ``np.clip`` does, NaN
    kept; the width at least 1e-9 as ``np.maximum`` gives it, NaN kept)."""
    n_b, n, f = z.shape
    n_q = pick.size
    for b in range(n_b):
        for i in range(n):
            row = z[b, i]
            for c in range(f):
                row[c] = 0.0
            row[0] = p_load[b, i] / base
            row[1] = q_load[b, i] / base
        for k in range(units.size):
            g, row = units[k], z[b, buses[k]]
            row[2] += avail[b, g] / base
            row[3] += p_lo[b, g] / base
            row[4] += p_hi[b, g] / base
            for j in range(n_q):
                row[5 + j] += quant[b, g, pick[j]] / base
            row[5 + n_q] += q_lo[b, g] / base
            row[6 + n_q] += q_hi[b, g] / base
            if seen_q:
                row[7 + n_q] += q[b, g] / base
                d = q_hi[b, g] - q_lo[b, g]
                width = d if (d >= 1e-9 or d != d) else 1e-9
                v = 2.0 * (q[b, g] - q_lo[b, g]) / width - 1.0
                if v < -3.0:
                    v = -3.0
                elif v > 3.0:
                    v = 3.0
                row[8 + n_q] += v
        for i in range(n):
            row = z[b, i]
            if seen_q and units.size:
                row[8 + n_q] /= count[i]                                # the bus's mean place
            row[9 + n_q] = sin_h[b]
            row[10 + n_q] = cos_h[b]


@functools.lru_cache(maxsize=16)
def _quantile_pick(n_have: int, n_keep: int) -> np.ndarray:
    """Which of ``n_have`` forecast quantiles Z_t keeps: ``n_keep`` evenly spaced, first and
    last included (read-only; the same for every hour)."""
    pick = np.round(np.linspace(0, n_have - 1, n_keep)).astype(int)
    pick.setflags(write=False)
    return pick


def _units_at_bus(net: Network) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """``(rounds, count)``: the units by round (round r: each bus's r-th unit and that bus,
    no bus twice), and each bus's number of units, at least 1. A bus's values are added
    round by round, its first unit first: a bus with one or two units gets exactly what the
    product with the 0/1 unit-bus matrix gives (the other units' terms are zeros, and two
    terms sum alike in either order), without the product's n_gen x N multiplications."""
    cached = net.__dict__.get("_units_at_bus")         # networks are frozen; derived once
    if cached is None:
        bus = np.asarray(net.gens.bus, dtype=np.int64)
        # a unit's round: how many units before it sit at its bus
        rank = np.array([int(np.sum(bus[:g] == bus[g])) for g in range(bus.size)], dtype=np.int64)
        rounds = [(np.flatnonzero(rank == r), bus[rank == r]) for r in range(int(rank.max(initial=-1)) + 1)]
        count = np.maximum(np.bincount(bus, minlength=net.n_bus), 1).astype(float)
        for units, buses in rounds:
            units.setflags(write=False)
            buses.setflags(write=False)
        count.setflags(write=False)
        cached = net.__dict__["_units_at_bus"] = (rounds, count)
    return cached
