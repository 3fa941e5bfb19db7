"""Replay of the RTS-GMLC 2020 hourly load, wind and utility PV series.

Data: ``twin/data/rts_gmlc/`` (see ``SOURCE.md`` there), byte-identical copies
of the RTS-GMLC day-ahead series, MW per area or plant, hour ``Period p`` =
``(p-1):00`` of the day. 2020 is a leap year of 8,784 hours; a simulated year
has 8,760, so hour of year ``h`` replays row ``h`` (1 Jan 00:00 + h hours,
29 Feb included) and 31 Dec is dropped. Month and hour of day of ``h`` are
the file's own ``Month`` and ``Period`` of that row.

Wind and PV series are divided by the plant's ``PMax MW`` (gen.csv) and
multiplied by each unit's ``p_rated_mw``, so a plant's shape can be placed on
any bus at any size. Besides the replayed available power, the components give
an empirical distribution for expected reserve and penalty costs: the
``n_quantiles`` midpoint quantiles ``(q + 0.5) / Q`` of the plant's normalised
series over all replayed hours of the same month and hour of day (about 30
values per cell; Hazen positions, so the quantiles' mean is the cell's mean).

The replay has no randomness (``rngs`` are unused); scenarios differ only by
their start hour.
"""

from __future__ import annotations

import difflib
import functools
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd

from twin.components.base import HOURS_PER_YEAR, Component, Port
from twin.components.load import Load, bus_vector, check_hourly_step, data_file
from twin.errors import CaseError

AREA_PEAK_MW = 2850.0
"""Every RTS-GMLC area's regional load peaks at 2,850 MW, the sum of its bus loads."""
CSV_HOURS = 8784
TIME_COLUMNS = ["Year", "Month", "Day", "Period"]


@dataclass(frozen=True)
class Series:
    """One replayed CSV: the first 8760 rows of its value columns, with month and hour of day."""

    names: tuple[str, ...]
    values: np.ndarray        # (8760, n_columns), MW
    month: np.ndarray         # (8760,), 0..11
    hour_of_day: np.ndarray   # (8760,), 0..23


@functools.cache
def read_series(file: str) -> Series:
    """Parse (once) a shipped RTS-GMLC time-series CSV; arrays are read-only."""
    path = data_file("rts_gmlc", file)
    with path.open("rb") as f:
        df = pd.read_csv(f)
    if list(df.columns[:4]) != TIME_COLUMNS or len(df) != CSV_HOURS:
        raise CaseError(f"expected columns {TIME_COLUMNS} + values and {CSV_HOURS} rows, got "
                        f"{list(df.columns[:4])} and {len(df)} rows", file=file)
    df = df.iloc[:HOURS_PER_YEAR]
    arrays = (df.iloc[:, 4:].to_numpy(dtype=float), df["Month"].to_numpy() - 1,
              df["Period"].to_numpy() - 1)
    for a in arrays:
        a.setflags(write=False)
    return Series(tuple(str(c) for c in df.columns[4:]), *arrays)


@functools.cache
def plant_pmax_mw() -> dict[str, float]:
    """``PMax MW`` of every generator in gen.csv, by ``GEN UID``."""
    with data_file("rts_gmlc", "gen.csv").open("rb") as f:
        gen = pd.read_csv(f, usecols=["GEN UID", "PMax MW"])
    return dict(zip(gen["GEN UID"], gen["PMax MW"].astype(float)))


@functools.cache
def normalised(file: str) -> np.ndarray:
    """The plants' series in per unit of their PMax, (8760, n_plants), read-only."""
    s = read_series(file)
    pmax = plant_pmax_mw()
    missing = [n for n in s.names if n not in pmax]
    if missing:
        raise CaseError(f"plants {missing} have no row in gen.csv", file=file)
    pu = s.values / np.array([pmax[n] for n in s.names])
    pu.setflags(write=False)
    return pu


@functools.cache
def quantile_table(file: str, n_quantiles: int) -> np.ndarray:
    """Midpoint quantiles per plant, month and hour of day: (n_plants, 12, 24, Q), read-only."""
    s, pu = read_series(file), normalised(file)
    levels = (np.arange(n_quantiles) + 0.5) / n_quantiles
    table = np.empty((pu.shape[1], 12, 24, n_quantiles))
    for m in range(12):
        days = pu[s.month == m].reshape(-1, 24, pu.shape[1])       # whole days, Period 1..24
        # Hazen plotting positions ((k - 0.5) / n): the Q midpoint quantiles then keep each
        # cell's mean to < 1e-3 p.u.; numpy's default (linear) is off by up to 0.015 p.u.
        q = np.quantile(days, levels, axis=0, method="hazen")   # (Q, 24, n_plants)
        table[:, m] = q.transpose(2, 1, 0)
    table.setflags(write=False)
    return table


class ReplayLoad(Load):
    """Bus loads following the RTS-GMLC 2020 regional load of one area (a :class:`Load`).

    profile = regional load of ``area`` / 2,850 MW (the area peak), so the
    case's loads x ``peak_scale`` are met at the area's peak hour (area 1:
    24 July, Period 15). No noise: the replay is deterministic.
    """

    def __init__(self, name: str, p_peak_mw: Sequence[float], q_peak_mvar: Sequence[float], *,
                 area: int = 1, peak_scale: float = 1.0) -> None:
        if isinstance(area, bool) or area not in (1, 2, 3):
            raise ValueError(f"component {name!r}: area = {area!r}; RTS-GMLC areas are 1, 2, 3")
        s = read_series("DAY_AHEAD_regional_Load.csv")
        profile = s.values[:, s.names.index(str(area))] / AREA_PEAK_MW
        super().__init__(name, p_peak_mw, q_peak_mvar, profile=profile, peak_scale=peak_scale)
        self.area = int(area)


class _ReplayPlants(Component):
    """Wind or PV units replaying RTS-GMLC plants; subclasses name the file and the kind."""

    file: str = ""
    kind: str = ""
    ports = (
        Port("available", "1", "input", ("unit",), "unit in service (default True)"),
        Port("p_avail_mw", "MW", "output", ("unit",), "available power of the hour"),
        Port("p_quantiles_mw", "MW", "output", ("unit", "quantile"),
             "midpoint quantiles of the available power over the same month and hour of day"),
    )

    def __init__(self, name: str, p_rated_mw: Sequence[float], *,
                 plants: Sequence[str] | None = None, n_quantiles: int = 32) -> None:
        super().__init__(name)
        self.p_rated_mw = bus_vector(name, "p_rated_mw", p_rated_mw)
        known = read_series(self.file).names
        if plants is None:   # round robin in the file's column order
            plants = [known[i % len(known)] for i in range(self.n_unit)]
        plants = [str(p) for p in plants]
        if len(plants) != self.n_unit:
            raise ValueError(f"component {name!r}: {len(plants)} plants for {self.n_unit} units "
                             f"(p_rated_mw); give one plant per unit")
        unknown = [p for p in plants if p not in known]
        if unknown:
            near = difflib.get_close_matches(unknown[0], known, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ValueError(f"component {name!r}: unknown {self.kind} plant(s) {unknown}{hint}; "
                             f"known: {', '.join(known)}")
        if isinstance(n_quantiles, bool) or not isinstance(n_quantiles, (int, np.integer)) \
                or n_quantiles < 1:
            raise ValueError(f"component {name!r}: n_quantiles = {n_quantiles!r}, must be an "
                             f"integer >= 1")
        self.plants = tuple(plants)
        self.n_quantiles = int(n_quantiles)
        self._plant = np.array([known.index(p) for p in plants])
        self._series = read_series(self.file)
        self._pu = normalised(self.file)
        self._table = quantile_table(self.file, self.n_quantiles)

    @property
    def n_unit(self) -> int:
        return self.p_rated_mw.size

    def do_step(self, t_h: float, dt_h: float) -> None:
        check_hourly_step(self.name, t_h, dt_h)
        super().do_step(t_h, dt_h)

    def _setup(self) -> None:
        B, n = self.n_scenarios, self.n_unit
        self._out = {"p_avail_mw": np.zeros((B, n)),
                     "p_quantiles_mw": np.zeros((B, n, self.n_quantiles))}
        self._write(0)

    def _step(self, t_h: float, dt_h: float) -> None:
        self._write(int(t_h))

    def _available(self) -> np.ndarray:
        value = self._in.get("available")
        shape = (self.n_scenarios, self.n_unit)
        if value is None:
            return np.ones(shape, dtype=bool)
        a = np.asarray(value, dtype=bool)
        try:
            return np.broadcast_to(a, shape)
        except ValueError:
            raise ValueError(f"input 'available' has shape {a.shape}, expected {shape} "
                             f"or ({self.n_unit},)") from None

    def _write(self, t: int) -> None:
        h = self.hour_of_year(t)[:, None]                                # (B, 1)
        scale = self.p_rated_mw * self._available()                      # (B, n), 0 when out
        q = self._table[self._plant, self._series.month[h], self._series.hour_of_day[h]]
        # new arrays each hour: what was published may still be held downstream
        self._out = {**self._out, "p_avail_mw": self._pu[h, self._plant] * scale,
                     "p_quantiles_mw": q * scale[:, :, None]}                 # q: (B, n, Q)


class ReplayWind(_ReplayPlants):
    """Wind units replaying the 4 RTS-GMLC wind plants (``DAY_AHEAD_wind.csv``).

    ``plants[i]`` is the GEN UID whose shape unit ``i`` follows (default: round
    robin over 309_WIND_1, 317_WIND_1, 303_WIND_1, 122_WIND_1); unit ``i``
    makes ``series / PMax x p_rated_mw[i]``, 0 while ``available`` is False.
    """

    file = "DAY_AHEAD_wind.csv"
    kind = "wind"


class ReplaySolar(_ReplayPlants):
    """PV units replaying the 25 RTS-GMLC utility PV plants (``DAY_AHEAD_pv.csv``).

    Same as :class:`ReplayWind`; default plants round robin in the file's column order.
    """

    file = "DAY_AHEAD_pv.csv"
    kind = "PV"
