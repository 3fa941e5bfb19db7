"""The ``nominal`` controller: what a grid does with no voltage optimisation at all.

- Wind and PV units inject all their available power (no curtailment).
- Thermal units follow the residual load (load minus available renewable
  power), shared in proportion to their ratings, inside their ramp windows.
  The largest units are kept committed, as many as it takes to cover the
  residual; the others are asked to shut down (the thermal units enforce the
  minimum up and down times and shut down only from their lower limit).
- Every voltage setpoint is 1.0 p.u.
- With ``storage: true``, storage devices (a battery) take the residual first
  (:func:`storage_first`): they charge from a renewable surplus and discharge into the
  residual before the thermal units; otherwise they follow their own rule.

The substation (slack) balances whatever is left, losses included. It is the
baseline every optimizing controller is compared against. It lives in twin, not
in the ``twin.controllers`` package (which re-exports it), because the twin runs it
itself: the learning environment's warm-up hours (:mod:`twin.env`).
"""

from __future__ import annotations

import numba
import numpy as np

from twin.arrays import columns, owned, pairwise_sum, row_sum
from twin.control import Action, Controller, Observation


def residual_load(obs: Observation, renewable: np.ndarray | slice) -> np.ndarray:
    """(B,) load minus the available renewable power."""
    return row_sum(obs.p_load_mw) - row_sum(obs.p_avail_mw[:, renewable])


def commitment(obs: Observation, thermal: np.ndarray | slice, residual_mw: np.ndarray,
               reserve_margin: float = 0.1) -> np.ndarray:
    """(B, N_T) thermal commitment: the largest available units until their ratings cover
    ``residual_mw`` (1 + ``reserve_margin``); the others are asked to shut down.

    The rule every built-in controller uses (they optimise dispatch and voltages
    within it); all thermal units share the paper's cost curve, so the largest
    go first. The thermal units enforce minimum up and down times themselves.
    """
    # writable, contiguous: numba compiles a read-only array apart (prepare_kernels readies one)
    p_max = owned(np.asarray(obs.p_avail_mw)[:, thermal], np.float64)
    up = owned(np.asarray(obs.gen_available)[:, thermal], np.bool_)
    residual = np.asarray(residual_mw)
    residual = owned(residual if residual.shape == p_max.shape[:1]
                     else np.broadcast_to(residual, p_max.shape[:1]), np.float64)
    return _commit_rows(p_max, up, residual, 1.0 + reserve_margin)


def prepare_kernels(net) -> None:
    """Load (or, once per machine, compile) :func:`commitment`'s and the nominal dispatch's
    kernels for ``net``'s units, on the arguments' types of the hours."""
    th = np.flatnonzero(np.array(net.gens.kind) == "thermal")
    n_t = th.size
    _commit_rows(np.zeros((1, n_t)), np.ones((1, n_t), bool), np.zeros(1), 1.0)
    _dispatch_rows(np.zeros((1, net.n_gen)), th.astype(np.int64), np.ones((1, n_t), bool),
                   np.zeros(n_t), np.zeros(1), np.zeros((1, n_t)), np.zeros((1, n_t)))
    g, ren = net.n_gen, np.flatnonzero(np.array(net.gens.kind) != "thermal")
    _hour_rows(np.zeros((1, g)), th.astype(np.int64), ren.astype(np.int64),
               np.ones((1, n_t), bool), np.ones((1, g), bool), np.zeros((1, net.n_bus)),
               np.zeros((1, g)), np.zeros((1, g)), np.zeros(n_t), 1.0)


@numba.njit(cache=True)
def _commit_rows(p_max, up, residual_mw, factor):  # pragma: no cover (compiled)
    """:func:`commitment` row by row: the units in the stable order of descending ``p_max``
    (numpy's stable argsort of -p_max), each committed if up and the ratings before it
    (numpy's cumsum, less its own) fall short of ``residual_mw * factor``."""
    b, n = p_max.shape
    commit = np.zeros((b, n), np.bool_)
    rank = np.empty(n, np.int64)
    for i in range(b):
        for k in range(n):                      # insertion sort: stable, n is a handful
            key = -p_max[i, k]
            j = k
            while j > 0 and key < -p_max[i, rank[j - 1]]:
                rank[j] = rank[j - 1]
                j -= 1
            rank[j] = k
        covered = 0.0
        for k in range(n):
            u = rank[k]
            covered += p_max[i, u]
            commit[i, u] = up[i, u] and covered - p_max[i, u] < residual_mw[i] * factor
    return commit


@numba.njit(cache=True)
def _dispatch_rows(p, th, on, p_max_th, residual_mw, p_lo_mw, p_hi_mw):  # pragma: no cover
    """Into the thermal columns ``th`` of ``p`` (B, n_gen): the residual (at least 0) shared
    in proportion to the ratings of the units ``on``, each inside its window ``p_lo_mw`` ..
    ``p_hi_mw`` (B, N_T); the numbers of numpy's where / divide / maximum / minimum, the
    ratings' total a :func:`twin.arrays.pairwise_sum`."""
    n = th.size
    share = np.empty(n)
    for i in range(p.shape[0]):
        for k in range(n):
            share[k] = p_max_th[k] if on[i, k] else 0.0
        total = pairwise_sum(share, np.int64(0), n)
        r = residual_mw[i]
        r = r if r > 0.0 or r != r else 0.0                 # np.maximum(r, 0.0)
        for k in range(n):
            target = share[k] / total * r if total > 0.0 else 0.0
            lo, hi = p_lo_mw[i, k], p_hi_mw[i, k]
            x = target if target > lo or target != target else lo
            p[i, th[k]] = x if x < hi or x != x else hi


def _rows_laid_out(obs: Observation, shape: tuple[int, ...], n_thermal: int) -> bool:
    """Whether ``obs`` has the (B, ·) arrays :func:`_hour_rows` reads (an observation the
    controller stage made always has; one made by hand may broadcast)."""
    return (len(shape) == 2 and np.shape(obs.p_avail_mw) == shape
            and np.shape(obs.p_lo_mw) == shape and np.shape(obs.gen_available) == shape
            and np.shape(obs.thermal_on) == (shape[0], n_thermal)
            and np.ndim(obs.p_load_mw) == 2 and np.shape(obs.p_load_mw)[0] == shape[0])


@numba.njit(cache=True)
def _hour_rows(p, th, ren, thermal_on, gen_available, p_load, p_avail, p_lo, p_max_th,
               factor):  # pragma: no cover (compiled)
    """:meth:`NominalController.act`'s thermal part in one pass, the numbers of its steps
    one by one: the residual load (:func:`residual_load`: the rows' sums in numpy's order,
    :func:`twin.arrays.pairwise_sum`, of the load and of the renewables' available power),
    the commitment (:func:`commitment`, :func:`_commit_rows`) and the dispatch into the
    thermal columns ``th`` of ``p`` (:func:`_dispatch_rows`; the units' windows are the
    bounds ``p_lo`` .. ``p``, whose thermal columns are still the upper bounds). Returns the
    commitment (B, N_T)."""
    b, n = p_load.shape
    n_t, n_r = th.size, ren.size
    residual = np.empty(b)
    row = np.empty(n_r)
    p_max = np.empty((b, n_t))
    up = np.empty((b, n_t), np.bool_)
    lo = np.empty((b, n_t))
    hi = np.empty((b, n_t))
    for i in range(b):
        for k in range(n_r):
            row[k] = p_avail[i, ren[k]]
        residual[i] = (pairwise_sum(p_load[i], np.int64(0), n)
                       - pairwise_sum(row, np.int64(0), n_r))
        for k in range(n_t):
            j = th[k]
            p_max[i, k] = p_avail[i, j]
            up[i, k] = gen_available[i, j]
            lo[i, k] = p_lo[i, j]
            hi[i, k] = p[i, j]
    commit = _commit_rows(p_max, up, residual, factor)
    on = np.empty((b, n_t), np.bool_)
    for i in range(b):
        for k in range(n_t):
            on[i, k] = thermal_on[i, k] and commit[i, k]
    _dispatch_rows(p, th, on, p_max_th, residual, lo, hi)
    return commit


class NominalController(Controller):
    """Renewables at their available power, thermal units on the residual load, all v = 1.0 p.u."""

    alias = "nominal"

    def __init__(self, net, *, vm_pu: float = 1.0, reserve_margin: float = 0.1,
                 storage: bool = False) -> None:
        super().__init__(net)
        if not 0.5 < vm_pu < 1.5:
            raise ValueError(f"nominal: vm_pu must be a p.u. voltage near 1, got {vm_pu}")
        if reserve_margin < 0:
            raise ValueError(f"nominal: reserve_margin must be >= 0, got {reserve_margin}")
        self.vm_pu = float(vm_pu)
        self.reserve_margin = float(reserve_margin)
        self.storage = bool(storage)
        gens = net.gens
        th = self.thermal
        self.p_max_th = np.ascontiguousarray(gens.p_max_mw[th], dtype=float)
        self.renewable = np.flatnonzero(self.kind != "thermal")
        self._th_cols, self._ren_cols = columns(th), columns(self.renewable)
        self._th_index = np.ascontiguousarray(th, dtype=np.int64)
        self._ren_index = np.ascontiguousarray(self.renewable, dtype=np.int64)

    def act(self, obs: Observation) -> Action:
        p = np.array(obs.p_hi_mw, dtype=float)            # renewables: all they have
        vm = np.empty(p.shape)                            # (np.full's numbers, without its cost)
        vm.fill(self.vm_pu)
        if not self.thermal.size:
            return Action(p_mw=p, vm_pu=vm)
        if not self.storage and _rows_laid_out(obs, p.shape, self._th_index.size):
            # residual, commitment and dispatch in one compiled pass (_hour_rows)
            f8, b1 = np.float64, np.bool_
            commit = _hour_rows(p, self._th_index, self._ren_index,
                                owned(obs.thermal_on, b1), owned(obs.gen_available, b1),
                                owned(obs.p_load_mw, f8), owned(obs.p_avail_mw, f8),
                                owned(obs.p_lo_mw, f8), self.p_max_th,
                                1.0 + self.reserve_margin)
            return Action(p_mw=p, vm_pu=vm, commit=commit)
        th = self._th_cols
        residual = residual_load(obs, self._ren_cols)
        commit = commitment(obs, th, residual, self.reserve_margin)
        # dispatch: the residual shared in proportion to the ratings of the committed units
        on = np.asarray(obs.thermal_on, bool) & commit
        devices = None
        if self.storage:
            floor = row_sum(np.where(on, obs.p_lo_mw[:, th], 0.0))
            devices, residual = storage_first(obs, residual, floor)
        _dispatch_rows(p, self._th_index, np.ascontiguousarray(on), self.p_max_th,
                       np.ascontiguousarray(residual, dtype=float),
                       np.ascontiguousarray(obs.p_lo_mw[:, th], dtype=float),
                       np.ascontiguousarray(obs.p_hi_mw[:, th], dtype=float))
        return Action(p_mw=p, vm_pu=vm, commit=commit, devices=devices)


def storage_first(obs: Observation, residual_mw: np.ndarray, floor_mw: np.ndarray
                  ) -> tuple[dict, np.ndarray]:
    """Storage devices (those that show a window ``p_lo_mw``..``p_hi_mw``) take the residual
    above the committed thermal units' floor ``floor_mw`` (their lowest output): they charge
    what would be exported (residual below the floor: a renewable surplus or the units'
    minimum output) and discharge into the residual above it, each inside its window, in
    the plant's order. Returns their setpoints (``Action.devices``) and the residual left
    for the thermal units."""
    left = np.array(residual_mw, dtype=float)
    devices = {}
    for name, seen in obs.devices.items():
        if "p_lo_mw" not in seen or "p_hi_mw" not in seen:
            continue
        p = np.clip(left - floor_mw, seen["p_lo_mw"], seen["p_hi_mw"])
        devices[name] = {"p_set_mw": p}
        left = left - p
    return devices, left


def device_injection_mw(obs: Observation, devices: dict) -> np.ndarray:
    """(B, n_bus) the injections ``devices`` (``Action.devices``) ask for, at the buses their
    ``at_bus`` shows: what a controller's model of the hour adds to the load (as a negative)."""
    inj = np.zeros(np.shape(obs.p_load_mw))
    for name, setpoint in devices.items():
        inj = inj + np.asarray(setpoint["p_set_mw"])[:, None] * obs.devices[name]["at_bus"]
    return inj
