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
from scipy.optimize import brentq
from scipy.special import ndtr, ndtri

from twin.components.base import HOURS_PER_YEAR, Component, Port
from twin.components.wind import (availability, check, hours_to_advance, per_unit,
                                   raise_problems, unit_arrays)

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
    innovation, used only when the day changes; row 1 the hourly noise).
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
        self._y = np.zeros((0, n))
        self._e = np.zeros((0, n))
        self._t_pub = 0.0

    # -- protocol ---------------------------------------------------------------------------
    def _draw(self) -> np.ndarray:
        """One (2, n) standard-normal draw per scenario, shape (2, B, n)."""
        return np.stack([rng.standard_normal((2, self.n_units)) for rng in self.rngs], axis=1)

    def _setup(self) -> None:
        draw = self._draw()
        self._y = self.clearness_mu + self.clearness_sigma * draw[0]
        self._e = draw[1]
        self._t_pub = 0.0
        self._publish(0.0)

    def _step(self, t_h: float, dt_h: float) -> None:
        psi = self.daily_autocorr
        innovation = self.clearness_sigma * np.sqrt(1.0 - psi**2)
        for i in range(hours_to_advance(t_h, dt_h, self._t_pub)):
            draw = self._draw()
            new_day = (self.hour_of_year(self._t_pub + i + 1) % 24 == 0)[:, None]
            ar = self.clearness_mu + psi * (self._y - self.clearness_mu) + innovation * draw[0]
            self._y = np.where(new_day, ar, self._y)
            self._e = draw[1]
        self._t_pub = float(t_h)
        self._publish(t_h)

    def _get_state(self) -> dict:
        return {"log_clearness_day": self._y.copy(), "hourly_noise": self._e.copy(),
                "t_published_h": self._t_pub}

    def _set_state(self, state: Mapping) -> None:
        shape = (self.n_scenarios, self.n_units)
        self._y = np.array(state["log_clearness_day"], dtype=float).reshape(shape)
        self._e = np.array(state["hourly_noise"], dtype=float).reshape(shape)
        self._t_pub = float(state["t_published_h"])
        self._publish(self._t_pub)

    # -- outputs ----------------------------------------------------------------------------
    def _publish(self, t_h: float) -> None:
        ghi = self._ghi_clear[self.hour_of_year(t_h)]                       # (B, n)
        kappa = np.minimum(np.exp(self._y + self.hourly_sigma * self._e), self.clearness_max)
        irradiance = ghi * kappa
        up = availability(self._in, ghi.shape)
        g_q = ghi[..., None] * self._kappa_q                                 # (B, n, Q)
        stc = self.stc_irradiance_w_m2
        self._out = {
            "irradiance_w_m2": irradiance,
            "p_avail_mw": np.where(up, self.p_rated_mw * np.minimum(irradiance / stc, 1.0), 0.0),
            "p_quantiles_mw": np.where(up[..., None], self.p_rated_mw[:, None]
                                       * np.minimum(g_q / stc[:, None], 1.0), 0.0),
        }
