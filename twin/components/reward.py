"""The hour's metrics as a component: reward, objective terms, violations, energy.

It reads the solved grid, the renewables' availability and forecast
distributions, and the thermal units' output, and computes what
:func:`twin.metrics.hourly_metrics` states (paper Eq. reward_func and its penalty
paragraph) in two compiled passes over the rows (:func:`twin.arrays.metric_rows`), which
give its numbers bit for bit. The four penalised constraint classes are ``load_voltage``
(Eq. cons_load_voltage), ``gen_q`` (Eqs. cons_gen_reactive_power_*),
``branch_rating`` (Eq. cons_branch_flow) and ``power_balance`` (a power flow
that did not converge, Eqs. cons_active/reactive_power_balance).

An hour whose power flow did not converge has no operating point: it scores
the power-balance penalty, its renewable and cost terms (which do not depend
on the power flow), no voltage term (r_vol = 0) and no other violation; its
``j_vol``, ``vm_min_pu`` and ``vm_max_pu`` are NaN (the buses table keeps the
last iterate, for diagnosis), and alpha_vol leaves the hour out.
Load buses are all buses but the slack (the feeder's load nodes, N_L).
"""

from __future__ import annotations

import numpy as np

from twin.arrays import (COUNT_ROWS, FLAG_ROWS, TERM_ROWS, columns, metric_exp_terms,
                         metric_rows)
from twin.components.base import Component, Port
from twin.grid import Network

OUTPUTS = ("reward", "r_vol", "r_rer", "r_gen", "penalty", "n_violated", "j_vol", "j_rer",
           "j_gen", "objective", "load_voltage", "gen_q", "branch_rating", "power_balance",
           "n_vm_violations", "n_gen_q_violations", "n_branch_overloads", "p_load_mw",
           "p_renewable_avail_mw", "p_renewable_mw", "p_curtailed_mw", "p_thermal_mw",
           "p_slack_mw", "p_loss_mw", "balance_error_mw", "thermal_cost", "renewable_cost",
           "vm_min_pu", "vm_max_pu")


class HourlyMetrics(Component):
    """Per-hour reward and diagnostics of every scenario (each output is (B,))."""

    ports = (
        Port("vm_pu", "p.u.", "input", ("bus",)), Port("converged", "1", "input"),
        Port("vm_violation", "1", "input", ("bus",)),
        Port("gen_q_violation", "1", "input", ("gen",)),
        Port("branch_overload", "1", "input", ("branch",)),
        Port("gen_p_mw", "MW", "input", ("gen",), "actual output of every unit"),
        Port("p_avail_mw", "MW", "input", ("gen",), "available power of every unit"),
        Port("wind_p_quantiles_mw", "MW", "input", ("wind", "quantile")),
        Port("solar_p_quantiles_mw", "MW", "input", ("pv", "quantile")),
        Port("thermal_cost_per_h", "$/h", "input", ("thermal",), "Eq. thermal_gen_cost"),
        Port("p_load_mw", "MW", "input", ("bus",)), Port("p_loss_mw", "MW", "input"),
        Port("slack_p_mw", "MW", "input"), Port("balance_error_mw", "MW", "input"),
    ) + tuple(Port(n, "", "output") for n in OUTPUTS)

    def __init__(self, name: str, net: Network, *, w_vol: float = 1.0, w_rer: float = 1.0,
                 w_gen: float = 0.01, penalty: float = -10.0, c_reserve: float = 1.5,
                 c_penalty: float = 3.0) -> None:
        super().__init__(name)
        self.net = net
        kind = np.array(net.gens.kind)
        self.thermal = np.flatnonzero(kind == "thermal")
        self.wind = np.flatnonzero(kind == "wind")
        self.pv = np.flatnonzero(kind == "pv")
        self.renewable = np.concatenate([self.wind, self.pv])
        self.load_bus = np.setdiff1d(np.arange(net.n_bus), [net.slack])
        # the same columns as slices where they are runs (views, not copies, each hour)
        self._cols = {"renewable": columns(self.renewable), "thermal": columns(self.thermal),
                      "load_bus": columns(self.load_bus)}
        self.weights = dict(w_vol=w_vol, w_rer=w_rer, w_gen=w_gen, penalty=penalty)
        self.c_mismatch = (c_reserve, c_penalty)

    def prepare_kernels(self) -> None:
        """Load (or, once per machine, compile) the passes' kernels on arguments of the hours'
        types (:func:`twin.kernels.prepare`, at build)."""
        one = np.zeros((1, 1))
        self.terms(np.ones(1, bool), one, one, np.zeros((1, 1, 1)), one, one > 0, one > 0,
                   one > 0, one)

    @property
    def n_load(self) -> int:
        return int(self.load_bus.size)

    @property
    def n_renewable(self) -> int:
        return int(self.renewable.size)

    def _setup(self) -> None:
        b = self.n_scenarios
        self._out = {k: np.zeros(b) for k in OUTPUTS}

    def _step(self, t_h: float, dt_h: float) -> None:
        self._out = self.grade(self._in)

    def terms(self, ok, p_ren, a_ren, quant, c_th, vm_bad, q_bad, br_bad, vm_load):
        """The hour's reward terms (:func:`twin.metrics.hourly_metrics`, the reward of an
        unconverged hour without its voltage term), its violation classes and the renewables'
        reserve and penalty costs, from the graded arrays: converged ``ok`` (B,); the
        renewables' dispatched and available power and quantile points; the thermal units'
        cost; the load buses', units' and branches' violation flags; the load buses' voltages.
        ``quant`` (B, N_R, Q), or a tuple of its parts along the units (wind's, then PV's:
        the costs of each part's rows are those of the whole). :meth:`grade`'s passes; the
        metaheuristics' screen (``controllers/screen.py``) computes the reward alone, with
        the same arithmetic (:func:`twin.arrays.reward_args`)."""
        b = np.shape(ok)[0]
        table, counts, flags, reserve, pen = self._rows(
            ok, p_ren, a_ren, quant, c_th, vm_bad, q_bad, br_bad, vm_load,
            np.zeros((b, 0)), np.zeros((b, 0)))
        m = {k: table[_TERM[k]] for k in ("j_vol", "j_rer")}
        m["j_rer_units"] = counts[_COUNT["j_rer_units"]]
        m.update({k: table[_TERM[k]] for k in ("j_gen", "r_vol", "r_rer", "r_gen")})
        m["n_violated"] = counts[_COUNT["n_violated"]]
        m.update({k: table[_TERM[k]] for k in ("penalty", "reward", "objective")})
        return m, dict(zip(FLAG_ROWS, flags)), reserve, pen

    def _rows(self, ok, p_ren, a_ren, quant, c_th, vm_bad, q_bad, br_bad, vm_load, p_load,
              p_th):
        """The tables of :func:`twin.arrays.metric_rows` completed by
        :func:`twin.arrays.metric_exp_terms`: (floats, counts, flags, reserve, penalty).
        Shapes are checked here: the compiled passes trust them."""
        f, flag = _floats, _flags
        ok = flag(ok)
        p_ren, a_ren, c_th, vm_load = f(p_ren), f(a_ren), f(c_th), f(vm_load)
        vm_bad, q_bad, br_bad = flag(vm_bad), flag(q_bad), flag(br_bad)
        b, n_r = p_ren.shape
        parts = quant if isinstance(quant, tuple) else (quant,)
        if len(parts) == 1:
            parts = (parts[0], np.zeros((b, 0, 1)))
        if len(parts) != 2:
            raise ValueError(f"quant: one array or a tuple of two (wind's, PV's), got "
                             f"{len(parts)} parts")
        q_w, q_s = f(parts[0]), f(parts[1])
        p_load, p_th = f(p_load), f(p_th)
        n_w = q_w.shape[1] if q_w.ndim == 3 else -1
        if not (ok.shape == (b,) and a_ren.shape == (b, n_r) and q_w.ndim == q_s.ndim == 3
                and q_w.shape[:2] == (b, n_w) and q_s.shape[:2] == (b, n_r - n_w)
                and q_w.shape[2] and q_s.shape[2] and c_th.ndim == vm_load.ndim == 2
                and q_bad.ndim == br_bad.ndim == 2 and vm_bad.shape == vm_load.shape
                and c_th.shape[0] == vm_load.shape[0] == q_bad.shape[0] == br_bad.shape[0]
                == p_load.shape[0] == p_th.shape[0] == b):
            raise ValueError("metrics: shapes do not fit: " + ", ".join(
                f"{k} {np.shape(x)}" for k, x in (
                    ("ok", ok), ("p_ren", p_ren), ("a_ren", a_ren), ("quant", q_w),
                    ("quant (PV)", q_s), ("c_th", c_th), ("vm_bad", vm_bad),
                    ("q_bad", q_bad), ("br_bad", br_bad), ("vm_load", vm_load),
                    ("p_load", p_load), ("p_th", p_th)))
                + " (rows B first; quant (B, n, Q >= 1), wind's then PV's)")
        table, counts, flags, reserve, pen, args = metric_rows(
            ok, p_ren, a_ren, q_w, q_s, c_th, vm_load, vm_bad, q_bad, br_bad, p_load, p_th,
            *self.c_mismatch)
        w = self.weights
        metric_exp_terms(table, counts, ok, np.exp(args), vm_load.shape[1], n_r,
                         c_th.shape[1], w["w_vol"], w["w_rer"], w["w_gen"], w["penalty"])
        return table, counts, flags, reserve, pen

    def grade(self, inp) -> dict[str, np.ndarray]:
        """The outputs for inputs ``inp`` (a mapping of this component's input ports).

        The step's whole computation, also called by :class:`twin.hour.HourModel`
        to score candidate setpoints with exactly the reward the run records.
        """
        cols = self._cols
        gen_p = inp["gen_p_mw"]
        lb = cols["load_bus"]
        table, counts, flags, _, _ = self._rows(
            inp["converged"], gen_p[:, cols["renewable"]],
            inp["p_avail_mw"][:, cols["renewable"]],
            (inp["wind_p_quantiles_mw"], inp["solar_p_quantiles_mw"]),  # renewable's order
            inp["thermal_cost_per_h"], inp["vm_violation"][:, lb], inp["gen_q_violation"],
            inp["branch_overload"], inp["vm_pu"][:, lb], inp["p_load_mw"],
            gen_p[:, cols["thermal"]])
        out = dict(zip(TERM_ROWS, table))
        out.update(zip(COUNT_ROWS, counts))
        out.update(zip(FLAG_ROWS, flags))
        failed = flags[_FLAG["power_balance"]]
        if failed.any():               # no operating point: no voltage term, no voltages
            out["r_vol"] = np.where(failed, 0.0, out["r_vol"])
            for k in ("j_vol", "vm_min_pu", "vm_max_pu"):
                out[k] = np.where(failed, np.nan, out[k])
        out["p_slack_mw"] = np.asarray(inp["slack_p_mw"], float)
        out["p_loss_mw"] = np.asarray(inp["p_loss_mw"], float)
        out["balance_error_mw"] = np.asarray(inp["balance_error_mw"], float)
        return {k: out[k] for k in OUTPUTS}


_TERM = {k: i for i, k in enumerate(TERM_ROWS)}
_COUNT = {k: i for i, k in enumerate(COUNT_ROWS)}
_FLAG = {k: i for i, k in enumerate(FLAG_ROWS)}


def _floats(x) -> np.ndarray:
    """``x`` as a C-contiguous float array (itself where it is one): what the passes take."""
    return np.ascontiguousarray(x, dtype=np.float64)


def _flags(x) -> np.ndarray:
    """``x`` as a C-contiguous bool array."""
    return np.ascontiguousarray(x, dtype=np.bool_)
