"""Wind farm: Weibull wind speed with hour-to-hour persistence, through a power curve.

Paper Sec. II assumes the wind speed follows a Weibull distribution; the
available power p^{W,ava}_{t,j} it implies enters the expected reserve and
penalty costs, Eqs. (wind_reserve_cost) and (wind-penalty-cost).

Model, per unit and scenario:

* a standard-normal AR(1) ``z_t = phi z_{t-1} + sqrt(1 - phi^2) eps_t``,
  ``z_0 ~ N(0, 1)`` drawn at setup;
* a diurnal and seasonal modulation applied **in the copula domain**,
  ``x_t = s(h) + r z_t`` with ``s`` a sum of two cosines of the hour of year
  ``h`` (zero mean over the year) and ``r = sqrt(1 - var_year(s))``, so that the
  year's ``x`` is N(0, 1) to within a fourth-cumulant term of order var(s)^2;
* a Gaussian copula to Weibull, ``V_t = c (-ln(1 - Phi(x_t)))^(1/k)``.

Why the copula domain: scaling ``c_t = c m(h)`` makes the year's speeds a scale
mixture of Weibulls whose fitted ``k`` drops by 2 % (k = 2) to 5 % (k = 3) at
the default amplitudes, enough to miss the configured distribution. A cosine of amplitude ``a`` on the
relative median speed is ``a k / 1.151`` in ``x`` (the slope of ln V at x = 0 is
``sqrt(2/pi) / (k ln 2)``), so the amplitudes still read as relative speed
swings, ``diurnal_amplitude = 0.08`` being about +-8 % of the median speed.

Persistence: the copula lowers correlation, so ``phi`` is calibrated once per
unit at construction. The lag-1 correlation of ``V = g(x)`` when ``(x, x')``
is standard bivariate normal with correlation ``rho_x`` is computed by a
64 x 64 Gauss-Hermite quadrature and solved for the target by Brent's method;
the year-pooled pair has ``rho_x = cov_year(s_t, s_{t+1}) + r^2 phi``, which
fixes ``phi``. The target is thus the sample lag-1 autocorrelation of one
year's speeds, modulation included.
"""

from __future__ import annotations

from typing import ClassVar, Mapping

import numpy as np
from numpy.polynomial.hermite_e import hermegauss
from scipy.special import log_ndtr, ndtri

from twin.arrays import shaped
from twin.components.base import HOURS_PER_YEAR, Component, Port

_HOUR = np.arange(HOURS_PER_YEAR)
_LOG_SLOPE_K = np.sqrt(2.0 / np.pi) / np.log(2.0)
"""k times d ln V / dx at the median (x = 0) of the copula transform."""
_GH_NODES, _GH_WEIGHTS = hermegauss(64)
_GH_WEIGHTS = _GH_WEIGHTS / _GH_WEIGHTS.sum()


# -- helpers shared with twin.components.solar ----------------------------------------------
def unit_arrays(problems: list[str], p_rated_mw, params: dict) -> tuple[int, dict]:
    """The number of units (from ``p_rated_mw``) and every parameter as one float per unit."""
    rated = np.asarray(p_rated_mw, dtype=float)
    if rated.ndim != 1 or rated.size == 0:
        problems.append(f"p_rated_mw: must be a 1-D array with one entry per unit, "
                        f"got shape {rated.shape}")
    n = rated.size
    values = {"p_rated_mw": p_rated_mw, **params}
    return n, {key: per_unit(problems, key, val, n) for key, val in values.items()}


def per_unit(problems: list[str], name: str, value, n: int) -> np.ndarray:
    """``value`` broadcast to one float per unit, shape (n,); a bad shape is noted in ``problems``."""
    arr = np.asarray(value, dtype=float)
    try:
        return np.broadcast_to(arr, (n,)).copy()
    except ValueError:
        problems.append(f"{name}: shape {arr.shape} does not broadcast to {n} units")
        return np.full(n, np.nan)


def check(problems: list[str], name: str, ok, requirement: str, value) -> None:
    """Note ``name: must be <requirement>`` when ``ok`` fails for any unit."""
    if not np.all(ok):
        problems.append(f"{name}: must be {requirement}, got {np.array2string(np.asarray(value))}")


def raise_problems(cls: str, name: str, problems: list[str]) -> None:
    """One ValueError listing every bad argument (STYLE principle 5)."""
    if problems:
        raise ValueError(f"{cls} {name!r}: " + "; ".join(problems))


def hours_to_advance(t_h: float, dt_h: float, t_published: float) -> int:
    """Hours the hourly process moves on when stepping at ``t_h`` (0 republishes the hour)."""
    if dt_h != 1.0:
        raise ValueError(f"dt_h = {dt_h!r}: weather components step hourly, dt_h must be 1.0")
    if not float(t_h).is_integer():
        raise ValueError(f"t_h = {t_h!r} is not a whole hour")
    n = int(t_h - t_published)
    if n < 0:
        raise ValueError(f"t_h = {t_h:g} is before the hour already published ({t_published:g})")
    return n


def availability(inputs: Mapping[str, np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """The ``available`` input as a (B, n) bool array; all True when never set."""
    if "available" not in inputs:
        return np.ones(shape, dtype=bool)
    return shaped(inputs["available"], shape, bool)


def quantile_rows(table: np.ndarray, hours: np.ndarray) -> np.ndarray:
    """The rows ``hours`` (B,) of a quantile table (8760, n, Q) whose hours are filled: with
    one scenario a view (a filled row is never written again), else a copy."""
    if hours.shape == (1,):
        h = int(hours[0])
        return table[h:h + 1]
    return table[hours]


def available_only(inputs: Mapping[str, np.ndarray], power: np.ndarray,
                   quantiles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``power`` (B, n) and ``quantiles`` (B, n, Q) with the units that are not
    :func:`availability` zeroed: the arrays themselves where every unit is (or the input
    was never set)."""
    if "available" not in inputs:
        return power, quantiles
    up = shaped(inputs["available"], power.shape, bool)
    if np.count_nonzero(up) == up.size:                   # up.all(), without its wrapper
        return power, quantiles
    return np.where(up, power, 0.0), np.where(up[..., None], quantiles, 0.0)


# -- physics ---------------------------------------------------------------------------------
BLOCK_H = 24
"""Hours of weather a component draws and transforms at once (a day); changes no number."""


class Ahead:
    """Rows of arrays for the hours ``t0_h + 1 .. t0_h + m`` (leading axis m), computed ahead.

    What a weather component drew and transformed before publishing it hour by hour; the
    arrays are never written after they are made, so a published row may be a view.
    """

    def __init__(self, t0_h: float, rows: dict[str, np.ndarray]) -> None:
        self.t0_h = float(t0_h)
        self.rows = rows
        self.last_h = self.t0_h + next(iter(rows.values())).shape[0]

    @classmethod
    def empty(cls, keys: tuple[str, ...], shape: tuple[int, ...]) -> "Ahead":
        """No rows yet (before setup)."""
        return cls(0.0, {k: np.zeros((0,) + shape) for k in keys})

    def row(self, key: str, t_h: float) -> np.ndarray:
        """The row of hour ``t_h`` (``t0_h < t_h <= last_h``)."""
        return self.rows[key][int(t_h - self.t0_h) - 1]

    def last(self, key: str, before: np.ndarray) -> np.ndarray:
        """The last row, or ``before`` (the state at ``t0_h``) when there are none."""
        a = self.rows[key]
        return a[-1] if a.shape[0] else before

    def after(self, key: str, t_h: float) -> np.ndarray:
        """The rows of the hours after ``t_h`` (what is drawn ahead of it)."""
        return self.rows[key][int(t_h - self.t0_h):]


def wind_power_mw(v_m_s, p_rated_mw, cut_in_m_s, rated_m_s, cut_out_m_s) -> np.ndarray:
    """Power curve: 0 below cut-in and from cut-out on, p_rated from rated to cut-out.

    Between cut-in and rated the power follows the kinetic power of the wind,
    ``p_rated (V^3 - vin^3) / (vr^3 - vin^3)``: cubic in V, continuous at both ends.
    """
    v = np.asarray(v_m_s, dtype=float)
    ramp = (v**3 - cut_in_m_s**3) / (rated_m_s**3 - cut_in_m_s**3)
    frac = np.where(v < cut_out_m_s, np.clip(ramp, 0.0, 1.0), 0.0)
    return p_rated_mw * frac


def weibull_of_normal(x, k, c=1.0) -> np.ndarray:
    """Gaussian copula to Weibull(k, c): ``c (-ln(1 - Phi(x)))^(1/k)``, stable in both tails."""
    return c * (-log_ndtr(-np.asarray(x, dtype=float))) ** (1.0 / k)


def speed_autocorr(rho_x: float, k: float) -> float:
    """Correlation of g(x), g(x') for standard bivariate normal (x, x') with correlation rho_x."""
    g1 = weibull_of_normal(_GH_NODES, k)
    x2 = rho_x * _GH_NODES[:, None] + np.sqrt(max(1.0 - rho_x**2, 0.0)) * _GH_NODES[None, :]
    mean = _GH_WEIGHTS @ g1
    var = _GH_WEIGHTS @ g1**2 - mean**2
    cross = _GH_WEIGHTS @ (g1[:, None] * weibull_of_normal(x2, k)) @ _GH_WEIGHTS
    return float((cross - mean**2) / var)


def copula_shift(k, diurnal_amplitude, diurnal_peak_hour, seasonal_amplitude,
                 seasonal_peak_day) -> np.ndarray:
    """The modulation s(h) in the copula domain for every hour of the year, shape (8760, n)."""
    diurnal = np.cos(2 * np.pi * ((_HOUR % 24)[:, None] - diurnal_peak_hour) / 24.0)
    seasonal = np.cos(2 * np.pi * ((_HOUR / 24.0)[:, None] - seasonal_peak_day) / 365.0)
    return (k / _LOG_SLOPE_K) * (diurnal_amplitude * diurnal + seasonal_amplitude * seasonal)


def calibrate_phi(target: float, k: float, shift: np.ndarray) -> float:
    """AR(1) coefficient of z giving the year's speeds the lag-1 autocorrelation ``target``."""
    from scipy.optimize import brentq  # where a calibration needs it: a 0.1-0.3 s import
    var_s = float(np.mean(shift**2))
    cov_s = float(np.mean(shift * np.roll(shift, -1)))
    lo, hi = -1 + 1e-9, 1 - 1e-9
    f_lo, f_hi = speed_autocorr(lo, k) - target, speed_autocorr(hi, k) - target
    if f_lo * f_hi > 0:
        raise ValueError(f"lag1_autocorr = {target:g} is out of reach for weibull_k = {k:g}")
    rho_x = brentq(lambda r: speed_autocorr(r, k) - target, lo, hi, xtol=1e-12)
    phi = (rho_x - cov_s) / (1.0 - var_s)
    if not -1 < phi < 1:
        raise ValueError(f"lag1_autocorr = {target:g} is below what the modulation alone gives; "
                         "lower diurnal_amplitude/seasonal_amplitude or raise lag1_autocorr")
    return float(phi)


class WindFarm(Component):
    """Wind units with correlated Weibull speeds (paper Sec. II, Eqs. (wind_reserve_cost),
    (wind-penalty-cost)).

    Inputs: ``available`` (B, n) bool, all True when never set; a unit that is
    not available (a fault) delivers ``p_avail_mw = 0`` and zero quantiles.

    Outputs for the hour of ``hour_of_year(t_h)``: ``wind_speed_m_s`` and
    ``p_avail_mw`` (B, n); ``p_quantiles_mw`` (B, n, Q), the midpoint quantiles
    ``u_q = (q + 0.5) / Q`` of the hour's marginal speed distribution (the
    modulated copula of the module docstring, not conditioned on the persistent
    state) through the power curve: the distribution f^W of the cost integrals.

    Stepping: hourly (``dt_h`` must be 1). After setup and after
    ``do_step(0, 1)`` the outputs describe the state drawn at setup; each later
    hour advances the AR(1) once, one ``standard_normal(n)`` per scenario.

    The weather does not depend on control, so it is drawn and transformed
    :data:`BLOCK_H` hours ahead (:class:`Ahead`): one ``standard_normal((BLOCK_H, n))``
    per scenario gives the same numbers as that many draws of ``(n,)``, and the
    elementwise arithmetic of a block row is that of the hour alone. The hour's
    ``available`` input still acts when the hour is published.
    """

    ports: ClassVar[tuple[Port, ...]] = (
        Port("available", "1", "input", ("unit",), "unit can deliver power; False is a fault"),
        Port("wind_speed_m_s", "m/s", "output", ("unit",), "hub-height wind speed of the hour"),
        Port("p_avail_mw", "MW", "output", ("unit",), "available power p^{W,ava} of the hour"),
        Port("p_quantiles_mw", "MW", "output", ("unit", "quantile"),
             "midpoint quantiles of the hour's available-power distribution f^W"),
    )

    def __init__(self, *, name: str, p_rated_mw, weibull_k=2.0, weibull_c_m_s=8.0,
                 lag1_autocorr=0.85, diurnal_amplitude=0.08, diurnal_peak_hour=15.0,
                 seasonal_amplitude=0.12, seasonal_peak_day=15.0, cut_in_m_s=3.0,
                 rated_m_s=12.0, cut_out_m_s=25.0, n_quantiles: int = 32) -> None:
        super().__init__(name)
        problems: list[str] = []
        n, unit = unit_arrays(problems, p_rated_mw, {
            "weibull_k": weibull_k, "weibull_c_m_s": weibull_c_m_s,
            "lag1_autocorr": lag1_autocorr, "diurnal_amplitude": diurnal_amplitude,
            "diurnal_peak_hour": diurnal_peak_hour, "seasonal_amplitude": seasonal_amplitude,
            "seasonal_peak_day": seasonal_peak_day, "cut_in_m_s": cut_in_m_s,
            "rated_m_s": rated_m_s, "cut_out_m_s": cut_out_m_s})
        for key in ("p_rated_mw", "weibull_k", "weibull_c_m_s", "cut_in_m_s"):
            check(problems, key, unit[key] > 0, "> 0", unit[key])
        check(problems, "rated_m_s", unit["rated_m_s"] > unit["cut_in_m_s"], "> cut_in_m_s",
              unit["rated_m_s"])
        check(problems, "cut_out_m_s", unit["cut_out_m_s"] > unit["rated_m_s"], "> rated_m_s",
              unit["cut_out_m_s"])
        check(problems, "lag1_autocorr", np.abs(unit["lag1_autocorr"]) < 1, "in (-1, 1)",
              unit["lag1_autocorr"])
        for key in ("diurnal_amplitude", "seasonal_amplitude"):
            check(problems, key, (unit[key] >= 0) & (unit[key] < 0.5), "in [0, 0.5)", unit[key])
        if int(n_quantiles) != n_quantiles or n_quantiles < 1:
            problems.append(f"n_quantiles: must be a positive integer, got {n_quantiles!r}")
        raise_problems(type(self).__name__, name, problems)

        self.n_units = n
        self.n_quantiles = int(n_quantiles)
        self.p_rated_mw = unit["p_rated_mw"]
        self.weibull_k = unit["weibull_k"]
        self.weibull_c_m_s = unit["weibull_c_m_s"]
        self.lag1_autocorr = unit["lag1_autocorr"]
        self.cut_in_m_s, self.rated_m_s = unit["cut_in_m_s"], unit["rated_m_s"]
        self.cut_out_m_s = unit["cut_out_m_s"]
        self._shift = copula_shift(self.weibull_k, unit["diurnal_amplitude"],
                                   unit["diurnal_peak_hour"], unit["seasonal_amplitude"],
                                   unit["seasonal_peak_day"])
        var_s = np.mean(self._shift**2, axis=0)
        if np.any(var_s >= 0.5):
            raise_problems(type(self).__name__, name, [
                "diurnal_amplitude, seasonal_amplitude: too large for weibull_k "
                f"(copula-domain variance {np.array2string(var_s)} must stay below 0.5)"])
        self._scale = np.sqrt(1.0 - var_s)
        self.phi = np.array([calibrate_phi(self.lag1_autocorr[i], self.weibull_k[i],
                                           self._shift[:, i]) for i in range(n)])
        self._u_normal = ndtri((np.arange(self.n_quantiles) + 0.5) / self.n_quantiles)
        # the quantile points depend on the hour of the year alone: computed a day at a time
        # on first use, kept for the run (HOURS_PER_YEAR x n x Q; pages are touched as filled)
        self._p_q = np.empty((HOURS_PER_YEAR, n, self.n_quantiles))
        self._p_q_day_ready = np.zeros(HOURS_PER_YEAR // 24, dtype=bool)
        self._z = np.zeros((0, n))
        self._t_pub = 0.0
        self._ahead = Ahead.empty(("eps", "z"), (0, n))

    # -- protocol ---------------------------------------------------------------------------
    def _setup(self) -> None:
        self._z = np.stack([rng.standard_normal(self.n_units) for rng in self.rngs])
        self._t_pub = 0.0
        self._ahead = self._block(0.0, self._z, np.zeros((0, self.n_scenarios, self.n_units)))
        self._publish(0.0)

    def _step(self, t_h: float, dt_h: float) -> None:
        hours_to_advance(t_h, dt_h, self._t_pub)
        while t_h > self._ahead.last_h:
            eps = np.stack([rng.standard_normal((BLOCK_H, self.n_units)) for rng in self.rngs],
                           axis=1)                                        # (BLOCK_H, B, n)
            self._ahead = self._block(self._ahead.last_h, self._ahead.last("z", self._z), eps)
        if t_h > self._t_pub:
            self._z = self._ahead.row("z", t_h)
        self._t_pub = float(t_h)
        self._publish(t_h)

    def _get_state(self) -> dict:
        return {"z": self._z.copy(), "t_published_h": self._t_pub,
                "eps_ahead": self._ahead.after("eps", self._t_pub).copy()}

    def _set_state(self, state: Mapping) -> None:
        self._z = np.array(state["z"], dtype=float).reshape(self.n_scenarios, self.n_units)
        self._t_pub = float(state["t_published_h"])
        # drawn before the state was saved, for the hours after it (none in an older state)
        eps = np.array(state.get("eps_ahead", np.zeros((0, self.n_scenarios, self.n_units))),
                       dtype=float).reshape(-1, self.n_scenarios, self.n_units)
        self._ahead = self._block(self._t_pub, self._z, eps)
        self._publish(self._t_pub)

    def _block(self, t0_h: float, z0: np.ndarray, eps: np.ndarray) -> "Ahead":
        """The hours ``t0_h + 1 ..`` after state ``z0`` for the innovations ``eps`` (m, B, n):
        their AR(1) states, speeds and power (before availability)."""
        innovation = np.sqrt(1.0 - self.phi**2)
        z = np.empty_like(eps)
        for j in range(eps.shape[0]):
            z0 = self.phi * z0 + innovation * eps[j]
            z[j] = z0
        t = t0_h + 1 + np.arange(eps.shape[0])
        hours = (self.start_h[None, :] + t.astype(np.int64)[:, None]) % HOURS_PER_YEAR
        speed, power = self._speed_power(hours, z)
        self._fill_days(hours)                # the block's hours publish without a check
        return Ahead(t0_h, {"eps": eps, "z": z, "speed": speed, "power": power, "hours": hours})

    def _speed_power(self, hours: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Speed and power-curve output for states ``z`` at hours of year ``hours`` (z's lead axes)."""
        speed = weibull_of_normal(self._shift[hours] + self._scale * z, self.weibull_k,
                                  self.weibull_c_m_s)
        curve = (self.p_rated_mw, self.cut_in_m_s, self.rated_m_s, self.cut_out_m_s)
        return speed, wind_power_mw(speed, *curve)

    # -- outputs ----------------------------------------------------------------------------
    def _publish(self, t_h: float) -> None:
        if t_h > self._ahead.t0_h:            # an hour of the block: its days are filled
            ahead = self._ahead
            speed, power = ahead.row("speed", t_h), ahead.row("power", t_h)
            quantiles = quantile_rows(self._p_q, ahead.row("hours", t_h))
        else:                                 # the hour drawn at setup or saved in a state
            hours = self.hour_of_year(t_h)
            speed, power = self._speed_power(hours, self._z)
            self._fill_days(hours)
            quantiles = self._p_q[hours]
        power, quantiles = available_only(self._in, power, quantiles)
        self._out = {"wind_speed_m_s": speed, "p_avail_mw": power, "p_quantiles_mw": quantiles}

    def _fill_days(self, hours: np.ndarray) -> None:
        """Fill the quantile table (``_p_q``, (8760, n, Q)) for the days of ``hours`` (any
        shape) not filled yet: the units' power at the Q quantile points of each hour, the
        power curve of the Weibull quantiles of the hour's copula shift, a day of the year at
        a time (the same elementwise arithmetic as an hour alone, so the same bits)."""
        days = hours // 24
        ready = self._p_q_day_ready[days]
        for d in ([] if ready.all() else np.unique(days[~ready])):
            h = np.arange(24 * d, 24 * d + 24)
            x_q = self._shift[h][..., None] + self._scale[:, None] * self._u_normal  # (24, n, Q)
            speed_q = weibull_of_normal(x_q, self.weibull_k[:, None], self.weibull_c_m_s[:, None])
            self._p_q[h] = wind_power_mw(speed_q, *(a[:, None] for a in (
                self.p_rated_mw, self.cut_in_m_s, self.rated_m_s, self.cut_out_m_s)))
            self._p_q_day_ready[d] = True
