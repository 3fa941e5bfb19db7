"""The user's own hourly series: load, wind and PV played from a CSV or Parquet file (issue 18).

A scenario section names the file and how to read it (``docs/timeseries.md``)::

    wind: {model: timeseries, path: my_wind.csv, unit: MW}     # columns W1, W2, ... and hour

The file is data: it is read with pandas and checked, and nothing in it is evaluated. A
relative ``path`` is read against the scenario file's folder. One row is one hour; the time
column is ``hour`` (0, 1, 2, ...) or ``timestamp`` (hourly, ISO 8601), and row ``k`` is hour
``k`` of the data whatever its date: twin's hour of year ``h`` plays row ``h``. A file of 8760
rows is a year and wraps around as every model of twin does (any start hour, any number of
hours); a shorter file must hold the run (``start_hour + hours <= rows``).

Values are MW (MVAr for a load's Q file) or per unit of the unit's rating ``p_rated_mw`` (a
renewable) or of the bus's peak load (a load). The series is played like
:mod:`twin.components.replay`: the outputs of ``do_step(t_h, 1)`` are those of each
scenario's hour of year, so a batch plays the same rows from each row's own start hour. The
position is derived from ``t_h``: there is no state to save.

Quantiles of a measured series (``quantiles``): ``month_hour`` (default) is the replay's rule,
the ``n_quantiles`` Hazen midpoint quantiles of the unit's per-unit series over all rows of
the same month and hour of day (the timestamp's, in UTC where it carries an offset; a 365-day
year from 1 January for an ``hour`` column); ``value`` puts the hour's value in every quantile,
a perfect forecast whose reserve and penalty costs are those of the dispatch alone.
"""

from __future__ import annotations

import difflib
import os
from typing import ClassVar, Sequence

import numpy as np

from twin.arrays import row_sum
from twin.components.base import HOURS_PER_YEAR, Component, Port
from twin.components.load import Load, bus_vector, check_hourly_step
from twin.components.series_file import Series, read_series
from twin.components.wind import availability

UNITS = ("MW", "pu")
COLUMN_RULES = ("name", "position")
TIME_RULES = ("auto", "hour", "timestamp")
QUANTILE_RULES = ("month_hour", "value")


# -- the columns of a file --------------------------------------------------------------------
def column_index(series: Series, names: Sequence[str], rule: str, what: str,
                 aliases=lambda name: (name,), required: Sequence[bool] | None = None,
                 problems: list[str] | None = None) -> np.ndarray:
    """For each of ``names`` (the units or buses), the column of ``series`` it reads; -1: none.

    ``rule`` ``name``: a column named by the unit (``aliases`` gives the names a column may
    use); ``position``: the value columns in order, one for each. ``required[i]`` False lets
    unit ``i`` go without a column (a bus without load).
    """
    problems = [] if problems is None else problems
    n = len(names)
    if rule == "position":
        if len(series.columns) != n:
            problems.append(f"{series.shown}: {len(series.columns)} value columns for {n} "
                            f"{what}s (columns: position takes one per {what}, in order)")
        return np.arange(n) if len(series.columns) == n else np.full(n, -1)
    owner = {alias: i for i, name in enumerate(names) for alias in aliases(name)}
    index = np.full(n, -1)
    shown = ", ".join(names[:12]) + (", ..." if n > 12 else "")
    for j, col in enumerate(series.columns):
        if col not in owner:
            near = difflib.get_close_matches(col, list(owner), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            problems.append(f"{series.shown}: column {col!r} is no {what} of the network"
                            f"{hint}; {what}s: {shown}")
        elif index[owner[col]] >= 0:
            problems.append(f"{series.shown}: columns {series.columns[index[owner[col]]]!r} "
                            f"and {col!r} both give {what} {names[owner[col]]}")
        else:
            index[owner[col]] = j
    need = [True] * n if required is None else required
    missing = [names[i] for i in range(n) if index[i] < 0 and need[i]]
    if missing and rule == "name":
        problems.append(f"{series.shown}: no column for {what}(s) {', '.join(missing)}")
    return index


def _check_range(series: Series, data: np.ndarray, index: np.ndarray, problems: list[str],
                 high: np.ndarray | None = None, high_text=None) -> None:
    """Negative values, and values above ``high[i]`` (what ``high_text(i)`` calls it), each
    named by its first row and counted."""
    for i, j in enumerate(index):
        if j < 0:
            continue
        col = data[:, i]
        checks = [(col < 0, "is negative (power is >= 0)")]
        if high is not None and high_text is not None:
            checks.append((col > high[i], f"is above {high_text(i)}"))
        for bad, what in checks:
            rows = np.flatnonzero(bad)
            if rows.size:
                more = f" (and {rows.size - 1} more row(s))" if rows.size > 1 else ""
                problems.append(f"{series.shown}: {series.where(int(rows[0]))}, column "
                                f"{series.columns[j]}: {col[rows[0]]:.12g} {what}{more}")


OPTIONS = {"unit": UNITS, "columns": COLUMN_RULES, "time": TIME_RULES,
           "quantiles": QUANTILE_RULES}


def _options(problems: list[str], **given) -> None:
    """Each option's value among the known ones (:data:`OPTIONS`), with the nearest name."""
    for key, value in given.items():
        known = OPTIONS[key]
        if value not in known:
            near = difflib.get_close_matches(str(value), known, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            problems.append(f"{key}: {value!r} is not known{hint}; known: {', '.join(known)}")


def _window_problem(series: Series, run_hours: tuple[int, int] | None) -> list[str]:
    """A file shorter than a year must hold the run's hours (a year wraps around)."""
    if run_hours is None or series.rows == HOURS_PER_YEAR:
        return []
    start, hours = (int(x) for x in run_hours)
    if start + hours <= series.rows:
        return []
    return [f"{series.shown}: {series.rows} rows (hours of year 0..{series.rows - 1}), but the "
            f"run plays hours {start}..{start + hours - 1} (start_hour {start}, hours {hours}): "
            f"give a year of {HOURS_PER_YEAR} rows (it wraps around) or a start_hour and hours "
            "within the file"]


def _raise(problems: list[str]) -> None:
    """One ValueError of every problem; the build names the section (``wind: path: ...``)."""
    if problems:
        raise ValueError("; ".join(problems))


class _Played(Component):
    """What the three series components share: reading a file, the rows each scenario plays."""

    series: Series
    names: tuple[str, ...] = ()

    def _file(self, key: str, path: str, options: dict, what: str, base_dir, run_hours,
              problems: list[str], **match) -> tuple[Series, np.ndarray, np.ndarray] | None:
        """``path`` read and its columns matched to :attr:`names`: the series, each name's
        column (-1: none) and the (rows, names) values, 0 where a name has no column; None
        where it has problems, which go into ``problems`` under ``key``."""
        found: list[str] = []
        got = None
        if not isinstance(path, str) or not path:
            found.append("give the file of the series (.csv or .parquet)")
        elif options["time"] in TIME_RULES and options["columns"] in COLUMN_RULES:
            try:                                       # (a bad option is named already)
                s = read_series(path, base_dir, options["time"])
            except ValueError as exc:
                found.append(str(exc))
            else:
                index = column_index(s, self.names, options["columns"], what, problems=found,
                                     **match)
                got = s, index, np.where(index >= 0, s.values[:, np.maximum(index, 0)], 0.0)
                found += _window_problem(s, run_hours)
        problems.extend(f"{key}: {p}" for p in found)
        return None if found else got

    def _check_setup(self) -> None:
        late = self.start_h >= self.series.rows
        if late.any():
            b = int(np.flatnonzero(late)[0])
            raise ValueError(f"component {self.name!r}: scenario {b} starts at hour of year "
                             f"{int(self.start_h[b])}, after the {self.series.rows} rows of "
                             f"{self.series.shown}; give a year of {HOURS_PER_YEAR} rows")

    def _rows(self, t: int) -> np.ndarray:
        """The row of each scenario at run time ``t`` (its hour of year), shape (B,)."""
        h = self.hour_of_year(t)
        beyond = h >= self.series.rows
        if beyond.any():
            raise ValueError(f"hour of year {int(h[beyond][0])} is beyond the "
                             f"{self.series.rows} rows of {self.series.shown}")
        return h

    def do_step(self, t_h: float, dt_h: float) -> None:
        check_hourly_step(self.name, t_h, dt_h)
        super().do_step(t_h, dt_h)


# -- wind and PV ----------------------------------------------------------------------------------
class _TimeSeriesPlants(_Played):
    """Wind or PV units playing a file's columns, one per unit; subclasses name the kind."""

    kind: ClassVar[str] = ""
    ports = (
        Port("available", "1", "input", ("unit",), "unit in service (default True)"),
        Port("p_avail_mw", "MW", "output", ("unit",), "available power of the hour"),
        Port("p_quantiles_mw", "MW", "output", ("unit", "quantile"),
             "quantiles of the available power (the quantiles rule)"),
    )

    def __init__(self, name: str, p_rated_mw: Sequence[float], *, path: str = "",
                 unit: str = "MW", columns: str = "name", time: str = "auto",
                 quantiles: str = "month_hour", n_quantiles: int = 32,
                 names: Sequence[str] | None = None, base_dir: str | os.PathLike | None = None,
                 run_hours: tuple[int, int] | None = None) -> None:
        super().__init__(name)
        self.p_rated_mw = bus_vector(name, "p_rated_mw", p_rated_mw)
        n = self.p_rated_mw.size
        self.names = tuple(str(x) for x in names) if names is not None else \
            tuple(f"{i + 1}" for i in range(n))
        problems: list[str] = []
        options = dict(unit=unit, columns=columns, time=time, quantiles=quantiles)
        _options(problems, **options)
        if isinstance(n_quantiles, bool) or not isinstance(n_quantiles, (int, np.integer)) \
                or n_quantiles < 1:
            problems.append(f"n_quantiles: must be an integer >= 1, got {n_quantiles!r}")
        got = self._file("path", path, options, f"{self.kind} unit", base_dir, run_hours,
                         problems)
        if got is not None and unit in UNITS:
            s, index, data = got
            found: list[str] = []
            if unit == "pu":
                _check_range(s, data, index, found, np.ones(n), lambda i: "1 p.u. (the rating)")
            else:
                _check_range(s, data, index, found, self.p_rated_mw,
                             lambda i: f"the unit's rating, {self.p_rated_mw[i]:g} MW")
            problems.extend(f"path: {p}" for p in found)
        _raise(problems)
        assert got is not None
        self.series, _, data = got
        s = self.series
        self.unit, self.quantiles, self.n_quantiles = unit, quantiles, int(n_quantiles)
        self.path = path
        # pu: per unit of the rating, times p_rated_mw as the replay does; MW: the values
        # themselves (times 1), so a file of the replay's MW gives its MW bit for bit
        with np.errstate(divide="ignore", invalid="ignore"):
            self._pu = np.where(self.p_rated_mw > 0, data / self.p_rated_mw, 0.0) \
                if unit == "MW" else data
        self._data = data
        self._rating = np.ones(n) if unit == "MW" else self.p_rated_mw
        self._table = quantile_table(self._pu, s.month, s.hour_of_day, self.n_quantiles) \
            if quantiles == "month_hour" else None

    @property
    def n_unit(self) -> int:
        return self.p_rated_mw.size

    def _setup(self) -> None:
        self._check_setup()
        B, n = self.n_scenarios, self.n_unit
        self._out = {"p_avail_mw": np.zeros((B, n)),
                     "p_quantiles_mw": np.zeros((B, n, self.n_quantiles))}
        self._write(0)

    def _step(self, t_h: float, dt_h: float) -> None:
        self._write(int(t_h))

    def _write(self, t: int) -> None:
        h = self._rows(t)
        up = availability(self._in, (self.n_scenarios, self.n_unit))
        p = self._data[h] * (self._rating * up)                                 # (B, n)
        if self._table is None:
            q = np.repeat(p[:, :, None], self.n_quantiles, axis=2)
        else:
            units = np.arange(self.n_unit)[None, :]
            cell = self._table[units, self.series.month[h][:, None],
                               self.series.hour_of_day[h][:, None]]              # (B, n, Q)
            q = cell * (self.p_rated_mw * up)[:, :, None]
        # new arrays each hour: what was published may still be held downstream
        self._out = {**self._out, "p_avail_mw": p, "p_quantiles_mw": q}


def quantile_table(pu: np.ndarray, month: np.ndarray, hour_of_day: np.ndarray,
                   n_quantiles: int) -> np.ndarray:
    """Hazen midpoint quantiles of each column over the rows of each month and hour of day,
    (n, 12, 24, Q), read-only; a cell without rows is NaN (no row plays it)."""
    levels = (np.arange(n_quantiles) + 0.5) / n_quantiles
    table = np.full((pu.shape[1], 12, 24, n_quantiles), np.nan)
    for m in np.unique(month):
        for hd in np.unique(hour_of_day[month == m]):
            rows = pu[(month == m) & (hour_of_day == hd)]                      # (k, n)
            table[:, m, hd] = np.quantile(rows, levels, axis=0, method="hazen").T
    table.setflags(write=False)
    return table


class TimeSeriesWind(_TimeSeriesPlants):
    """Wind units playing the user's series: a column per unit, named W1, W2, ... (the
    network's unit names) or in unit order (``columns: position``); see the module docstring."""

    kind = "wind"


class TimeSeriesSolar(_TimeSeriesPlants):
    """PV units playing the user's series: columns S1, S2, ...; as :class:`TimeSeriesWind`."""

    kind = "PV"


# -- load -----------------------------------------------------------------------------------------
def bus_aliases(number: str) -> tuple[str, ...]:
    """The column names of bus ``number``: ``18`` or ``B18``."""
    return (number, f"B{number}", f"b{number}")


class TimeSeriesLoad(_Played):
    """Bus loads playing the user's series: a column per bus, named by its number (``18`` or
    ``B18``) or in bus order (``columns: position``); a bus without peak load may go without.

    P in MW or per unit of the bus's peak load ``p_peak_mw``; Q from ``q_path`` (MVAr, or per
    unit of ``q_peak_mvar``; same layout and unit) or else from P at the bus's power factor,
    as :class:`~twin.components.load.Load` does: Q = P / p_peak x q_peak. ``load_pu`` is the
    total load over the total peak.
    """

    ports = Load.ports

    def __init__(self, name: str, p_peak_mw: Sequence[float], q_peak_mvar: Sequence[float], *,
                 path: str = "", q_path: str = "", unit: str = "MW", columns: str = "name",
                 time: str = "auto", names: Sequence[str] | None = None,
                 base_dir: str | os.PathLike | None = None,
                 run_hours: tuple[int, int] | None = None) -> None:
        super().__init__(name)
        self.p_peak_mw = bus_vector(name, "p_peak_mw", p_peak_mw)
        self.q_peak_mvar = bus_vector(name, "q_peak_mvar", q_peak_mvar, self.p_peak_mw.size)
        n = self.p_peak_mw.size
        self.names = tuple(str(x) for x in names) if names is not None else \
            tuple(str(i + 1) for i in range(n))
        problems: list[str] = []
        options = dict(unit=unit, columns=columns, time=time)
        _options(problems, **options)
        self.path, self.q_path, self.unit = path, q_path, unit
        p = self._bus_values("path", path, options, self.p_peak_mw, base_dir, run_hours,
                             problems)
        q = None
        if not isinstance(q_path, str):
            problems.append(f"q_path: expected a file name, got {q_path!r}")
        elif q_path:
            q = self._bus_values("q_path", q_path, options, self.q_peak_mvar, base_dir,
                                 run_hours, problems, signed=True)
            if p is not None and q is not None and q.shape != p.shape:
                problems.append(f"q_path: {q.shape[0]} rows, but path has {p.shape[0]}: "
                                "one Q row for each P row")
        _raise(problems)
        assert p is not None
        if unit == "pu":
            factor = p                                # per unit of the peak: Load's factor
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                factor = np.where(self.p_peak_mw > 0, p / self.p_peak_mw, 0.0)
        self._p = factor * self.p_peak_mw if unit == "pu" else p
        if q is None:
            self._q = factor * self.q_peak_mvar       # the bus's power factor, as Load does
        else:
            self._q = q * self.q_peak_mvar if unit == "pu" else q
        for a in (self._p, self._q):
            a.setflags(write=False)
        self._peak_total = float(row_sum(self.p_peak_mw))

    def _bus_values(self, key: str, path: str, options: dict, peak: np.ndarray, base_dir,
                    run_hours, problems: list[str], signed: bool = False) -> np.ndarray | None:
        """The (rows, n_bus) values of ``path`` (P, or Q where ``signed``), 0 for a bus
        without a column; None where it has problems."""
        got = self._file(key, path, options, "bus", base_dir, run_hours, problems,
                         aliases=bus_aliases, required=list(peak > 0))
        if got is None or options["unit"] not in UNITS:
            return None
        s, index, data = got
        found: list[str] = []
        if not signed:
            _check_range(s, data, index, found)
        if options["unit"] == "pu":
            for i in np.flatnonzero((index >= 0) & (peak == 0)):
                if np.any(data[:, i] != 0):
                    found.append(f"{s.shown}: bus {self.names[i]} has no peak load, so a per-"
                                 "unit column cannot give it load; give the file in MW")
        if key == "path":
            self.series = s
        problems.extend(f"{key}: {p}" for p in found)
        return None if found else data

    @property
    def n_bus(self) -> int:
        return self.p_peak_mw.size

    def _setup(self) -> None:
        self._check_setup()
        shape = (self.n_scenarios, self.n_bus)
        self._out = {"p_load_mw": np.zeros(shape), "q_load_mvar": np.zeros(shape),
                     "load_pu": np.zeros(self.n_scenarios)}
        self._write(0)

    def _step(self, t_h: float, dt_h: float) -> None:
        self._write(int(t_h))

    def _write(self, t: int) -> None:
        h = self._rows(t)
        p = self._p[h]
        # new arrays each hour (fancy indexing copies): what was published may still be held
        self._out = {"p_load_mw": p, "q_load_mvar": self._q[h],
                     "load_pu": row_sum(p) / self._peak_total if self._peak_total > 0
                     else np.zeros(self.n_scenarios)}
