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
"""

from __future__ import annotations

import numpy as np

from twin.grid import powerflow
from twin.grid.network import Network
from twin.grid.results import PowerFlowResult

__all__ = ["PreparedBatch"]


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

    Every argument is checked here, with the messages of ``solve_batch``; :meth:`solve` checks
    nothing: it is handed what its caller built (finite setpoints of the right shape).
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

    def solve(self, rows: np.ndarray, gen_p_mw: np.ndarray, gen_vm_pu: np.ndarray,
              gen_in_service: np.ndarray) -> PowerFlowResult:
        """Solve candidate k of scenario row ``rows[k]`` with its units' (P, n_gen) arrays.

        Returns what ``solve_batch(net, p_load_mw=p_load[rows], q_load_mvar=q_load[rows],
        gen_p_mw=..., gen_vm_pu=..., gen_in_service=..., v_init=v_init[rows], ...)`` returns.
        """
        net = self.net
        n_p = gen_p_mw.shape[0]
        g = net.n_gen
        key = rows.tobytes()
        fixed = self._gathered.get(key)
        if fixed is None:
            # contiguous, as the kernel takes them (no copy per call)
            fixed = (self.p_load[rows], self.q_load[rows], self.v_init[rows],
                     np.ascontiguousarray(np.broadcast_to(self._q_set, (n_p, g))),
                     np.ascontiguousarray(np.broadcast_to(self._vctl, (n_p, g))),
                     np.full(n_p, self._slack_vm))
            for a in fixed:
                a.setflags(write=False)
            self._gathered[key] = fixed
        p_load, q_load, v0, gq, vctl, slack_vm = fixed
        if net._shared_gen_buses:
            powerflow._check_shared_setpoints(net, gen_vm_pu, gen_in_service & vctl)
        rows_in = (p_load, q_load, gen_p_mw, gq, gen_vm_pu, gen_in_service, vctl, slack_vm, v0)
        v, status, iters, worst = powerflow._run(net, self.method, rows_in, self.tol,
                                                 self.max_iter)
        limited = np.zeros((n_p, g), dtype=bool)
        if self.enforce_q_limits and g:
            gq, vctl, limited = powerflow._enforce_q_limits(net, self.method, rows_in, self.tol,
                                                            self.max_iter, v, status, iters,
                                                            worst)
        return PowerFlowResult(net=net, batched=True, _v=v, _status=status, _iters=iters,
                               _mismatch=worst, _p_load=p_load, _q_load=q_load,
                               _gen_p=gen_p_mw * gen_in_service, _gen_q_set=gq,
                               _gen_on=gen_in_service, _gen_pv=gen_in_service & vctl,
                               _gen_limited=limited, method=self.method)
