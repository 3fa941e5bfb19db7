"""Bus loads that follow a yearly per-unit profile: the IEEE RTS-79 chronological load model.

The network case gives each bus's load at the annual peak (``p_peak_mw``,
``q_peak_mvar``); the load of hour ``h`` is that peak x ``peak_scale`` x the
profile value of ``h`` (per unit of the annual peak), optionally times a
multiplicative AR(1) noise per bus. Q follows P by the case's ratio at every
bus (constant power factor).

The RTS-79 profile is ``twin/data/rts79/H1979RTS.TXT`` (see ``SOURCE.md``
there): 52 weeks x 7 days x 24 h = 8,736 hours, the weekly x daily x hourly
table product of the 1979 RTS paper. A simulated year has 8,760 hours, so the
file is extended by one day (hours 8736..8759): the day one week earlier
(hours 8568..8591, the Monday of week 52), which keeps the weekday sequence
(the file's last day is a Sunday) and the winter-weekday hourly shape.
"""

from __future__ import annotations

import functools
import numbers
from importlib import resources
from typing import Mapping, Sequence

import numpy as np

from twin.components.base import HOURS_PER_YEAR, Component, Port
from twin.errors import CaseError

RTS79_HOURS = 8736
PROFILES = ("rts79",)
"""Profiles known by name; any other profile is given as an array of 8760 values."""


def data_file(folder: str, name: str):
    """A data file shipped with twin (an importlib Traversable: ``.open()``, ``.read_text()``)."""
    return resources.files("twin").joinpath("data", folder, name)


@functools.cache
def _rts79() -> np.ndarray:
    path = data_file("rts79", "H1979RTS.TXT")
    lines = path.read_text(encoding="ascii").splitlines()
    values = []
    for k, line in enumerate(lines[2:], start=3):   # line 1 title, line 2 header
        if line.startswith("end"):
            break
        try:
            values.append(float(line.split(",")[2]))
        except (IndexError, ValueError):
            raise CaseError(f"expected 'YYYYMMDDHH,D,DEMAND,MW', got {line[:40]!r}",
                            file=str(path), line=k) from None
    if len(values) != RTS79_HOURS:
        raise CaseError(f"{len(values)} hourly values, expected {RTS79_HOURS}", file=str(path))
    week_ago = slice(RTS79_HOURS - 7 * 24, RTS79_HOURS - 6 * 24)
    profile = np.concatenate([values, values[week_ago]])
    profile.setflags(write=False)   # cached and shared: nobody writes into it
    return profile


def rts79_profile() -> np.ndarray:
    """The RTS-79 hourly load, per unit of the annual peak, shape (8760,); read-only, cached.

    The file's 8,736 hours, then one more day repeating the day 7 days before
    the end (same weekday). Max 1.0 (week 51, Tuesday 17:00-19:00, hours 8441-8442),
    min 0.3388.
    """
    return _rts79()


def check_hourly_step(name: str, t_h: float, dt_h: float) -> None:
    """Profiles and replayed series are hourly: refuse any other step before it is taken."""
    if dt_h != 1.0:
        raise ValueError(f"component {name!r}: dt_h = {dt_h!r}, but its data are hourly; "
                         f"step with dt_h = 1.0")
    if not float(t_h).is_integer():
        raise ValueError(f"component {name!r}: t_h = {t_h!r} is not a whole hour")


def bus_vector(name: str, arg: str, value, n: int | None = None) -> np.ndarray:
    """A finite, non-negative 1-D float array (of length ``n`` if given).

    Anything else raises ValueError naming the component and ``arg``.
    """
    a = np.array(value, dtype=float, copy=True)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"component {name!r}: {arg} must be a non-empty 1-D array, "
                         f"got shape {a.shape}")
    if n is not None and a.size != n:
        raise ValueError(f"component {name!r}: {arg} has {a.size} values, expected {n}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"component {name!r}: {arg} has non-finite values at "
                         f"{np.flatnonzero(~np.isfinite(a)).tolist()}")
    if np.any(a < 0):
        raise ValueError(f"component {name!r}: {arg} must be >= 0, negative at "
                         f"{np.flatnonzero(a < 0).tolist()}")
    a.setflags(write=False)
    return a


def _profile(name: str, profile) -> np.ndarray:
    if isinstance(profile, str):
        if profile == "rts79":
            return rts79_profile()
        raise ValueError(f"component {name!r}: unknown profile {profile!r}; known: "
                         f"{', '.join(PROFILES)}, or an array of {HOURS_PER_YEAR} p.u. values")
    a = np.array(profile, dtype=float, copy=True)
    if a.shape != (HOURS_PER_YEAR,):
        raise ValueError(f"component {name!r}: profile must have shape ({HOURS_PER_YEAR},), "
                         f"got {a.shape}")
    bad = ~(np.isfinite(a) & (a > 0) & (a <= 2))
    if bad.any():
        raise ValueError(f"component {name!r}: profile values must lie in (0, 2] p.u.; "
                         f"{bad.sum()} do not, first at hour {np.flatnonzero(bad)[0]}")
    a.setflags(write=False)
    return a


class Load(Component):
    """Bus loads = case peak x ``peak_scale`` x profile(hour of year) x (1 + noise).

    Parameters
    ----------
    p_peak_mw, q_peak_mvar:
        Load of each bus at the annual peak (the network case's loads), shape (n_bus,).
    profile:
        ``"rts79"`` or an array of 8760 values in (0, 2], per unit of ``p_peak_mw``.
    peak_scale:
        Multiplies the case load; 1.0 means the case's load is the annual peak.
    noise_std, noise_autocorr:
        Optional multiplicative noise per bus: a stationary AR(1)
        ``e[t] = a e[t-1] + sqrt(1 - a^2) std z[t]``, load x max(1 + e, 0);
        scenario ``b`` draws from ``rngs[b]`` only. ``noise_std = 0`` draws nothing.
    power_factor:
        ``"case"``: Q = P x q_peak / p_peak at each bus (the same factor scales both).

    Steps are hourly (``dt_h = 1``); the outputs of ``do_step(t_h, 1)`` are those
    of the hour of year ``hour_of_year(t_h)``; after ``setup`` those of ``t_h = 0``.
    """

    ports = (
        Port("p_load_mw", "MW", "output", ("bus",), "active load of each bus"),
        Port("q_load_mvar", "MVAr", "output", ("bus",), "reactive load of each bus"),
        Port("load_pu", "p.u.", "output", (), "profile value of the hour (of the annual peak)"),
    )

    def __init__(self, name: str, p_peak_mw: Sequence[float], q_peak_mvar: Sequence[float], *,
                 profile: str | Sequence[float] | np.ndarray = "rts79", peak_scale: float = 1.0,
                 noise_std: float = 0.0, noise_autocorr: float = 0.9,
                 power_factor: str = "case") -> None:
        super().__init__(name)
        self.p_peak_mw = bus_vector(name, "p_peak_mw", p_peak_mw)
        self.q_peak_mvar = bus_vector(name, "q_peak_mvar", q_peak_mvar, self.p_peak_mw.size)
        self.profile = _profile(name, profile)
        for arg, value, ok, rule in (
                ("peak_scale", peak_scale, lambda v: v > 0, "> 0"),
                ("noise_std", noise_std, lambda v: v >= 0, ">= 0"),
                ("noise_autocorr", noise_autocorr, lambda v: 0 <= v < 1, "in [0, 1)")):
            if not (isinstance(value, numbers.Real) and np.isfinite(value) and ok(value)):
                raise ValueError(f"component {name!r}: {arg} = {value!r}, must be {rule}")
        if power_factor != "case":
            raise ValueError(f"component {name!r}: power_factor {power_factor!r} is not "
                             f"supported; known: 'case'")
        self.peak_scale = float(peak_scale)
        self.noise_std = float(noise_std)
        self.noise_autocorr = float(noise_autocorr)
        self.power_factor = power_factor
        self._noise = np.zeros((0, self.n_bus))
        self._noise_t_h = 0

    @property
    def n_bus(self) -> int:
        return self.p_peak_mw.size

    def do_step(self, t_h: float, dt_h: float) -> None:
        check_hourly_step(self.name, t_h, dt_h)
        super().do_step(t_h, dt_h)

    def _setup(self) -> None:
        shape = (self.n_scenarios, self.n_bus)
        self._noise = np.zeros(shape)
        self._noise_t_h = 0
        if self.noise_std > 0:   # start in the stationary distribution
            for b, rng in enumerate(self.rngs):
                self._noise[b] = self.noise_std * rng.standard_normal(self.n_bus)
        self._out = {"p_load_mw": np.zeros(shape), "q_load_mvar": np.zeros(shape),
                     "load_pu": np.zeros(self.n_scenarios)}
        self._write(0)

    def _step(self, t_h: float, dt_h: float) -> None:
        t = int(t_h)
        if self.noise_std > 0:
            if t < self._noise_t_h:
                raise ValueError(f"time went back from {self._noise_t_h} h to {t} h; "
                                 f"restore a saved state with set_state to go back")
            # the noise belongs to an hour: a repeated t_h reuses it, a jump of k hours
            # draws k innovations (so setup and do_step(0, 1) agree)
            a = self.noise_autocorr
            innovation_std = np.sqrt(1.0 - a * a) * self.noise_std
            for _ in range(t - self._noise_t_h):
                for b, rng in enumerate(self.rngs):
                    z = rng.standard_normal(self.n_bus)
                    self._noise[b] = a * self._noise[b] + innovation_std * z
        self._noise_t_h = t
        self._write(t)

    def _write(self, t: int) -> None:
        pu = self.profile[self.hour_of_year(t)]                     # (B,)
        factor = pu[:, None] * self.peak_scale
        if self.noise_std > 0:
            # clipped at 0: a load never turns into a source
            factor = factor * np.maximum(1.0 + self._noise, 0.0)
        # new arrays each hour: what was published may still be held downstream
        self._out = {"p_load_mw": factor * self.p_peak_mw,
                     "q_load_mvar": factor * self.q_peak_mvar, "load_pu": np.array(pu)}

    def _get_state(self) -> dict:
        return {"noise": self._noise.copy(), "noise_t_h": self._noise_t_h}

    def _set_state(self, state: Mapping) -> None:
        noise = np.asarray(state["noise"], dtype=float)
        if noise.shape != self._noise.shape:
            raise ValueError(f"component {self.name!r}: state noise has shape {noise.shape}, "
                             f"expected {self._noise.shape} (setup with the same scenarios first)")
        self._noise[:] = noise
        self._noise_t_h = int(state["noise_t_h"])
        self._write(self._noise_t_h)
