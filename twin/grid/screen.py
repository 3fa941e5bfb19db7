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
as :class:`~twin.grid.PowerFlowResult` on the columns they need (the units' buses of the
injections, computed from the same rows of the admittance matrix), so the same bits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.grid import _radial, powerflow
from twin.grid.network import Network
from twin.grid.results import PowerFlowResult

__all__ = ["PreparedBatch", "Screened"]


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
        self._vm_low = net.vm_min_pu - 1e-9
        self._vm_high = net.vm_max_pu + 1e-9
        self._rate = net.rate_mva * (1 + 1e-9)
        self._gen_bus = np.asarray(gens.bus)
        self._ybus_gen = net.ybus[self._gen_bus]
        """The units' buses' rows of the admittance matrix: their injections alone, each the
        sum of the full product's row, in its order."""
        self._q_kept: dict[bytes, tuple[np.ndarray, ...]] = {}
        span = gens.q_max_mvar - gens.q_min_mvar
        self._q_min = gens.q_min_mvar if bool(np.all(np.isfinite(span))) else 0.0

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
            got = (q_load[:, self._gen_bus], q_fixed, q_min, q_fixed + q_min,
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
            return Screened(res.converged, res.vm_pu, res.vm_violation, res.gen_q_violation,
                            res.branch_overload, res.gen_p_mw)
        rows_in, (v, status, _, _, gq, vctl, _) = self._solved(rows, gen_p_mw, gen_vm_pu,
                                                               gen_in_service)
        vm = np.abs(v)
        vm_bad = (vm < self._vm_low) | (vm > self._vm_high)
        vm_bad[:, net.slack] = False
        # branch flows (PowerFlowResult._s_branch), both ends' apparent power against the rating
        yff, yft, ytf, ytt = net.branch_admittance
        vf = v[:, net.f_bus]
        vt = v[:, net.t_bus]
        sf = vf * np.conj(yff * vf + yft * vt) * net.base_mva
        st = vt * np.conj(ytf * vf + ytt * vt) * net.base_mva
        overload = np.maximum(np.abs(sf), np.abs(st)) > self._rate
        # the units' reactive output (PowerFlowResult._gen_q, one unit a bus) and its limits
        gen_p = gen_p_mw * gen_in_service
        b = self._gen_bus
        v_b = v[:, b]
        q_inj = (v_b * np.conj((self._ybus_gen @ v.T).T) * net.base_mva).imag
        q_load, q_fixed, q_min, q_set, pv_1 = self._q_terms(rows, rows_in[1], gq, vctl,
                                                            gen_in_service)
        rest = (q_inj + q_load) - q_fixed - q_min
        q = q_set + pv_1 * rest
        lo, hi = net.gens.q_limits_mvar(gen_p)
        q_bad = ((q < lo - 1e-6) | (q > hi + 1e-6)) & gen_in_service
        return Screened(status == _radial.CONVERGED, vm, vm_bad, q_bad, overload, gen_p)
