"""The reward of candidate setpoints for one hour, prepared once and scored many times.

:meth:`twin.hour.HourModel.evaluate` scores any candidates against any observation: each call
checks and broadcasts the observation's rows, solves with :func:`twin.grid.solve_batch` (which
checks and lays out every argument again) and grades every output of the metrics component.
A population-based optimizer calls it a hundred times an hour for the same observation and
needs two numbers per candidate: the reward and whether its power flow converged.
:class:`HourScreen` takes the hour's observation once (every scenario row the optimizers search
in, their commitment and the power-flow options), and each call then runs only what depends
on the candidates, with the same arithmetic as ``evaluate``, in the same order, in compiled
passes around the power flow and numpy's exp:

1. :func:`_units`: :func:`twin.plant.bound_setpoints`, :func:`twin.plant.thermal_request`,
   the unit rules (:func:`twin.components.thermal.thermal_response`), the fuel cost and
   :func:`twin.plant.dispatch`, element by element;
2. the power flow of :class:`twin.grid.screen.PreparedBatch` (the rows of ``solve_batch``,
   laid out once), and of its result only the flags and voltages the grading reads
   (:meth:`~twin.grid.screen.PreparedBatch.screen`);
3. the reward of :meth:`twin.components.reward.HourlyMetrics.grade` alone
   (:func:`twin.arrays.reward_args`, numpy's exp, :func:`twin.arrays.reward_from_exp`): the
   violation classes from the result's own flags, the renewables' mismatch costs and the
   reward's terms, read straight from the screened arrays.

Whatever depends on the hour alone (the observation's rows each arrangement of candidates
asks, the units' limits and costs, the grading's columns and weights) is laid out once, in
the types the passes take.

Candidates of several scenarios go in one call (one power flow for all), each with its row.
The reward is the one ``evaluate`` gives, bit for bit (``tests/test_swarm.py`` checks it on
random candidates of three systems, and :func:`_units` against the plant's functions). A plant with devices (a battery), whose hour the model
runs per candidate, is scored by ``evaluate`` itself: :func:`screen_for` returns None there.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np

from twin.arrays import owned, reward_args, reward_from_exp
from twin.grid.screen import PreparedBatch, Screened

if TYPE_CHECKING:
    from twin.control import Observation
    from twin.hour import HourModel

__all__ = ["HourScreen", "screen_for"]


@numba.njit(cache=True)
def _max(a, b):  # pragma: no cover (compiled)
    """``np.maximum(a, b)`` of two floats: a NaN, either one, is the result; a tie gives b."""
    return a if a > b or a != a else b


@numba.njit(cache=True)
def _min(a, b):  # pragma: no cover (compiled)
    """``np.minimum(a, b)`` of two floats, as :func:`_max`."""
    return a if a < b or a != a else b


@numba.njit(cache=True, nogil=True)
def _units(p_mw, vm_pu, p_lo, p_hi, vm_min, vm_max, available, th, keep, th_available, on,
           th_lo, th_hi, p_min, p_max, may_shut_down, may_start_up, cost_a, cost_b, cost_c,
           gen_p, gen_v, in_service, c_th):  # pragma: no cover (compiled)
    """Candidate setpoints to what the power flow takes, in one pass over the candidates, into
    ``gen_p``, ``gen_v``, ``in_service`` (P, n_gen) and the thermal fuel cost ``c_th`` (P, N_T).

    Element by element what numpy computes for :func:`twin.plant.bound_setpoints`,
    :func:`twin.plant.thermal_request`, the unit rules
    (:func:`twin.components.thermal.thermal_response`), :func:`twin.metrics.thermal_cost` and
    :func:`twin.plant.dispatch`, in their order of operations (the same bits): ``p_mw``,
    ``vm_pu`` the candidates; ``p_lo``, ``p_hi``, ``available`` their rows of the hour's
    bounds and availability; ``th`` the thermal units' columns; ``keep`` ... ``may_start_up``
    the thermal units' rows (P, N_T) as ``thermal_response`` takes them; ``p_min``,
    ``p_max``, ``cost_a``, ``cost_b``, ``cost_c`` (N_T,) the units'."""
    n_p, n_g = p_mw.shape
    for i in range(n_p):
        for g in range(n_g):
            gen_p[i, g] = _min(_max(p_mw[i, g], p_lo[i, g]), p_hi[i, g])
            gen_v[i, g] = _min(_max(vm_pu[i, g], vm_min[g]), vm_max[g])
            in_service[i, g] = available[i, g]
        for k in range(th.size):
            g = th[k]
            c, o = keep[i, k], on[i, k]
            # thermal_request: 0 MW asked of a unit asked to shut down, inside [0, p_max]
            req = gen_p[i, g] if c else 0.0
            req = _min(_max(req, 0.0), p_max[k])
            # thermal_response: the unit rules
            shut = o and not c and may_shut_down[i, k]
            start = not o and c and may_start_up[i, k] and th_available[i, k]
            on1 = ((o and not shut) or start) and th_available[i, k]
            p1 = _min(_max(req, th_lo[i, k]), th_hi[i, k]) if c else th_lo[i, k]
            if start:
                p1 = p_min[k]
            p_th = p1 if on1 else 0.0
            cost = (cost_a[k] * p_th + cost_b[k]) * p_th + cost_c[k]     # Eq. thermal_gen_cost
            c_th[i, k] = cost if on1 else 0.0
            gen_p[i, g] = p_th
            in_service[i, g] = in_service[i, g] and on1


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
        # the arrays the compiled passes take, C-ordered and of one type every hour
        as_c = np.ascontiguousarray
        self.th, self.ren = as_c(th, np.int64), as_c(self.ren, np.int64)
        gens = net.gens
        self.vm_min, self.vm_max = as_c(gens.vm_min_pu, float), as_c(gens.vm_max_pu, float)
        self.p_min_th, self.p_max_th = as_c(self.p_min_th, float), as_c(self.p_max_th, float)
        self.cost_a, self.cost_b, self.cost_c = (as_c(c, float) for c in (
            model.cost_a, model.cost_b, model.cost_c))
        self.grader = grader = model.metrics
        self.load_bus = as_c(grader.load_bus, np.int64)
        w = grader.weights
        c_reserve, c_penalty = grader.c_mismatch
        self._c_mismatch = (float(c_reserve), float(c_penalty))
        self._weights = (float(w["w_vol"]), float(w["w_rer"]), float(w["w_gen"]),
                         float(w["penalty"]))
        nl, nr, nt = self.load_bus.size, self.ren.size, self.th.size
        self._sizes = (nl, nr, nt)
        self._width = nl + 2 * nr + nt

    def __call__(self, rows: np.ndarray, p_mw: np.ndarray, vm_pu: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """``(reward, converged)``, each (P,), of candidate setpoints ``p_mw``, ``vm_pu``
        (P, n_gen), candidate k of scenario row ``rows[k]``."""
        r = self._rows(rows)
        shape = (rows.size, self.net.n_gen)
        gen_p, gen_v = np.empty(shape), np.empty(shape)
        in_service = np.empty(shape, bool)
        c_th = np.empty((rows.size, self.th.size))
        _units(owned(p_mw, np.float64), owned(vm_pu, np.float64), r["p_lo"], r["p_hi"],
               self.vm_min, self.vm_max, r["available"], self.th, r["keep"],
               r["th_available"], r["on"], r["th_lo"], r["th_hi"], self.p_min_th,
               self.p_max_th, r["may_shut_down"], r["may_start_up"], self.cost_a, self.cost_b,
               self.cost_c, gen_p, gen_v, in_service, c_th)
        res = self.flow.screen(rows, gen_p, gen_v, in_service)
        self.model.n_evaluations += rows.size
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

    def _reward(self, res: Screened, r: dict[str, np.ndarray], c_th: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """The reward of :meth:`twin.components.reward.HourlyMetrics.grade`, nothing else:
        :func:`twin.arrays.reward_args`, numpy's exp, :func:`twin.arrays.reward_from_exp`."""
        ok = res.converged
        n_p = ok.size
        args = np.empty((n_p, self._width))
        n_violated = np.empty(n_p, np.int64)
        reward_args(ok, res.vm_pu, self.load_bus, res.gen_p_mw, self.ren, r["a_ren"],
                    r["quant"], c_th, res.vm_violation, res.gen_q_violation,
                    res.branch_overload, *self._c_mismatch, args, n_violated)
        reward = np.empty(n_p)
        reward_from_exp(np.exp(args), n_violated, ok, *self._sizes, *self._weights, reward)
        return reward, ok
