"""The reward of candidate setpoints for one hour, prepared once and scored many times.

:meth:`twin.hour.HourModel.evaluate` scores any candidates against any observation: each call
checks and broadcasts the observation's rows, solves with :func:`twin.grid.solve_batch` (which
checks and lays out every argument again) and grades every output of the metrics component.
A population-based optimizer calls it a hundred times an hour for the same observation and
needs two numbers per candidate: the reward and whether its power flow converged.
:class:`HourScreen` takes the hour's observation once (every scenario row the optimizers search
in, their commitment and the power-flow options), and each call then runs only what depends
on the candidates, through the same functions ``evaluate`` calls, in the same order:

1. :func:`twin.plant.bound_setpoints`, :func:`twin.plant.thermal_request`, the unit rules
   (:func:`twin.components.thermal.thermal_response`), the fuel cost and
   :func:`twin.plant.dispatch`;
2. the power flow of :class:`twin.grid.screen.PreparedBatch` (the rows of ``solve_batch``,
   laid out once), and of its result only the flags and voltages the grading reads
   (:meth:`~twin.grid.screen.PreparedBatch.screen`);
3. the reward of :meth:`twin.components.reward.HourlyMetrics.grade` alone: the violation
   classes from the result's own flags, :func:`twin.metrics.mismatch_costs` and
   :func:`twin.metrics.hourly_metrics`.

Candidates of several scenarios go in one call (one power flow for all), each with its row.
The reward is the one ``evaluate`` gives, bit for bit (``tests/test_swarm.py`` checks it on
random candidates of three systems). A plant with devices (a battery), whose hour the model
runs per candidate, is scored by ``evaluate`` itself: :func:`screen_for` returns None there.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from twin import metrics
from twin.arrays import columns
from twin.components.thermal import thermal_response
from twin.grid.screen import PreparedBatch, Screened
from twin.plant import bound_setpoints, dispatch, thermal_request

if TYPE_CHECKING:
    from twin.control import Observation
    from twin.hour import HourModel

__all__ = ["HourScreen", "screen_for"]


def screen_for(model: "HourModel", obs: "Observation", commit: np.ndarray | None, *,
               max_iter: int) -> "HourScreen | None":
    """The hour's screen, or None where the model must run the plant's devices per candidate."""
    if model.devices:
        return None
    return HourScreen(model, obs, commit, max_iter=max_iter)


class HourScreen:
    """Reward and convergence of candidate setpoints of this hour's scenario rows.

    ``commit`` is the thermal commitment asked of every row (B, N_T), None to keep the current
    one; ``max_iter`` caps the power flow's iterations as ``evaluate``'s does.
    """

    def __init__(self, model: "HourModel", obs: "Observation", commit: np.ndarray | None, *,
                 max_iter: int) -> None:
        net = model.net
        self.net, self.model = net, model
        idx = model.index
        self.th, self.ren = idx["thermal"], idx["renewable"]
        th = self.th
        self.p_lo = np.asarray(obs.p_lo_mw, float)
        self.p_hi = np.asarray(obs.p_hi_mw, float)
        self.available = np.asarray(obs.gen_available, bool)
        self.p_avail = np.asarray(obs.p_avail_mw, float)
        self.p_load = np.asarray(obs.p_load_mw, float)
        # the thermal units' rows: what thermal_output takes of the observation
        on = np.asarray(obs.thermal_on, bool)
        self.on = on
        self.keep = on if commit is None else np.broadcast_to(np.asarray(commit, bool),
                                                              on.shape)
        self.th_lo, self.th_hi = self.p_lo[:, th], self.p_hi[:, th]
        self.th_available = self.available[:, th]
        self.may_shut_down = np.asarray(obs.can_shut_down, bool)
        self.may_start_up = np.asarray(obs.can_start_up, bool)
        self.p_min_th = net.gens.p_min_mw[th]
        self.p_max_th = net.gens.p_max_mw[th]
        # the renewables' forecast points in grading order (wind, then pv), one C-ordered
        # array, as the metrics component concatenates them
        quant = np.asarray(obs.p_quantiles_mw)
        self.quant = np.ascontiguousarray(np.concatenate(
            [quant[:, idx["wind"]], quant[:, idx["pv"]]], axis=1))
        opts = model.pf_options
        self.flow = PreparedBatch(net, p_load_mw=obs.p_load_mw, q_load_mvar=obs.q_load_mvar,
                                  v_init=obs.v_start_pu, method=opts["method"],
                                  tol_mva=opts["tol_mva"],
                                  max_iter=min(max_iter, opts["max_iter"]),
                                  enforce_q_limits=opts["enforce_q_limits"])
        self._by_row = {"p_lo": self.p_lo, "p_hi": self.p_hi, "available": self.available,
                        "keep": self.keep, "th_available": self.th_available, "on": self.on,
                        "th_lo": self.th_lo, "th_hi": self.th_hi,
                        "may_shut_down": self.may_shut_down, "may_start_up": self.may_start_up,
                        "a_ren": self.p_avail[:, self.ren], "quant": self.quant}
        self._gathered: dict[bytes, dict[str, np.ndarray]] = {}
        self.grader = grader = model.metrics
        self.load_bus = grader.load_bus
        # the columns the grading reads, as a slice where they are a run (a view, not a copy;
        # the grading's sums copy to C order first, twin.arrays.row_sum: the same bits)
        self._lb_cols = columns(self.load_bus)
        self._ren_cols = columns(self.ren)
        self._th_cols = columns(self.th)

    def __call__(self, rows: np.ndarray, p_mw: np.ndarray, vm_pu: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """``(reward, converged)``, each (P,), of candidate setpoints ``p_mw``, ``vm_pu``
        (P, n_gen), candidate k of scenario row ``rows[k]``."""
        model = self.model
        th = self.th
        r = self._rows(rows)
        p, v = bound_setpoints(self.net, r["p_lo"], r["p_hi"], p_mw, vm_pu)
        if th.size:
            request = thermal_request(p[:, self._th_cols], r["keep"], self.p_max_th)
            p_th, on_th = thermal_response(request, r["keep"], r["th_available"], on=r["on"],
                                           p_lo_mw=r["th_lo"], p_hi_mw=r["th_hi"],
                                           p_min_mw=self.p_min_th,
                                           may_shut_down=r["may_shut_down"],
                                           may_start_up=r["may_start_up"])
            c_th = metrics.thermal_cost(p_th, model.cost_a, model.cost_b, model.cost_c,
                                        on=on_th)
            gen_p, in_service = dispatch(p, p_th, on_th, r["available"], th)
        else:
            c_th = np.zeros((p.shape[0], 0))
            gen_p, in_service = dispatch(p, None, None, r["available"], th)
        res = self.flow.screen(rows, gen_p, v, in_service)
        model.n_evaluations += p.shape[0]
        return self._reward(res, r, c_th)

    def _rows(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The observation's rows ``rows`` of every array a call reads, gathered once for each
        arrangement of rows the optimizers ask (a few dozen an hour: the population sizes)."""
        key = rows.tobytes()
        got = self._gathered.get(key)
        if got is None:
            got = {name: a[rows] for name, a in self._by_row.items()}
            for a in got.values():
                a.setflags(write=False)
            self._gathered[key] = got
        return got

    def _reward(self, res: Screened, r: dict[str, np.ndarray], c_th
                ) -> tuple[np.ndarray, np.ndarray]:
        """The reward of :meth:`twin.components.reward.HourlyMetrics.grade`, nothing else."""
        ok = res.converged
        lb, ren = self._lb_cols, self._ren_cols
        m, _, _, _ = self.grader.terms(ok, res.gen_p_mw[:, ren], r["a_ren"], r["quant"],
                                       c_th, res.vm_violation[:, lb], res.gen_q_violation,
                                       res.branch_overload, res.vm_pu[:, lb])
        return m["reward"], ok

