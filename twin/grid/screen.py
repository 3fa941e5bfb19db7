"""A batched power flow prepared once for many calls: the screening of candidate populations.

An optimizer scores a hundred populations of the same hour: the loads and the start voltages
of each scenario do not change between its calls, only the units' setpoints do.
:func:`twin.grid.solve_batch` checks, broadcasts and lays out every argument on every call;
:class:`PreparedBatch` does that once, for S scenario rows, and each :meth:`PreparedBatch.solve`
then takes only the candidates' unit arrays and the scenario row of each candidate.

The result is the :class:`~twin.grid.PowerFlowResult` that ``solve_batch`` returns for the same
inputs, bit for bit (the same kernel runs each row on the same numbers;
``tests/test_swarm.py`` checks it), so every quantity derived from it is the one the run
records.

An optimizer grades a candidate by a few flags and the load buses' voltages, not by every
quantity a result derives (every branch's flows, every bus's injection).
:meth:`PreparedBatch.screen` returns those alone, as a :class:`Screened`: the same arithmetic
as :class:`~twin.grid.PowerFlowResult` for the voltages, and the same flags. The flags come
from one compiled pass over the candidates (:func:`_flag_rows`: a branch's flows, a unit's
injection from its bus's row of the admittance matrix, never a whole result's), which decides
a flag only where its quantity lies clearly on one side of its limit. A population with a
quantity too near a limit to tell by that pass's rounding is flagged by the result's own numpy
arithmetic instead (:meth:`PreparedBatch._flags`), so each flag is the result's, bit for bit.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from twin.arrays import owned
from twin.grid import _radial, powerflow
from twin.grid.network import Network
from twin.grid.results import PowerFlowResult

__all__ = ["PreparedBatch", "Screened"]

UNDECIDED_REL = 1e-9
"""The band about a limit, relative to the sizes of the terms its quantity is summed from,
inside which :func:`_flag_rows` leaves the flag to numpy. Both roundings are within some
1e-15 of those sizes of the exact value, so outside the band they fall on the same side."""


@dataclass(frozen=True)
class Screened:
    """What a candidate population's grading reads of its power flows, each (P, ...) as the
    :class:`~twin.grid.PowerFlowResult` property of the same name gives it."""

    converged: np.ndarray
    """(P,) bool."""
    vm_pu: np.ndarray
    """(P, n_bus)."""
    vm_violation: np.ndarray
    """(P, n_bus) bool, the slack False."""
    gen_q_violation: np.ndarray
    """(P, n_gen) bool."""
    branch_overload: np.ndarray
    """(P, n_branch) bool."""
    gen_p_mw: np.ndarray
    """(P, n_gen) active output (0 out of service)."""


@numba.njit(cache=True, nogil=True)
def _flag_rows(v, vm, vm_low, vm_high, slack, f_bus, t_bus, yff, yft, ytf, ytt, y_band,
               rate, rate_band, base_mva, y_ptr, y_col, y_val, gen_bus, q_load, q_fixed, q_min,
               q_set, pv_1, gen_p_in, s_max_sq, q_min_mvar, q_max_mvar, on, vm_bad, overload,
               q_bad, gen_p):  # pragma: no cover
    """The screen's flags of every candidate row of ``v`` in one pass, into ``vm_bad``,
    ``overload`` and ``q_bad``, and the units' active output ``gen_p`` (``gen_p_in`` times
    ``on``, as numpy multiplies by a bool); returns how many flags it could not decide (left
    False).

    - ``vm_bad``: ``vm`` (numpy's ``|v|``) outside ``[vm_low, vm_high]``, the slack False:
      comparisons of the given numbers, exact.
    - ``overload``: either end's apparent power of a branch (``PowerFlowResult._s_branch``),
      in per unit of ``base_mva``, above ``rate`` (per unit too).
    - ``q_bad``: the reactive output of a unit in service (``PowerFlowResult._gen_q``: its
      bus's injection from ``y_val``, the unit's row of the admittance matrix, and the terms
      the solved state does not change) below ``q_low - 1e-6`` or above ``q_high + 1e-6``,
      its limits at its output (:meth:`~twin.grid.network.Generators.q_limits_mvar` from
      ``s_max_sq``, ``q_min_mvar``, ``q_max_mvar``: numpy's operations in their order).

    The last two are computed here in another order than numpy's (|S| as |V| |I|, compared
    squared); a flag whose quantity lies within a band of its limit is counted as undecided:
    for a branch ``y_band`` (:data:`UNDECIDED_REL` times the sum of its four admittances'
    sizes) times both ends' |V|^2, plus ``rate_band``; for a unit :data:`UNDECIDED_REL` times
    the sizes of the terms its q is summed from.
    """
    n_p, n_bus = v.shape
    n_gen = gen_bus.size
    undecided = 0
    for k in range(n_p):
        for i in range(n_bus):
            vm_bad[k, i] = vm[k, i] < vm_low[i] or vm[k, i] > vm_high[i]
        vm_bad[k, slack] = False
        for e in range(f_bus.size):
            f, t = f_bus[e], t_bus[e]
            vf, vt = v[k, f], v[k, t]
            # |S| = base |V| |I| at each end: compared squared, in per unit of base
            i_f = yff[e] * vf + yft[e] * vt
            i_t = ytf[e] * vf + ytt[e] * vt
            vf2, vt2 = vm[k, f] * vm[k, f], vm[k, t] * vm[k, t]
            s2 = max(vf2 * (i_f.real * i_f.real + i_f.imag * i_f.imag),
                     vt2 * (i_t.real * i_t.real + i_t.imag * i_t.imag))
            band = y_band[e] * (vf2 + vt2) + rate_band[e]
            over = rate[e] + band
            if s2 > over * over:
                overload[k, e] = True
            else:
                overload[k, e] = False
                under = rate[e] - band
                if under <= 0.0 or s2 >= under * under:
                    undecided += 1
        for g in range(n_gen):
            q_bad[k, g] = False
            p_g = gen_p_in[k, g] * (1.0 if on[k, g] else 0.0)
            gen_p[k, g] = p_g
            if not on[k, g]:
                continue
            # q_limits_mvar: np.maximum, np.minimum (a NaN is the result, a tie the second)
            room = s_max_sq[g] - p_g * p_g                 # numpy squares p ** 2 as p * p
            circle = np.sqrt(room if room > 0.0 or room != room else 0.0)
            q_top, q_bot = q_max_mvar[g], q_min_mvar[g]
            q_high = q_top if q_top < circle or q_top != q_top else circle
            q_low = q_bot if q_bot > -circle or q_bot != q_bot else -circle
            current = 0j
            size = 0.0
            for j in range(y_ptr[g], y_ptr[g + 1]):
                y, vj = y_val[j], v[k, y_col[j]]
                current += y * vj
                size += (abs(y.real) + abs(y.imag)) * (abs(vj.real) + abs(vj.imag))
            vb = v[k, gen_bus[g]]
            q_inj = (vb * np.conj(current)).imag * base_mva
            q = q_set[k, g] + pv_1[k, g] * ((q_inj + q_load[k, g]) - q_fixed[k, g]
                                            - q_min[k, g])
            lo, hi = q_low - 1e-6, q_high + 1e-6
            band = UNDECIDED_REL * (base_mva * (abs(vb.real) + abs(vb.imag)) * size
                                    + abs(q_load[k, g]) + abs(q_fixed[k, g])
                                    + abs(q_min[k, g]) + abs(q_set[k, g]) + abs(lo) + abs(hi))
            if q < lo - band or q > hi + band:
                q_bad[k, g] = True
            elif not lo + band < q < hi - band:
                undecided += 1
    return undecided


@dataclass(frozen=True)
class _NetworkArrays:
    """What :meth:`PreparedBatch.screen` compares against and the compiled pass takes of a
    network: the same every hour, laid out once per network (:func:`_network_arrays`)."""

    vm_low: np.ndarray
    """The buses' voltage limits as :class:`~twin.grid.PowerFlowResult` widens them."""
    vm_high: np.ndarray
    rate: np.ndarray
    """The branch ratings (MVA) as the result widens them."""
    gen_bus: np.ndarray
    ybus_gen: Any
    """The units' buses' rows of the admittance matrix: their injections alone, each the
    sum of the full product's row, in its order."""
    q_min: np.ndarray | float
    """The PV units' lower reactive limits as the result's reactive output adds them."""
    f_bus: np.ndarray
    t_bus: np.ndarray
    y_branch: tuple[np.ndarray, ...]
    y_branch_band: np.ndarray
    rate_pu: np.ndarray
    """The ratings and their band in per unit of the base power, as _flag_rows compares them."""
    rate_band: np.ndarray
    y_gen_ptr: np.ndarray
    y_gen_col: np.ndarray
    y_gen_val: np.ndarray
    gen_bus_i: np.ndarray
    q_caps: tuple[np.ndarray, np.ndarray, np.ndarray]
    """What :meth:`~twin.grid.network.Generators.q_limits_mvar` takes of the units."""


_NETWORK_ARRAYS: "weakref.WeakKeyDictionary[Network, _NetworkArrays]" = \
    weakref.WeakKeyDictionary()


def _network_arrays(net: Network) -> _NetworkArrays:
    """The network's :class:`_NetworkArrays`, made on its first hour (a network is frozen:
    they never change; the admittance rows' gathering alone costs a millisecond an hour)."""
    got = _NETWORK_ARRAYS.get(net)
    if got is not None:
        return got
    gens = net.gens
    rate = net.rate_mva * (1 + 1e-9)
    gen_bus = np.asarray(gens.bus)
    ybus_gen = net.ybus[gen_bus]
    span = gens.q_max_mvar - gens.q_min_mvar
    # the compiled pass's arrays (_flag_rows), contiguous as it takes them
    y_branch = tuple(np.ascontiguousarray(y, complex) for y in net.branch_admittance)
    rate_pu = rate / net.base_mva
    y_gen = ybus_gen.tocsr()
    got = _NetworkArrays(
        vm_low=net.vm_min_pu - 1e-9, vm_high=net.vm_max_pu + 1e-9, rate=rate, gen_bus=gen_bus,
        ybus_gen=ybus_gen,
        q_min=gens.q_min_mvar if bool(np.all(np.isfinite(span))) else 0.0,
        f_bus=np.ascontiguousarray(net.f_bus, np.int64),
        t_bus=np.ascontiguousarray(net.t_bus, np.int64), y_branch=y_branch,
        y_branch_band=UNDECIDED_REL * sum(np.abs(y) for y in y_branch), rate_pu=rate_pu,
        rate_band=np.where(np.isfinite(rate_pu), UNDECIDED_REL * rate_pu, 0.0),
        y_gen_ptr=np.ascontiguousarray(y_gen.indptr, np.int64),
        y_gen_col=np.ascontiguousarray(y_gen.indices, np.int64),
        y_gen_val=np.ascontiguousarray(y_gen.data, complex),
        gen_bus_i=np.ascontiguousarray(gen_bus, np.int64),
        q_caps=(np.ascontiguousarray(gens._s_max_sq, float),
                np.ascontiguousarray(gens.q_min_mvar, float),
                np.ascontiguousarray(gens.q_max_mvar, float)))
    _NETWORK_ARRAYS[net] = got
    return got


class PreparedBatch:
    """The power flow of S scenario rows, prepared for many calls that vary only the units.

    Parameters
    ----------
    net : Network
    p_load_mw, q_load_mvar : array (S, n_bus)
        Each scenario row's loads.
    v_init : complex array (S, n_bus)
        Each row's start (the hour's warm start).
    method, tol_mva, max_iter, enforce_q_limits
        As :func:`twin.grid.solve`.

    Every argument is checked here, with the messages of ``solve_batch``; :meth:`solve` and
    :meth:`screen` check nothing: they are handed what their caller built (finite setpoints of
    the right shape).
    """

    def __init__(self, net: Network, *, p_load_mw, q_load_mvar, v_init, method: str = "auto",
                 tol_mva: float = 1e-8, max_iter: int = 20,
                 enforce_q_limits: bool = False) -> None:
        # one checked solve_batch call builds the rows exactly as every call would
        rows = np.shape(v_init)[0]
        probe = powerflow.solve_batch(net, p_load_mw=p_load_mw, q_load_mvar=q_load_mvar,
                                      v_init=v_init, method=method, tol_mva=tol_mva,
                                      max_iter=0, batch_size=rows)
        self.net = net
        self.method = probe.method
        self.p_load = np.ascontiguousarray(probe._p_load)
        self.q_load = np.ascontiguousarray(probe._q_load)
        self.v_init = np.ascontiguousarray(np.broadcast_to(np.asarray(v_init, complex),
                                                           self.p_load.shape))
        self.tol = float(tol_mva) / net.base_mva
        self.max_iter = int(max_iter)
        self.enforce_q_limits = bool(enforce_q_limits)
        gens = net.gens
        self._q_set = np.asarray(gens.q_set_mvar, float)
        self._vctl = np.asarray(gens.voltage_control, bool)
        self._slack_vm = float(net.slack_vm_pu)
        self._gathered: dict[bytes, tuple[np.ndarray, ...]] = {}
        """Each arrangement of rows asked so far: its rows of the fixed arrays, gathered once."""
        # what :meth:`screen` compares against, as PowerFlowResult computes it on every access
        fx = _network_arrays(net)
        self._vm_low, self._vm_high, self._rate = fx.vm_low, fx.vm_high, fx.rate
        self._gen_bus, self._ybus_gen, self._q_min = fx.gen_bus, fx.ybus_gen, fx.q_min
        self._q_kept: dict[bytes, tuple[np.ndarray, ...]] = {}
        self._f_bus, self._t_bus = fx.f_bus, fx.t_bus
        self._y_branch, self._y_branch_band = fx.y_branch, fx.y_branch_band
        self._rate_pu, self._rate_band = fx.rate_pu, fx.rate_band
        self._y_gen_ptr, self._y_gen_col, self._y_gen_val = fx.y_gen_ptr, fx.y_gen_col, fx.y_gen_val
        self._gen_bus_i, self._q_caps = fx.gen_bus_i, fx.q_caps

    def _fixed(self, rows: np.ndarray) -> tuple[np.ndarray, ...]:
        """The fixed arrays' rows ``rows``, gathered once for each arrangement of rows."""
        key = rows.tobytes()
        fixed = self._gathered.get(key)
        if fixed is None:
            n_p, g = rows.size, self.net.n_gen
            # contiguous, as the kernel takes them (no copy per call)
            fixed = (self.p_load[rows], self.q_load[rows], self.v_init[rows],
                     np.ascontiguousarray(np.broadcast_to(self._q_set, (n_p, g))),
                     np.ascontiguousarray(np.broadcast_to(self._vctl, (n_p, g))),
                     np.full(n_p, self._slack_vm))
            for a in fixed:
                a.setflags(write=False)
            self._gathered[key] = fixed
        return fixed

    def _solved(self, rows, gen_p_mw, gen_vm_pu, gen_in_service):
        p_load, q_load, v0, gq, vctl, slack_vm = self._fixed(rows)
        rows_in = (p_load, q_load, gen_p_mw, gq, gen_vm_pu, gen_in_service, vctl, slack_vm, v0)
        return rows_in, powerflow.solve_laid_out(self.net, self.method, rows_in, tol_pu=self.tol,
                                                 max_iter=self.max_iter,
                                                 enforce_q_limits=self.enforce_q_limits)

    def _q_terms(self, rows, q_load, gq, vctl, gen_in_service) -> tuple[np.ndarray, ...]:
        """The terms of the units' reactive output that do not depend on the solved state
        (PowerFlowResult._gen_q): the loads at their buses, the fixed q of PQ units, the lower
        limits of PV units, their sum and the PV units' weights, for one call's units in
        service; kept for each arrangement (the same every round of an hour: commitment
        does not depend on the setpoints) unless ``enforce_q_limits`` changes them per call."""
        key = None if self.enforce_q_limits else rows.tobytes() + gen_in_service.tobytes()
        got = self._q_kept.get(key) if key is not None else None
        if got is None:
            pv = gen_in_service & vctl
            q_fixed = gq * (gen_in_service & ~pv)
            q_min = np.where(pv, self._q_min, 0.0)
            # C order whatever the row count: numba compiles each layout apart
            got = (np.ascontiguousarray(q_load[:, self._gen_bus]), q_fixed, q_min, q_fixed + q_min,
                   np.where(pv, 1.0, 0.0))
            if key is not None:
                if len(self._q_kept) > 256:          # a bound: any pattern of units may come
                    self._q_kept.clear()
                self._q_kept[key] = got
        return got

    def solve(self, rows: np.ndarray, gen_p_mw: np.ndarray, gen_vm_pu: np.ndarray,
              gen_in_service: np.ndarray) -> PowerFlowResult:
        """Solve candidate k of scenario row ``rows[k]`` with its units' (P, n_gen) arrays.

        Returns what ``solve_batch(net, p_load_mw=p_load[rows], q_load_mvar=q_load[rows],
        gen_p_mw=..., gen_vm_pu=..., gen_in_service=..., v_init=v_init[rows], ...)`` returns.
        """
        rows_in, (v, status, iters, worst, gq, vctl, limited) = self._solved(
            rows, gen_p_mw, gen_vm_pu, gen_in_service)
        p_load, q_load = rows_in[0], rows_in[1]
        return PowerFlowResult(net=self.net, batched=True, _v=v, _status=status, _iters=iters,
                               _mismatch=worst, _p_load=p_load, _q_load=q_load,
                               _gen_p=gen_p_mw * gen_in_service, _gen_q_set=gq,
                               _gen_on=gen_in_service, _gen_pv=gen_in_service & vctl,
                               _gen_limited=limited, method=self.method)

    def screen(self, rows: np.ndarray, gen_p_mw: np.ndarray, gen_vm_pu: np.ndarray,
               gen_in_service: np.ndarray) -> Screened:
        """:meth:`solve`, and of its result only what a candidate's grading reads."""
        net = self.net
        if net._shared_gen_buses:
            # units sharing a bus share its reactive power by the general rule of the result
            res = self.solve(rows, gen_p_mw, gen_vm_pu, gen_in_service)
            return Screened(*(owned(a, a.dtype) for a in (
                res.converged, res.vm_pu, res.vm_violation, res.gen_q_violation,
                res.branch_overload, res.gen_p_mw)))
        rows_in, (v, status, _, _, gq, vctl, _) = self._solved(rows, gen_p_mw, gen_vm_pu,
                                                               gen_in_service)
        vm = np.abs(v)
        on = owned(gen_in_service, np.bool_)
        q_terms = self._q_terms(rows, rows_in[1], gq, vctl, on)
        vm_bad = np.empty(vm.shape, bool)
        overload = np.empty((vm.shape[0], net.f_bus.size), bool)
        q_bad = np.empty(on.shape, bool)
        gen_p = np.empty(on.shape)
        yff, yft, ytf, ytt = self._y_branch
        q_load, q_fixed, q_min, q_set, pv_1 = q_terms
        undecided = _flag_rows(v, vm, self._vm_low, self._vm_high, net.slack, self._f_bus,
                               self._t_bus, yff, yft, ytf, ytt, self._y_branch_band,
                               self._rate_pu, self._rate_band, net.base_mva, self._y_gen_ptr,
                               self._y_gen_col, self._y_gen_val, self._gen_bus_i, q_load,
                               q_fixed, q_min, q_set, pv_1, owned(gen_p_mw, np.float64),
                               *self._q_caps, on, vm_bad, overload, q_bad, gen_p)
        if undecided:
            # a quantity too near its limit for the compiled pass's rounding: numpy's own
            q_low, q_high = net.gens.q_limits_mvar(gen_p)
            overload, q_bad = self._flags(v, q_terms, q_low, q_high, on)
        return Screened(status == _radial.CONVERGED, vm, vm_bad, q_bad, overload, gen_p)

    def _flags(self, v, q_terms, q_low, q_high, on) -> tuple[np.ndarray, np.ndarray]:
        """The branch and reactive flags as :class:`~twin.grid.PowerFlowResult` computes them:
        numpy's arithmetic, in its order."""
        net = self.net
        # branch flows (PowerFlowResult._s_branch), both ends' apparent power against the rating
        yff, yft, ytf, ytt = net.branch_admittance
        vf = v[:, net.f_bus]
        vt = v[:, net.t_bus]
        sf = vf * np.conj(yff * vf + yft * vt) * net.base_mva
        st = vt * np.conj(ytf * vf + ytt * vt) * net.base_mva
        overload = np.maximum(np.abs(sf), np.abs(st)) > self._rate
        # the units' reactive output (PowerFlowResult._gen_q, one unit a bus) and its limits
        v_b = v[:, self._gen_bus]
        q_inj = (v_b * np.conj((self._ybus_gen @ v.T).T) * net.base_mva).imag
        q_load, q_fixed, q_min, q_set, pv_1 = q_terms
        rest = (q_inj + q_load) - q_fixed - q_min
        q = q_set + pv_1 * rest
        q_bad = ((q < q_low - 1e-6) | (q > q_high + 1e-6)) & on
        # C order, as the compiled pass's flags come (the grading's kernels take one layout)
        return np.ascontiguousarray(overload), np.ascontiguousarray(q_bad)
