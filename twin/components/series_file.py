"""Reading and checking a file of the user's hourly series (CSV or Parquet), for
:mod:`twin.components.timeseries`.

The file is data: pandas reads its cells (a CSV's as text, which ``float()`` turns into the
very floats they were written from), and nothing in it is evaluated. Every problem is named
with the file, the row as the user finds it (a CSV's line, the header being line 1; a
Parquet's row, from 1), the hour of the data that row is (from 0) and the column.

Layout: a time column, ``hour`` (0, 1, 2, ... : the row's hour) or ``timestamp`` (ISO 8601,
hourly: no gaps, no duplicates, in order), and value columns. At most a year of 8760 rows.
A row's month and hour of day (for the quantiles) are its timestamp's, in UTC where the
timestamps carry an offset, or, with an ``hour`` column, those of a 365-day year from
1 January 00:00.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from twin.components.base import HOURS_PER_YEAR

READERS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
MISSING = {"", "nan", "na", "n/a", "null", "none"}
"""Cell texts that mean 'no value' (compared in lower case)."""
LISTED = 8
"""Problems of one kind listed before the rest are counted."""
_MONTH_DAYS = (31, 28, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31)
_MONTH_OF_DAY = np.repeat(np.arange(12), _MONTH_DAYS)


@dataclass(frozen=True)
class Series:
    """A checked file: its value columns and, for each row, the month and hour of day."""

    shown: str                  # the file as the scenario names it
    reader: str                 # csv or parquet: how rows are named in messages
    columns: tuple[str, ...]
    values: np.ndarray          # (rows, columns), float, finite; read-only
    month: np.ndarray           # (rows,), 0..11
    hour_of_day: np.ndarray     # (rows,), 0..23

    @property
    def rows(self) -> int:
        return self.values.shape[0]

    def where(self, row: int) -> str:
        """Row ``row`` (from 0, the hour of the data) as a user finds it in the file."""
        return where(self.reader, row)


def where(reader: str, row: int) -> str:
    place = f"line {row + 2}" if reader == "csv" else f"row {row + 1}"   # CSV line 1: header
    return f"{place} (hour {row})"


def listed(problems: list[str]) -> list[str]:
    """The first :data:`LISTED` problems, and how many more there are."""
    if len(problems) <= LISTED:
        return problems
    return problems[:LISTED] + [f"... and {len(problems) - LISTED} more like these"]


def resolve_path(path: str, base_dir: str | os.PathLike | None) -> Path:
    """``path`` read against the scenario's folder where it is relative."""
    p = Path(path).expanduser()
    return p if p.is_absolute() or base_dir is None else Path(base_dir) / p


def read_series(path: str, base_dir: str | os.PathLike | None = None, time: str = "auto"
                ) -> Series:
    """The checked series of ``path``; a ValueError names every problem with file, row, column."""
    file = resolve_path(path, base_dir)
    if file.suffix.lower() not in READERS:
        raise ValueError(f"{path}: twin reads .csv and .parquet files, not "
                         f"{file.suffix or 'a file without a suffix'}")
    try:
        stat = file.stat()
    except OSError as exc:
        raise ValueError(f"{path}: no file {str(file)!r} ({exc.strerror})") from None
    if not file.is_file():
        raise ValueError(f"{path}: {str(file)!r} is not a file")
    return _read_checked(str(file), stat.st_mtime_ns, stat.st_size, path, time)


@functools.lru_cache(maxsize=16)
def _read_checked(file: str, mtime_ns: int, size: int, shown: str, time: str) -> Series:
    """Read (once per version of the file) and check; the key holds the file's mtime and size."""
    reader = READERS[Path(file).suffix.lower()]
    frame = _read_frame(file, shown, reader)
    problems: list[str] = []
    names = [str(c).strip() for c in frame.columns]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        problems.append(f"column(s) {', '.join(dup)} given more than once")
    time_col = _time_column(names, time, problems)
    n = len(frame)
    if n == 0:
        problems.append("no rows: one row per hour")
    elif n > HOURS_PER_YEAR:
        problems.append(f"{n} rows, more than a year of {HOURS_PER_YEAR} hours (twin's year has "
                        "no 29 February: drop a day of a leap year)")
    value_cols = [i for i, c in enumerate(names) if c not in ("hour", "timestamp")]
    if not value_cols:
        problems.append(f"no value columns besides {time_col or 'the time column'}")
    values = np.zeros((n, len(value_cols)))
    for j, i in enumerate(value_cols):
        values[:, j] = _numbers(frame.iloc[:, i], names[i], reader, problems)
    month = hour_of_day = np.zeros(n, dtype=np.int64)
    if time_col is not None and 0 < n <= HOURS_PER_YEAR:
        col = frame.iloc[:, names.index(time_col)]
        if time_col == "hour":
            month, hour_of_day = _check_hours(col, reader, problems)
        else:
            month, hour_of_day = _check_timestamps(col, reader, problems)
    if problems:                                  # each kind is listed() already
        raise ValueError(f"{shown}: " + "; ".join(problems))
    for a in (values, month, hour_of_day):
        a.setflags(write=False)
    return Series(shown, reader, tuple(names[i] for i in value_cols), values, month,
                  hour_of_day)


def _read_frame(file: str, shown: str, reader: str) -> pd.DataFrame:
    """The file's cells: a CSV's as text (its header is the first row), a Parquet's as typed."""
    try:
        if reader == "parquet":
            return pd.read_parquet(file)
        with open(file, "rb") as f:
            # header=None: duplicate names stay as written; skip_blank_lines=False: row k of
            # the frame is line k + 1 of the file, as messages count
            raw = pd.read_csv(f, header=None, dtype=str, keep_default_na=False,
                              skip_blank_lines=False, encoding="utf-8")
    except (OSError, ValueError, ImportError) as exc:    # pandas' parser errors are ValueErrors
        raise ValueError(f"{shown}: cannot be read as {reader.upper()}: "
                         f"{type(exc).__name__}: {exc}") from None
    if raw.empty:
        raise ValueError(f"{shown}: the file is empty; its first line names the columns")
    body = raw.iloc[1:].reset_index(drop=True)
    blank = body.isna() | (body == "")
    last = len(body)
    while last > 0 and blank.iloc[last - 1].all():       # blank lines at the end of the file
        last -= 1
    body = body.iloc[:last].fillna("")
    body.columns = list(raw.iloc[0].fillna(""))
    return body


def _time_column(names: list[str], time: str, problems: list[str]) -> str | None:
    present = [c for c in ("hour", "timestamp") if c in names]
    if time in ("hour", "timestamp") and time not in names \
            or time == "auto" and not present:
        want = "'hour' (0, 1, 2, ...) or 'timestamp' (hourly)" if time == "auto" \
            else repr(time)
        hint = (" (the file's columns look separated by ';': separate them by ',')"
                if len(names) == 1 and ";" in names[0] else "")
        problems.append(f"no time column {want}; columns: {', '.join(names[:12])}"
                        f"{', ...' if len(names) > 12 else ''}{hint}")
        return None
    if time == "auto" and len(present) == 2:
        problems.append("both an 'hour' and a 'timestamp' column: say which is the time with "
                        "time: hour or time: timestamp")
        return None
    return present[0] if time == "auto" else time


def _numbers(col: pd.Series, name: str, reader: str, problems: list[str]) -> np.ndarray:
    """A column as floats; each cell that is no finite number is a problem with its row."""
    try:
        values = col.to_numpy(dtype=float)           # float() of each text: exact round trip
    except (TypeError, ValueError):
        values = np.full(len(col), np.nan)
        for k, cell in enumerate(col):
            try:
                values[k] = float(cell)
            except (TypeError, ValueError):
                if str(cell).strip().lower() not in MISSING:
                    values[k] = np.inf                # not a number: told apart below
    bad = []
    for row in np.flatnonzero(~np.isfinite(values)).tolist():
        cell = str(col.iloc[row]).strip()
        if np.isnan(values[row]):
            what = "no value (empty or NaN)"
        elif cell.lower().lstrip("+-") in ("inf", "infinity"):
            what = f"{cell} is not finite"
        else:
            what = f"{cell[:40]!r} is not a number"
        bad.append(f"{where(reader, row)}, column {name}: {what}")
    problems.extend(listed(bad))
    return values


def _step_problems(steps: np.ndarray, shown: list[str], reader: str) -> list[str]:
    """Steps between rows in hours (1: fine): duplicates, disorder, gaps, off the hour grid."""
    out = []
    for k in np.flatnonzero(steps != 1):
        row, d = int(k) + 1, steps[k]
        pair = f"{shown[row]} after {shown[row - 1]}"
        if d == 0:
            out.append(f"{where(reader, row)}: {shown[row]} again (a duplicate)")
        elif d < 0:
            out.append(f"{where(reader, row)}: {pair}: rows must be in time order")
        elif float(d).is_integer():
            out.append(f"{where(reader, row)}: {pair}: a gap of {int(d) - 1} hour(s); "
                       "one row per hour, none missing")
        else:
            out.append(f"{where(reader, row)}: {pair}: rows are hourly")
    return listed(out)


def _check_hours(col: pd.Series, reader: str, problems: list[str]
                 ) -> tuple[np.ndarray, np.ndarray]:
    n = len(problems)
    hours = _numbers(col, "hour", reader, problems)
    if len(problems) == n:
        shown = [f"hour {h:g}" for h in hours]
        if hours[0] != 0:
            problems.append(f"{where(reader, 0)}: the hour column starts at {hours[0]:g}; it "
                            "counts the rows from 0")
        problems.extend(_step_problems(np.diff(hours), shown, reader))
    day = np.arange(len(col)) // 24
    return _MONTH_OF_DAY[day], np.arange(len(col)) % 24


def _check_timestamps(col: pd.Series, reader: str, problems: list[str]
                      ) -> tuple[np.ndarray, np.ndarray]:
    stamps = pd.to_datetime(col, errors="coerce", utc=True,
                            **({} if pd.api.types.is_datetime64_any_dtype(col)
                               else {"format": "ISO8601"}))
    bad = [f"{where(reader, int(k))}, column timestamp: {str(col.iloc[k])[:40]!r} is not a "
           "timestamp (ISO 8601: 2019-01-01 00:00, or with an offset: 2019-01-01T00:00+01:00)"
           for k in np.flatnonzero(stamps.isna().to_numpy())]
    if bad:
        problems.extend(listed(bad))
        return np.zeros(len(col), dtype=np.int64), np.zeros(len(col), dtype=np.int64)
    idx = pd.DatetimeIndex(stamps)
    steps = ((idx[1:] - idx[:-1]) / pd.Timedelta(hours=1)).to_numpy(dtype=float)
    problems.extend(_step_problems(steps, [str(t) for t in col], reader))
    return idx.month.to_numpy(np.int64) - 1, idx.hour.to_numpy(np.int64)
