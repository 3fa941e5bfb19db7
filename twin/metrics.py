"""Costs, rewards and evaluation metrics of the paper, as pure vectorised functions.

Every array carries leading axes (a scenario axis B, and for evaluation a time
axis T before it); every reduction runs along the last axis only, so a row of a
batch gives bit for bit what that row gives alone.

What twin computes
------------------
Per hour and scenario, with N_L load buses, N_T thermal, N_W wind and N_S solar
units (N_R = N_W + N_S):

- ``J_vol = sqrt(sum_n (1 - |V_n|)^2)`` over load buses, Eq. (voltage_flcutuation_editor_comment2).
- ``J_RER = sum_j p_act_j / p_avail_j``, Eq. (renewable_accommdation). A unit with
  nothing available (night PV, calm wind) counts 1: nothing was curtailed.
- ``J_gen = sum C_T + sum (C_r + C_p)``, Eq. (gen_cost), with Eq. (thermal_gen_cost)
  and the mismatch costs of Eqs. (wind_reserve_cost)-(solar-penalty-cost).
- ``r = w_vol sqrt(sum exp(-(1-|V|)^2)) + w_RER sum exp(p_act/p_avail)
  + w_gen (sum exp(-C_T) + sum exp(-(C_r+C_p))) - 10 * (violated classes)``,
  Eq. (reward_func) and the penalty paragraph after it (Sec. III-B).
- ``objective = w_vol/N_L J_vol - w_RER/N_R J_RER + w_gen/(N_T+N_R) J_gen``,
  the per-hour term of Eq. (optimization_obj); lower is better.

Over N_eval episodes of T_end hours, Eq. (SCORE): ``SCORE`` is the mean episode
sum of r; ``alpha_vol = mean(J_vol / N_L)`` and ``alpha_RER = mean(J_RER / N_R)``,
both x100 %. Eq. (SCORE) writes alpha_vol without /N_L; twin divides by N_L as
Eq. (optimization_obj) does, because the paper's best values (~0.2 %) then mean
an RMS load-voltage deviation of 0.012-0.022 p.u., while without it they mean
0.0002-0.0004 p.u. Neither reading is plausible for every row of Table
(eval_res): with /N_L, HHO's and GWO's 1.5-3.0 % mean RMS deviations of
0.09-0.33 p.u., far outside the +-5 % limits. Read as ``J_vol/sqrt(N_L)`` (the
RMS deviation itself) every row is plausible (0.2-3 % of 1 p.u.);
:func:`evaluation_summary` also returns that, as ``vol_rms_percent``. alpha_RER = J_RER/N_R lies in [0, 100] %, consistent with the
reported 77-95 %; without /N_R it would reach 1000-3000 %.

The paper's SCOREs exceed what its own reward can give. No violation and every
term at its best (|V| = 1, full accommodation, zero cost) give the hourly
maximum :func:`reward_bounds` = sqrt(N_L) + e N_R + 0.01 (N_T + N_R); times T_end
= 100 hours (N_L = load buses / all buses of Table (ieee_model)):

=========  ==============  =================  ================================
system     N_T/N_W/N_S     max 100-h SCORE    Table (eval_res) best ("Ours")
=========  ==============  =================  ================================
33-bus     2/5/5           3296 / 3305        4015  (22 % above)
69-bus     3/10/10         6284 / 6290        7757  (23 % above)
118-bus    4/15/15         9270 / 9275        14384 (55 % above)
=========  ==============  =================  ================================

IP and LQP (33-, 69-, 118-bus) and HHO on 33-bus exceed it too. So the
published SCOREs cannot come from Eq. (reward_func) as printed with T_end = 100;
they would fit if the voltage term had no square root (maxima 5930 / 12260 /
19889), which is a guess. twin computes Eq. (reward_func) as printed; its
SCOREs are comparable with each other, not with the paper's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from twin.arrays import mismatch_rows
from twin.arrays import row_sum as _sum

__all__ = ["thermal_cost", "mismatch_costs", "hourly_metrics",
           "evaluation_summary", "reward_bounds"]


def thermal_cost(p_mw: np.ndarray, a: float | np.ndarray = 0.0175, b: float | np.ndarray = 1.75,
                 c: float | np.ndarray = 0.0, *, on: np.ndarray | None = None) -> np.ndarray:
    """Fuel cost ``a p^2 + b p + c`` of each thermal unit, Eq. (thermal_gen_cost).

    ``p_mw`` is the actual output, any shape (e.g. (B, N_T)); ``on`` (same
    shape, bool) marks committed units: a unit that is off costs 0, no-load
    cost ``c`` included. ``a``, ``b``, ``c``: one for all or one per unit; defaults are
    Table (parameters).
    """
    p = np.asarray(p_mw, dtype=float)
    cost = (a * p + b) * p + c
    if on is None:
        return cost
    return np.where(np.asarray(on, dtype=bool), cost, 0.0)


def mismatch_costs(p_sched_mw: np.ndarray, p_quantiles_mw: np.ndarray,
                   c_reserve: float = 1.5, c_penalty: float = 3.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Expected reserve and penalty cost of renewable units, Eqs. (wind_reserve_cost)-(solar-penalty-cost).

    The paper's ``p_bar`` in these equations is the scheduled output; twin
    takes the dispatched p (``p_sched_mw``, (B, n)). W is the unit's available
    power, a random variable given by Q equally weighted quantile points
    (``p_quantiles_mw``, (B, n, Q), from the Weibull wind / lognormal solar
    models; atoms at 0 or rated power are simply repeated points).

    - Reserve (overestimation, W < p): the integral of (p - W) f(W) from the
      minimum output to p is ``E[(p - W)^+]``; cost ``c_reserve * E[(p - W)^+]``.
    - Penalty (underestimation, W > p): ``c_penalty * E[(W - p)^+]``.

    Each integral becomes the mean over the Q points (a quadrature in
    probability). Defaults c^r = 1.5, c^p = 3 are Table (parameters). Returns
    ``(reserve, penalty)``, each shaped like ``p_sched_mw``.
    """
    p = np.asarray(p_sched_mw, dtype=float)
    w = np.asarray(p_quantiles_mw, dtype=float)
    if w.ndim != p.ndim + 1 or w.shape[:-1] != p.shape or w.shape[-1] == 0:
        raise ValueError(f"p_quantiles_mw has shape {w.shape}; expected {p.shape + ('Q',)} "
                         f"with Q >= 1 (one row of quantile points per scheduled unit)")
    rows = p.size
    reserve, penalty = np.empty(rows), np.empty(rows)
    mismatch_rows(np.ascontiguousarray(p).reshape(rows),
                   np.ascontiguousarray(w).reshape(rows, w.shape[-1]),
                   float(c_reserve), float(c_penalty), reserve, penalty)
    return reserve.reshape(p.shape), penalty.reshape(p.shape)



def hourly_metrics(*, vm_load_pu: np.ndarray, p_act_ren_mw: np.ndarray,
                   p_avail_ren_mw: np.ndarray, thermal_cost: np.ndarray,
                   ren_cost: np.ndarray, violations: Mapping[str, np.ndarray],
                   w_vol: float = 1.0, w_rer: float = 1.0, w_gen: float = 0.01,
                   penalty: float = -10.0) -> dict[str, np.ndarray]:
    """One hour's metrics, reward terms and objective for every scenario.

    Inputs have leading axes L (B, or (T, B)) then the unit axis:
    ``vm_load_pu`` (L, N_L) load-bus voltage magnitudes; ``p_act_ren_mw`` and
    ``p_avail_ren_mw`` (L, N_W+N_S) actual and available renewable output (the
    caller keeps 0 <= act <= avail); ``thermal_cost`` (L, N_T) from
    :func:`thermal_cost`; ``ren_cost`` (L, N_W+N_S) reserve + penalty from
    :func:`mismatch_costs`; ``violations`` maps each constraint class to an
    (L,) bool array: the classes of the paper's penalty paragraph, e.g.
    ``load_voltage`` (Eq. cons_load_voltage), ``gen_q`` (reactive limits),
    ``branch_rating`` (Eq. cons_branch_flow), ``power_balance`` (a power flow
    that did not converge). Each violated class adds ``penalty`` (-10) once,
    however many buses or units break it.

    Returns (L,) arrays: ``j_vol``, ``j_rer``, ``j_gen`` (Eqs.
    voltage_flcutuation_editor_comment2, renewable_accommdation, gen_cost);
    ``j_rer_units``, the number of units with p_avail > 0 (the others count
    ratio 1); ``r_vol``, ``r_rer``, ``r_gen``, the weighted terms of
    Eq. (reward_func); ``n_violated``; ``penalty`` (= penalty * n_violated);
    ``reward``, their sum; ``objective``, the hour's term of Eq.
    (optimization_obj). A thermal unit that is off costs 0, so it adds
    exp(0) = 1 to r_gen, as the paper's sum over all N_T units implies.
    """
    vm = np.asarray(vm_load_pu, dtype=float)
    act = np.asarray(p_act_ren_mw, dtype=float)
    avail = np.asarray(p_avail_ren_mw, dtype=float)
    c_t = np.asarray(thermal_cost, dtype=float)
    c_r = np.asarray(ren_cost, dtype=float)
    lead = vm.shape[:-1]
    for name, x in (("p_act_ren_mw", act), ("p_avail_ren_mw", avail),
                    ("thermal_cost", c_t), ("ren_cost", c_r)):
        if x.shape[:-1] != lead:
            raise ValueError(f"{name} has leading shape {x.shape[:-1]}; vm_load_pu has {lead}")
    if avail.shape != act.shape or c_r.shape != act.shape:
        raise ValueError(f"p_act_ren_mw {act.shape}, p_avail_ren_mw {avail.shape} and "
                         f"ren_cost {c_r.shape} must have the same shape (one column per unit)")

    dev2 = (1.0 - vm) ** 2
    has = avail > 0.0
    ratio = np.divide(act, avail, out=np.ones_like(act), where=has)
    j_vol = np.sqrt(_sum(dev2))
    j_rer = _sum(ratio)
    j_gen = _sum(c_t) + _sum(c_r)

    r_vol = w_vol * np.sqrt(_sum(np.exp(-dev2)))
    r_rer = w_rer * _sum(np.exp(ratio))
    r_gen = w_gen * (_sum(np.exp(-c_t)) + _sum(np.exp(-c_r)))

    n_violated = np.zeros(lead, dtype=np.int64)
    for name, flag in violations.items():
        flag = np.asarray(flag, dtype=bool)
        if flag.shape != lead:
            raise ValueError(f"violations[{name!r}] has shape {flag.shape}; expected {lead}")
        n_violated += flag
    pen = penalty * n_violated

    n_l, n_r, n_t = vm.shape[-1], act.shape[-1], c_t.shape[-1]
    # max(.., 1): a system without renewables (or thermal units) has an empty sum, not 0/0.
    objective = (w_vol / max(n_l, 1) * j_vol - w_rer / max(n_r, 1) * j_rer
                 + w_gen / max(n_t + n_r, 1) * j_gen)
    return {"j_vol": j_vol, "j_rer": j_rer, "j_rer_units": _sum(has.astype(np.int64)),
            "j_gen": j_gen, "r_vol": r_vol, "r_rer": r_rer, "r_gen": r_gen,
            "n_violated": n_violated, "penalty": pen,
            "reward": r_vol + r_rer + r_gen + pen, "objective": objective}


def evaluation_summary(reward: np.ndarray, j_vol: np.ndarray, j_rer: np.ndarray,
                       n_load: int, n_ren: int) -> dict[str, float | int | np.ndarray]:
    """SCORE, alpha_vol and alpha_RER of an evaluation, Eq. (SCORE).

    ``reward``, ``j_vol``, ``j_rer`` are (T, B): T_end hours of B = N_eval
    episodes. Returns ``score`` (mean over episodes of the episode's summed
    reward), ``score_std`` (population std of those sums), ``episode_scores``
    (B,), ``alpha_vol_percent`` = mean J_vol / N_L x 100 (normalised by N_L as
    in Eq. optimization_obj, not as Eq. SCORE prints it; see the module
    docstring), ``vol_rms_percent`` = mean J_vol / sqrt(N_L) x 100 (the RMS
    load-voltage deviation), ``alpha_rer_percent`` = mean J_RER / (N_W+N_S)
    x 100, ``n_episodes`` and ``episode_hours``. Hours whose ``j_vol`` is NaN (no
    operating point: the power flow did not converge) are left out of the alpha_vol
    means; their reward (the power-balance penalty) still counts in SCORE.
    """
    r = np.asarray(reward, dtype=float)
    jv = np.asarray(j_vol, dtype=float)
    jr = np.asarray(j_rer, dtype=float)
    if r.ndim != 2 or jv.shape != r.shape or jr.shape != r.shape:
        raise ValueError(f"reward {r.shape}, j_vol {jv.shape}, j_rer {jr.shape}: "
                         f"expected three arrays of the same shape (T hours, B episodes)")
    if n_load < 1 or n_ren < 1:
        raise ValueError(f"n_load = {n_load}, n_ren = {n_ren}: both must be >= 1")
    episode = _sum(r.T)
    return {"score": float(np.mean(episode)), "score_std": float(np.std(episode)),
            "episode_scores": episode,
            "alpha_vol_percent": _mean_defined(jv) / n_load * 100.0,
            "vol_rms_percent": _mean_defined(jv) / math.sqrt(n_load) * 100.0,
            "alpha_rer_percent": float(np.mean(jr)) / n_ren * 100.0,
            "n_episodes": r.shape[1], "episode_hours": r.shape[0]}


def _mean_defined(x: np.ndarray) -> float:
    """Mean over the hours that have a value: an hour without an operating point (a power
    flow that did not converge) has no voltage deviation, NaN, and is left out."""
    ok = np.isfinite(x)
    return float(np.mean(x[ok])) if ok.any() else math.nan


def reward_bounds(n_load: int, n_wind: int, n_solar: int, n_thermal: int, *,
                  w_vol: float = 1.0, w_rer: float = 1.0, w_gen: float = 0.01) -> float:
    """The largest hourly reward of Eq. (reward_func): |V| = 1, full accommodation, zero cost, no violation.

    ``w_vol sqrt(N_L) + w_RER e (N_W+N_S) + w_gen (N_T+N_W+N_S)``; times T_end
    it bounds SCORE (see the module docstring for the paper's systems).
    """
    n_ren = n_wind + n_solar
    return w_vol * math.sqrt(n_load) + w_rer * math.e * n_ren + w_gen * (n_thermal + n_ren)
