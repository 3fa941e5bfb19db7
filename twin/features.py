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
    base = net.base_mva
    gens = net.gens
    b = np.shape(obs.p_load_mw)[0]
    n_q = int(n_quantiles)
    z = np.zeros((b, net.n_bus, hour_feature_size(n_q)))
    z[:, :, 0] = np.asarray(obs.p_load_mw, float) / base
    z[:, :, 1] = np.asarray(obs.q_load_mvar, float) / base
    if gens.name:
        p_hi = np.asarray(obs.p_hi_mw, float)
        quant = np.asarray(obs.p_quantiles_mw, float)                  # (B, n_gen, Q)
        pick = _quantile_pick(quant.shape[-1], n_q)
        q_lo, q_hi = gens.q_limits_mvar(p_hi)
        # the units' columns 2 .. 8 + n_q, (B, n_gen, 7 + n_q), then summed per bus
        per_unit = np.empty((b, net.n_gen, 7 + n_q))
        for j, a in enumerate((obs.p_avail_mw, obs.p_lo_mw, p_hi)):
            per_unit[:, :, j] = np.asarray(a, float) / base
        per_unit[:, :, 3:3 + n_q] = quant[:, :, pick] / base
        per_unit[:, :, 3 + n_q] = q_lo / base
        per_unit[:, :, 4 + n_q] = q_hi / base
        seen_q = obs.gen_q_mvar is not None
        if seen_q:
            q = np.asarray(obs.gen_q_mvar, float)
            per_unit[:, :, 5 + n_q] = q / base
            width = np.maximum(q_hi - q_lo, 1e-9)
            per_unit[:, :, 6 + n_q] = np.clip(2.0 * (q - q_lo) / width - 1.0, -3.0, 3.0)
        cols = slice(2, 9 + n_q) if seen_q else slice(2, 7 + n_q)
        _sum_at_buses(net, per_unit[:, :, :cols.stop - 2], z[:, :, cols])
        if seen_q:
            z[:, :, 8 + n_q] /= _units_at_bus(net)[1]                   # the bus's mean place
    hour = np.asarray(obs.hour_of_year, float) % 24.0
    z[:, :, 9 + n_q] = np.sin(2 * np.pi * hour / 24.0)[:, None]
    z[:, :, 10 + n_q] = np.cos(2 * np.pi * hour / 24.0)[:, None]
    return z


@functools.lru_cache(maxsize=16)
def _quantile_pick(n_have: int, n_keep: int) -> np.ndarray:
    """Which of ``n_have`` forecast quantiles Z_t keeps: ``n_keep`` evenly spaced, first and
    last included (read-only; the same for every hour)."""
    pick = np.round(np.linspace(0, n_have - 1, n_keep)).astype(int)
    pick.setflags(write=False)
    return pick


def _sum_at_buses(net: Network, per_unit: np.ndarray, out: np.ndarray) -> None:
    """Add each unit's values (B, n_gen, C) to its bus's in ``out`` (B, N, C, zero).

    The units are added in rounds, a bus's first unit in the first: a bus with one or two
    units gets exactly what the product with the 0/1 unit-bus matrix gives (the other
    units' terms are zeros, and two terms sum alike in either order), without the
    product's n_gen x N multiplications."""
    for units, buses in _units_at_bus(net)[0]:
        out[:, buses] += per_unit[:, units]


def _units_at_bus(net: Network) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """``(rounds, count)``: the units by round of :func:`_sum_at_buses` (round r: each bus's
    r-th unit and that bus, no bus twice), and each bus's number of units, at least 1."""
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
