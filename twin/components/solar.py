"""Solar PV: clear-sky irradiance from solar geometry times a lognormal clearness.

Paper Sec. II assumes the solar irradiance follows a lognormal distribution;
the available power p^{S,ava}_{t,k} it implies enters the expected reserve and
penalty costs, Eqs. (solar_reserve_cost) and (solar-penalty-cost).

Model, per unit and scenario, for hour ``h`` of the year (covering h:00 to
h+1:00, evaluated at mid-hour, solar time = clock time):

* declination (Cooper) ``delta = 23.45 deg sin(2 pi (284 + n) / 365)``, n the
  1-based day of year; hour angle ``omega = 15 deg (h mod 24 + 0.5 - 12)``;
* ``cos z = sin(lat) sin(delta) + cos(lat) cos(delta) cos(omega)``;
* clear-sky GHI (Haurwitz) ``1098 cos z exp(-0.057 / cos z)`` W/m^2 for
  ``cos z > 0``, else 0;
* clearness ``kappa = min(exp(y_d + sigma_h e_h), kappa_max)`` with ``y_d`` the
  daily log-clearness, an AR(1) across days with stationary law
  N(mu, sigma^2) and lag ``daily_autocorr``, advanced when the day changes, and
  ``e_h`` hourly standard-normal noise;
* irradiance ``G = GHI_clear kappa`` and power ``p_rated min(G / G_stc, 1)``:
  exactly zero at night.
"""

from __future__ import annotations

from typing import ClassVar, Mapping

import numpy as np
from scipy.special import ndtr, ndtri

from twin.components.base import HOURS_PER_YEAR, Component, Port
from twin.components.wind import (BLOCK_H, Ahead, available_only, check, hours_to_advance,
                                   per_unit, quantile_rows, raise_problems, unit_arrays)

DEFAULT_MEAN_CLEARNESS = 0.7
"""Mean clearness (after clipping) that the default ``clearness_mu`` gives."""


def cos_zenith(hour_of_year, latitude_deg) -> np.ndarray:
    """Cosine of the solar zenith angle at mid-hour; broadcasts hour against latitude."""
    hour = np.asarray(hour_of_year)
    day = hour // 24 + 1
    decl = np.deg2rad(23.45) * np.sin(2 * np.pi * (284 + day) / 365.0)
    omega = np.deg2rad(15.0 * (hour % 24 + 0.5 - 12.0))
    lat = np.deg2rad(latitude_deg)
    return np.sin(lat) * np.sin(decl) + np.cos(lat) * np.cos(decl) * np.cos(omega)


def clear_sky_ghi_w_m2(hour_of_year, latitude_deg) -> np.ndarray:
    """Haurwitz clear-sky global horizontal irradiance, 0 when the sun is down."""
    cosz = cos_zenith(hour_of_year, latitude_deg)
    safe = np.where(cosz > 0, cosz, 1.0)
    return np.where(cosz > 0, 1098.0 * safe * np.exp(-0.057 / safe), 0.0)


def clipped_lognormal_mean(mu: float, sigma: float, cap: float) -> float:
    """E[min(exp(Y), cap)] for Y ~ N(mu, sigma^2)."""
    log_cap = np.log(cap)
    return float(np.exp(mu + sigma**2 / 2) * ndtr((log_cap - mu - sigma**2) / sigma)
                 + cap * (1.0 - ndtr((log_cap - mu) / sigma)))


def mu_for_mean_clearness(mean: float, sigma: float, cap: float) -> float:
    """The log-clearness location giving a clipped mean clearness ``mean`` (needs mean < cap)."""
    from scipy.optimize import brentq  # where a calibration needs it: a 0.1-0.3 s import
    lo, hi = np.log(mean) - sigma**2 / 2 - 10.0, np.log(cap) + 10.0 * sigma
    return float(brentq(lambda mu: clipped_lognormal_mean(mu, sigma, cap) - mean, lo, hi,
                        xtol=1e-12))


class SolarPV(Component):
    """PV units with lognormal clearness (paper Sec. II, Eqs. (solar_reserve_cost),
    (solar-penalty-cost)).

    Inputs: ``available`` (B, n) bool, all True when never set; a unit that is
    not available (a fault) delivers ``p_avail_mw = 0`` and zero quantiles.

    Outputs for the hour of ``hour_of_year(t_h)``: ``irradiance_w_m2`` and
    ``p_avail_mw`` (B, n); ``p_quantiles_mw`` (B, n, Q), the midpoint quantiles
    ``u_q = (q + 0.5) / Q`` of the hour's marginal clearness, lognormal with
    ``sqrt(clearness_sigma^2 + hourly_sigma^2)`` and clipped (not conditioned on
    the day's state), times the clear-sky GHI through the power map: the
    distribution f^S of the cost integrals; zero at night.

    Stepping: hourly (``dt_h`` must be 1). After setup and after
    ``do_step(0, 1)`` the outputs describe the state drawn at setup; each later
    hour draws one ``standard_normal((2, n))`` per scenario (row 0 the daily
    innovation, used only when the day changes; row 1 the hourly noise), drawn and
    transformed :data:`twin.components.wind.BLOCK_H` hours ahead as the wind farm's are
    (one ``standard_normal((BLOCK_H, 2, n))``: the same numbers); the hour's ``available``
    input acts when the hour is published. The quantile points depend on the hour of the
    year alone and are computed a day of the year at a time, on first use.
    """

    ports: ClassVar[tuple[Port, ...]] = (
        Port("available", "1", "input", ("unit",), "unit can deliver power; False is a fault"),
        Port("irradiance_w_m2", "W/m2", "output", ("unit",), "global horizontal irradiance"),
        Port("p_avail_mw", "MW", "output", ("unit",), "available power p^{S,ava} of the hour"),
        Port("p_quantiles_mw", "MW", "output", ("unit", "quantile"),
             "midpoint quantiles of the hour's available-power distribution f^S"),
    )

    def __init__(self, *, name: str, p_rated_mw, latitude_deg=35.0, clearness_mu=None,
                 clearness_sigma=0.35, daily_autocorr=0.6, hourly_sigma=0.1,
                 clearness_max=1.1, stc_irradiance_w_m2=1000.0, n_quantiles: int = 32) -> None:
        super().__init__(name)
        problems: list[str] = []
        n, unit = unit_arrays(problems, p_rated_mw, {
            "latitude_deg": latitude_deg,
            "clearness_sigma": clearness_sigma, "daily_autocorr": daily_autocorr,
            "hourly_sigma": hourly_sigma, "clearness_max": clearness_max,
            "stc_irradiance_w_m2": stc_irradiance_w_m2})
        for key in ("p_rated_mw", "clearness_sigma", "clearness_max", "stc_irradiance_w_m2"):
            check(problems, key, unit[key] > 0, "> 0", unit[key])
        check(problems, "latitude_deg", np.abs(unit["latitude_deg"]) <= 90, "in [-90, 90]",
              unit["latitude_deg"])
        check(problems, "daily_autocorr", np.abs(unit["daily_autocorr"]) < 1, "in (-1, 1)",
              unit["daily_autocorr"])
        check(problems, "hourly_sigma", unit["hourly_sigma"] >= 0, ">= 0", unit["hourly_sigma"])
        if clearness_mu is None:
            check(problems, "clearness_max", unit["clearness_max"] > DEFAULT_MEAN_CLEARNESS,
                  f"> {DEFAULT_MEAN_CLEARNESS} when clearness_mu is left to its default",
                  unit["clearness_max"])
        if int(n_quantiles) != n_quantiles or n_quantiles < 1:
            problems.append(f"n_quantiles: must be a positive integer, got {n_quantiles!r}")
        raise_problems(type(self).__name__, name, problems)

        self.n_units = n
        self.n_quantiles = int(n_quantiles)
        self.p_rated_mw = unit["p_rated_mw"]
        self.stc_irradiance_w_m2 = unit["stc_irradiance_w_m2"]
        self.clearness_sigma = unit["clearness_sigma"]
        self.daily_autocorr = unit["daily_autocorr"]
        self.hourly_sigma = unit["hourly_sigma"]
        self.clearness_max = unit["clearness_max"]
        sigma_total = np.hypot(self.clearness_sigma, self.hourly_sigma)
        if clearness_mu is None:
            self.clearness_mu = np.array([
                mu_for_mean_clearness(DEFAULT_MEAN_CLEARNESS, sigma_total[i],
                                      self.clearness_max[i]) for i in range(n)])
        else:
            self.clearness_mu = per_unit(problems, "clearness_mu", clearness_mu, n)
            raise_problems(type(self).__name__, name, problems)
        self._ghi_clear = clear_sky_ghi_w_m2(np.arange(HOURS_PER_YEAR)[:, None],
                                             unit["latitude_deg"])             # (8760, n)
        self._log_kappa_q = (self.clearness_mu[:, None] + sigma_total[:, None]
                             * ndtri((np.arange(self.n_quantiles) + 0.5) / self.n_quantiles))
        # the clearness quantile points: constants of the units
        self._kappa_q = np.minimum(np.exp(self._log_kappa_q), self.clearness_max[:, None])
        self._p_q = np.empty((HOURS_PER_YEAR, n, self.n_quantiles))
        self._p_q_day_ready = np.zeros(HOURS_PER_YEAR // 24, dtype=bool)
        self._y = np.zeros((0, n))
        self._e = np.zeros((0, n))
        self._t_pub = 0.0
        self._ahead = Ahead.empty(("eps", "y", "e"), (0, n))

    # -- protocol ---------------------------------------------------------------------------
    def _draw(self, shape: tuple[int, ...] = ()) -> np.ndarray:
        """``shape`` + (2, n) standard normals per scenario, shape ``shape`` + (2, B, n)."""
        return np.stack([rng.standard_normal(shape + (2, self.n_units)) for rng in self.rngs],
                        axis=len(shape) + 1)

    def _setup(self) -> None:
        draw = self._draw()
        self._y = self.clearness_mu + self.clearness_sigma * draw[0]
        self._e = draw[1]
        self._t_pub = 0.0
        self._ahead = self._block(0.0, self._y, self._e, self._draw((0,)))
        self._publish(0.0)

    def _step(self, t_h: float, dt_h: float) -> None:
        hours_to_advance(t_h, dt_h, self._t_pub)
        while t_h > self._ahead.last_h:
            a = self._ahead
            self._ahead = self._block(a.last_h, a.last("y", self._y), a.last("e", self._e),
                                      self._draw((BLOCK_H,)))
        if t_h > self._t_pub:
            self._y, self._e = self._ahead.row("y", t_h), self._ahead.row("e", t_h)
        self._t_pub = float(t_h)
        self._publish(t_h)

    def _block(self, t0_h: float, y: np.ndarray, e: np.ndarray, draws: np.ndarray) -> Ahead:
        """The hours ``t0_h + 1 ..`` after the state ``y``, ``e`` for the draws (m, 2, B, n):
        the daily log-clearness and hourly noise of each, its irradiance and power (before
        availability)."""
        psi = self.daily_autocorr
        innovation = self.clearness_sigma * np.sqrt(1.0 - psi**2)
        m = draws.shape[0]
        t = (t0_h + 1 + np.arange(m)).astype(np.int64)
        hours = (self.start_h[None, :] + t[:, None]) % HOURS_PER_YEAR           # (m, B)
        ys = np.empty((m,) + y.shape)
        for j in range(m):
            ar = self.clearness_mu + psi * (y - self.clearness_mu) + innovation * draws[j, 0]
            y = np.where((hours[j] % 24 == 0)[:, None], ar, y)
            ys[j] = y
        es = np.ascontiguousarray(draws[:, 1])
        irradiance, power = self._irradiance_power(hours, ys, es)
        self._fill_days(hours)                # the block's hours publish without a check
        return Ahead(t0_h, {"eps": draws, "y": ys, "e": es, "irradiance": irradiance,
                            "power": power, "hours": hours})

    def _irradiance_power(self, hours: np.ndarray, y: np.ndarray, e: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Irradiance and power for the states ``y``, ``e`` at hours of year ``hours``."""
        kappa = np.minimum(np.exp(y + self.hourly_sigma * e), self.clearness_max)
        irradiance = self._ghi_clear[hours] * kappa
        return irradiance, self.p_rated_mw * np.minimum(irradiance / self.stc_irradiance_w_m2,
                                                        1.0)

    def _get_state(self) -> dict:
        return {"log_clearness_day": self._y.copy(), "hourly_noise": self._e.copy(),
                "t_published_h": self._t_pub,
                "draws_ahead": self._ahead.after("eps", self._t_pub).copy()}

    def _set_state(self, state: Mapping) -> None:
        shape = (self.n_scenarios, self.n_units)
        self._y = np.array(state["log_clearness_day"], dtype=float).reshape(shape)
        self._e = np.array(state["hourly_noise"], dtype=float).reshape(shape)
        self._t_pub = float(state["t_published_h"])
        # drawn before the state was saved, for the hours after it (none in an older state)
        draws = np.array(state.get("draws_ahead", self._draw((0,))), dtype=float)
        self._ahead = self._block(self._t_pub, self._y, self._e,
                                  draws.reshape((-1, 2) + shape))
        self._publish(self._t_pub)

    # -- outputs ----------------------------------------------------------------------------
    def _publish(self, t_h: float) -> None:
        if t_h > self._ahead.t0_h:            # an hour of the block: its days are filled
            ahead = self._ahead
            irradiance, power = ahead.row("irradiance", t_h), ahead.row("power", t_h)
            quantiles = quantile_rows(self._p_q, ahead.row("hours", t_h))
        else:                                 # the hour drawn at setup or saved in a state
            hours = self.hour_of_year(t_h)
            irradiance, power = self._irradiance_power(hours, self._y, self._e)
            self._fill_days(hours)
            quantiles = self._p_q[hours]
        power, quantiles = available_only(self._in, power, quantiles)
        self._out = {"irradiance_w_m2": irradiance, "p_avail_mw": power,
                     "p_quantiles_mw": quantiles}

    def _fill_days(self, hours: np.ndarray) -> None:
        """Fill the quantile table (``_p_q``, (8760, n, Q)) for the days of ``hours`` (any
        shape) not filled yet: the units' power at the Q clearness quantile points of each
        hour, a day of the year at a time (elementwise: the same bits as an hour alone)."""
        days = hours // 24
        ready = self._p_q_day_ready[days]
        for d in ([] if ready.all() else np.unique(days[~ready])):
            h = np.arange(24 * d, 24 * d + 24)
            g_q = self._ghi_clear[h][..., None] * self._kappa_q                  # (24, n, Q)
            self._p_q[h] = self.p_rated_mw[:, None] * np.minimum(
                g_q / self.stc_irradiance_w_m2[:, None], 1.0)
            self._p_q_day_ready[d] = True
