"""PNG figures of a run's hourly tables: bus voltages, renewables, generation mix, violations.

Inputs are the long tables a run writes (one row per ``(t_h, scenario)``):
``metrics`` (hourly powers in MW, reward terms, the violated constraint classes)
and ``buses`` (one ``vm_pu_<id>`` column per bus). Rows are hourly, so a day's
energy in MWh is the sum of its hourly MW values; day = ``t_h // 24`` and a
partial last day sums only its hours. Where a table has the ``timestamp`` column
(:mod:`twin.recorder`), the time axes are calendar dates, each day labelled by the
date of its first hour; without it, hours and days of the run.

Figures are built on :class:`matplotlib.figure.Figure` without pyplot, so the
module touches no global backend state and is safe in a headless run. Every
PNG is written to a fresh temporary name in its folder (created with the mode
any new file gets, 644 under the usual umask 022) and then ``os.replace``-d,
so a reader never sees half a file.
"""

from __future__ import annotations

import os
from collections.abc import Collection, Iterable, Mapping
from pathlib import Path

import matplotlib.dates as mdates
import numpy as np
import pandas as pd
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from twin.results import temp_beside

__all__ = ["daily_energy", "daily_violation_hours", "voltage_quantiles", "colour_half_width",
           "voltage_heatmap", "voltage_profile", "daily_renewables", "generation_mix",
           "daily_violations", "write_all", "FIGURES", "VIOLATION_CLASSES"]

DPI = 120
_ENERGY_COLUMNS = ("p_load_mw", "p_renewable_avail_mw", "p_renewable_mw",
                   "p_curtailed_mw", "p_thermal_mw", "p_slack_mw")
# Colours: renewable green, curtailed pale orange, thermal grey-brown, grid blue.
_C_REN, _C_CURT, _C_THERM, _C_IMP, _C_EXP = "#2a9d4b", "#f4a261", "#8d6e63", "#4a7ebb", "#9ecae1"
_C_LIMIT = "#c0392b"
SCALE_QUANTILE = 0.995
"""The voltage heat map's colour scale covers this share of the |V| - 1 deviations."""
VIOLATION_CLASSES = {"load_voltage": "load-bus voltage", "gen_q": "generator reactive limit",
                     "branch_rating": "branch overload", "power_balance": "power flow not converged"}
"""The metrics table's four penalised constraint classes (:mod:`twin.components.reward`)."""


def _require(df: pd.DataFrame, table: str, columns: Iterable[str]) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"table {table!r} lacks column(s) {', '.join(missing)}; "
                         f"it has {', '.join(map(str, df.columns)) or 'none'}")


def _one_scenario(df: pd.DataFrame, table: str, scenario: int) -> pd.DataFrame:
    """The rows of one scenario, sorted by hour; a missing scenario names those present."""
    rows = df[df["scenario"] == scenario]
    if rows.empty:
        present = sorted(pd.unique(df["scenario"]).tolist())
        raise ValueError(f"table {table!r} has no rows for scenario {scenario}; "
                         f"scenarios present: {present or 'none (empty table)'}")
    return rows.sort_values("t_h", kind="stable")


def _title(what: str, title: str, scenario: int, controller: str = "") -> str:
    who = ", ".join(x for x in (title, f"controller {controller}" if controller else "",
                                f"scenario {scenario}") if x)
    return f"{what} — {who}"


def _save(fig: Figure, path: str | os.PathLike) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (temporary file in the same folder, then rename).

    The temporary file is opened with mode 666 less the umask (:func:`twin.results.temp_beside`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_beside(path)
    try:
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, format="png", dpi=DPI)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _calendar(rows: pd.DataFrame) -> pd.Series | None:
    """The rows' ``timestamp`` (datetime), or None where the table has none."""
    if "timestamp" not in rows.columns:
        return None
    return pd.to_datetime(rows["timestamp"])


def _date_axis(ax, bars: np.ndarray | None = None) -> None:
    """Calendar ticks: months over a year, days or hours over shorter spans. ``bars``: the
    centres of a daily plot's bars; up to 31 of them are ticked one by one, each labelled
    with its day's first hour (its time too where the run's days do not start at 00:00)."""
    if bars is not None and len(bars) <= 31:
        starts = [mdates.num2date(v - 0.5) for v in bars]
        fmt = "%d %b" if all(d.hour == 0 for d in starts) else "%d %b\n%H:%M"
        ax.set_xticks(bars, [d.strftime(fmt) for d in starts])
        if "%H" in fmt:
            ax.set_xlabel("each bar: the 24 h from the time under it")
        return
    locator = mdates.AutoDateLocator(minticks=4, maxticks=13)
    ax.xaxis.set_major_locator(locator)
    ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(locator))


def daily_energy(metrics: pd.DataFrame, scenario: int = 0) -> pd.DataFrame:
    """Daily energies (MWh) of one scenario, indexed by ``day`` (= t_h // 24).

    Columns: ``hours`` (rows in the day), ``load_mwh``, ``renewable_avail_mwh``,
    ``renewable_mwh`` (accommodated), ``curtailed_mwh``, ``thermal_mwh``,
    ``import_mwh`` (sum of the hourly positive part of ``p_slack_mw``),
    ``export_mwh`` (sum of the hourly negative part, as a positive number) and
    ``accommodation_pct`` = 100 renewable / available (NaN on a day with
    nothing available); and ``start``, the timestamp of the day's first hour,
    where the table has a ``timestamp``. Import and export are split hour by
    hour, so a day that imports at night and exports at noon shows both.
    """
    _require(metrics, "metrics", ("t_h", "scenario", *_ENERGY_COLUMNS))
    rows = _one_scenario(metrics, "metrics", scenario)
    mw = rows[list(_ENERGY_COLUMNS)].astype(float)   # 1-h rows: MW x 1 h = MWh
    hourly = mw.drop(columns="p_slack_mw").rename(columns=lambda c: c[2:] + "h")
    hourly.insert(0, "hours", 1)
    hourly["import_mwh"] = mw["p_slack_mw"].clip(lower=0.0)     # split hour by hour,
    hourly["export_mwh"] = -mw["p_slack_mw"].clip(upper=0.0)    # before the daily sum
    day = rows["t_h"].to_numpy() // 24
    daily = hourly.groupby(day).sum().rename_axis("day")
    avail = daily["renewable_avail_mwh"]
    daily["accommodation_pct"] = (100.0 * daily["renewable_mwh"] / avail).where(avail > 0)
    if (stamps := _calendar(rows)) is not None:
        daily["start"] = stamps.groupby(day).min()
    return daily


def _bar_style(n_days: int) -> dict:
    # Many days: touching bars without edges read as an area and draw fast.
    return {"width": 1.0, "linewidth": 0} if n_days > 60 else {"width": 0.8}


def _bars(ax, x: np.ndarray, heights, style: dict, *, bottom=None, **kw) -> None:
    """Daily bars of ``heights`` on ``bottom``. Many days touch (:func:`_bar_style`): drawn as
    one stepped area, the same shape as a year of touching bars without their 365 patches
    (the plots of a year drew in seconds, patch by patch)."""
    if style.get("width") != 1.0:
        ax.bar(x, heights, bottom=bottom, **style, **kw)
        return
    h = np.asarray(heights, dtype=float)
    b = np.zeros_like(h) if bottom is None else np.asarray(bottom, dtype=float)
    edges = np.append(x - 0.5, x[-1] + 0.5)
    kw.pop("hatch", None)
    ax.fill_between(edges, np.append(b, b[-1]), np.append(b + h, (b + h)[-1]), step="post",
                    linewidth=0, **kw)


def _day_x(daily: pd.DataFrame) -> tuple[np.ndarray, bool]:
    """Where each day's bar stands: half a day after its first hour (matplotlib days) where the
    table has timestamps, so that it spans its 24 hours, else the day of the run; and which."""
    if "start" in daily.columns:
        return mdates.date2num(daily["start"].to_numpy()) + 0.5, True
    return daily.index.to_numpy().astype(float), False


def _day_axis(ax, x: np.ndarray, style: dict, calendar: bool) -> None:
    ax.set_xlim(x[0] - 0.5 - style["width"] / 4, x[-1] + 0.5 + style["width"] / 4)
    if calendar:
        _date_axis(ax, x)
        return
    # A tick per day for short runs; a one-day run would otherwise get fractional days.
    if len(x) <= 31:
        ax.set_xticks(x)
    ax.set_xlabel("day of run")


def _day_line(ax, x: np.ndarray, values: np.ndarray, style: dict, label: str) -> None:
    """A daily total drawn as a level segment across each day's bar."""
    half = style["width"] / 2
    ax.hlines(values, x - half, x + half, colors="k", linewidth=1.5, label=label)


def _vm_columns(buses: pd.DataFrame) -> tuple[list[str], list[str]]:
    """The ``vm_pu_<id>`` columns (numeric ids in bus-number order) and their ids."""
    vm_cols = [c for c in buses.columns if str(c).startswith("vm_pu_")]
    _require(buses, "buses", ("t_h", "scenario") + (() if vm_cols else ("vm_pu_<bus id>",)))
    ids = [c[len("vm_pu_"):] for c in vm_cols]
    if all(i.isdigit() for i in ids):
        order = np.argsort([int(i) for i in ids], kind="stable")
        vm_cols, ids = [vm_cols[k] for k in order], [ids[k] for k in order]
    return vm_cols, ids


def _check_limits(vm_limits: tuple[float, float]) -> None:
    lo, hi = vm_limits
    if not lo < 1.0 < hi:
        raise ValueError(f"vm_limits={vm_limits!r} must satisfy lo < 1.0 < hi (p.u.)")


def colour_half_width(vm: np.ndarray) -> float:
    """Half the voltage heat map's colour range about 1.0 p.u.: the deviation |V| - 1 that
    :data:`SCALE_QUANTILE` of the finite values of ``vm`` stay within, at least 0.001 p.u."""
    dev = np.abs(np.asarray(vm, dtype=float) - 1.0)
    dev = dev[np.isfinite(dev)]
    return max(float(np.quantile(dev, SCALE_QUANTILE)) if dev.size else 0.0, 1e-3)


def voltage_heatmap(buses: pd.DataFrame, path: str | os.PathLike, *, scenario: int = 0,
                    title: str = "", controller: str = "",
                    vm_limits: tuple[float, float] = (0.95, 1.05)) -> Path:
    """Bus x hour heat map of |V| (p.u.), colours diverging about 1.0 p.u.

    The colour range is symmetric about 1.0 (red above, blue below) and scaled to
    the data: as wide as the deviation from 1.0 that 99.5 % of the values stay
    within (at least 0.001 p.u.), so the few thousandths these feeders move by fill
    the scale and a handful of extreme hours do not wash it out; values beyond take
    the end colours (the colour bar's pointed ends). A voltage limit inside the range
    is drawn on the colour bar; limits outside it are named in its label with the
    margin the data keeps to them (from the extreme values, not the scale). Hours
    missing from the table (or blanked, as a run blanks the hours whose power flow
    diverged) show as blank columns.
    """
    _check_limits(vm_limits)
    lo, hi = vm_limits
    vm_cols, ids = _vm_columns(buses)
    rows = _one_scenario(buses, "buses", scenario)
    t_h = rows["t_h"].to_numpy(dtype=np.int64)
    t0, t1 = int(t_h.min()), int(t_h.max())
    grid = np.full((len(vm_cols), t1 - t0 + 1), np.nan)   # bus x hour, gaps stay NaN
    grid[:, t_h - t0] = rows[vm_cols].to_numpy(dtype=float).T
    finite = np.isfinite(grid).any()
    half = colour_half_width(grid)
    clipped = finite and float(np.nanmax(np.abs(grid - 1.0))) > half
    stamps = _calendar(rows)
    if stamps is not None:          # hour t0 starts at the first row's timestamp
        x0 = mdates.date2num(stamps.iloc[0]) - (int(rows["t_h"].iloc[0]) - t0) / 24.0
        extent = (x0, x0 + (t1 - t0 + 1) / 24.0)
    else:
        extent = (t0, t1 + 1)
    fig = Figure(figsize=(11, 5.5), layout="constrained")
    ax = fig.add_subplot()
    im = ax.imshow(grid, aspect="auto", origin="lower", interpolation="nearest",
                   cmap="RdBu_r", norm=Normalize(1.0 - half, 1.0 + half),
                   extent=(*extent, -0.5, len(ids) - 0.5))
    ticks = np.unique(np.linspace(0, len(ids) - 1, min(len(ids), 12)).round().astype(int))
    ax.set_yticks(ticks, [ids[k] for k in ticks])
    ax.set(ylabel="bus", title=_title("Bus voltage magnitude", title, scenario, controller))
    if stamps is not None:
        _date_axis(ax)
    else:
        ax.set_xlabel("hour of run (h)")
    label = "|V| (p.u.)"
    outside = [v for v in vm_limits if not 1.0 - half <= v <= 1.0 + half]
    if outside and finite:
        low, high = float(np.nanmin(grid)), float(np.nanmax(grid))
        label += (f"\nlimits {lo:g}–{hi:g} p.u. lie outside this scale:\n"
                  f"margin {low - lo:.4f} below, {hi - high:.4f} above")
    if clipped:
        label += f"\n(scale: {100 * SCALE_QUANTILE:g} % of the values)"
    cbar = fig.colorbar(im, ax=ax, label=label, format="%.4f" if half < 0.01 else "%.3f",
                        extend="both" if clipped else "neither")
    for v in vm_limits:
        if v not in outside:
            cbar.ax.axhline(v, color="k", linewidth=1.5, linestyle="--")
    return _save(fig, path)


def _chains(ids: list[str], feeder: Mapping[int, int] | None) -> list[list[int]]:
    """Positions of ``ids`` cut into runs in which each bus hangs from the one before it.

    Without a feeder (or with non-numeric ids) the whole bus order is one run."""
    if not feeder or not all(i.isdigit() for i in ids):
        return [list(range(len(ids)))]
    runs: list[list[int]] = [[0]]
    for k in range(1, len(ids)):
        if feeder.get(int(ids[k])) == int(ids[k - 1]):
            runs[-1].append(k)
        else:
            runs.append([k])
    return runs


def voltage_quantiles(buses: pd.DataFrame, scenario: int = 0) -> pd.DataFrame:
    """Min, median and max of each bus's |V| (p.u.) over the hours of one scenario, NaN hours
    left out; indexed by bus id (in bus-number order), columns ``min``, ``median``, ``max``."""
    vm_cols, ids = _vm_columns(buses)
    vm = _one_scenario(buses, "buses", scenario)[vm_cols].to_numpy(dtype=float)
    seen = np.isfinite(vm).any(axis=0)
    qs = np.full((3, len(ids)), np.nan)
    if seen.any():
        qs[:, seen] = np.nanquantile(vm[:, seen], [0.0, 0.5, 1.0], axis=0)
    return pd.DataFrame(qs.T, index=pd.Index(ids, name="bus"), columns=["min", "median", "max"])


def voltage_profile(buses: pd.DataFrame, path: str | os.PathLike, *, scenario: int = 0,
                    title: str = "", controller: str = "",
                    vm_limits: tuple[float, float] = (0.95, 1.05),
                    feeder: Mapping[int, int] | None = None) -> Path:
    """The feeder's voltage profile: min, median and max of |V| over the run, bus by bus.

    Buses stand in bus-number order (which, in the IEEE feeders, follows the main
    feeder and then each lateral). ``feeder`` maps a bus id to its parent's: the
    line is then broken where a lateral begins, and each lateral is labelled with
    the bus it leaves from. Hours whose voltages are NaN (a diverged power flow,
    blanked) are left out. The limits are drawn where they fall on the axis; the
    axis is scaled to the data, so limits far outside it are named at its edge
    with the margin the run kept to them.
    """
    _check_limits(vm_limits)
    lo, hi = vm_limits
    _, ids = _vm_columns(buses)
    qs = voltage_quantiles(buses, scenario).to_numpy().T
    vmin, vmed, vmax = qs
    x = np.arange(len(ids))
    fig = Figure(figsize=(11, 5), layout="constrained")
    ax = fig.add_subplot()
    last = [-99, -99]                      # where the labels of the two rows last stood
    gap = max(2, int(np.ceil(0.04 * len(ids))))   # bus positions a label takes, about
    for k, run in enumerate(_chains(ids, feeder)):
        ax.fill_between(x[run], vmin[run], vmax[run], color="#9ecae1", alpha=0.6, linewidth=0,
                        label="min–max over the run" if k == 0 else None)
        ax.plot(x[run], vmed[run], color="#1f4e79", marker="o", markersize=3, linewidth=1.3,
                label="median" if k == 0 else None)
        if k and feeder:
            ax.axvline(run[0] - 0.5, color="0.6", linewidth=0.6)
            row = 0 if run[0] - last[0] >= gap else 1     # a second row where they crowd
            last[row] = run[0]
            ax.annotate(f"from {feeder.get(int(ids[run[0]]), '?')}",
                        (run[0] - 0.4, 1.0 - 0.035 * row), xycoords=("data", "axes fraction"),
                        va="top", fontsize="x-small", color="0.35")
    finite = np.isfinite(qs)
    low = float(np.min(qs[finite])) if finite.any() else lo
    high = float(np.max(qs[finite])) if finite.any() else hi
    pad = max(0.15 * (high - low), 5e-4)
    ylo, yhi = low - pad, high + pad
    for v, name in ((lo, "lower"), (hi, "upper")):
        if ylo - 3 * pad <= v <= yhi + 3 * pad:           # near enough: drawn, axis widened
            ylo, yhi = min(ylo, v - pad / 2), max(yhi, v + pad / 2)
            ax.axhline(v, color=_C_LIMIT, linestyle="--", linewidth=1.2,
                       label=f"{name} limit {v:g} p.u.")
        else:
            margin = low - v if v < 1.0 else v - high
            ax.annotate(f"{name} limit {v:g} p.u. off the axis ({'↓' if v < 1 else '↑'}), "
                        f"margin {margin:.4f} p.u.", (0.01, 0.02 if v < 1 else 0.97),
                        xycoords="axes fraction", va="bottom" if v < 1 else "top",
                        fontsize="small", color=_C_LIMIT)
    ax.set_ylim(ylo, yhi)
    step = max(1, int(np.ceil(len(ids) / 40)))
    ax.set_xticks(x[::step], [ids[k] for k in x[::step]], fontsize="small")
    ax.set_xlim(-0.6, len(ids) - 0.4)
    ax.set(xlabel="bus (bus-number order)", ylabel="|V| (p.u.)",
           title=_title("Feeder voltage profile", title, scenario, controller))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 0.06), fontsize="small", framealpha=0.9)
    return _save(fig, path)


def daily_renewables(metrics: pd.DataFrame, path: str | os.PathLike, *, scenario: int = 0,
                     title: str = "", controller: str = "") -> Path:
    """Daily available vs accommodated renewable energy, curtailment shaded, and the accommodation rate."""
    daily = daily_energy(metrics, scenario)
    x, calendar = _day_x(daily)
    style = _bar_style(len(x))
    fig = Figure(figsize=(11, 6.5), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    acc = daily["renewable_mwh"].to_numpy()
    curt = np.clip(daily["renewable_avail_mwh"].to_numpy() - acc, 0.0, None)
    _bars(top, x, acc, style, color=_C_REN, label="accommodated")
    _bars(top, x, curt, style, bottom=acc, color=_C_CURT, hatch="//" if len(x) <= 60 else None,
          label="curtailed")
    _day_line(top, x, daily["renewable_avail_mwh"].to_numpy(), style, "available")
    top.set(ylabel="energy (MWh/day)",
            title=_title("Daily renewable energy", title, scenario, controller))
    top.legend(loc="best", fontsize="small", framealpha=0.9)
    _bars(bottom, x, daily["accommodation_pct"].to_numpy(), style, color=_C_REN)
    bottom.set(ylim=(0, 105), ylabel="accommodation (%)")
    _day_axis(bottom, x, style, calendar)
    return _save(fig, path)


def generation_mix(metrics: pd.DataFrame, path: str | os.PathLike, *, scenario: int = 0,
                   title: str = "", controller: str = "") -> Path:
    """Daily energy by source, stacked: renewable, thermal, grid import; export below zero; load as a line.

    What the stack supplies is the load plus the network losses plus what the
    feeder exports: supply (renewable + thermal + import) = load + losses + export.
    So on a day without export the stack stands above the load line by the losses,
    and on a day that exports it stands higher still, by the losses plus the export
    drawn below zero.
    """
    daily = daily_energy(metrics, scenario)
    x, calendar = _day_x(daily)
    style = _bar_style(len(x))
    fig = Figure(figsize=(11, 5.5), layout="constrained")
    ax = fig.add_subplot()
    bottom = np.zeros(len(x))
    for col, colour, label in (("renewable_mwh", _C_REN, "renewable (accommodated)"),
                               ("thermal_mwh", _C_THERM, "thermal"),
                               ("import_mwh", _C_IMP, "grid import")):
        values = daily[col].to_numpy()
        _bars(ax, x, values, style, bottom=bottom, color=colour, label=label)
        bottom = bottom + values
    _bars(ax, x, -daily["export_mwh"].to_numpy(), style, color=_C_EXP, label="grid export")
    _day_line(ax, x, daily["load_mwh"].to_numpy(), style, "load")
    ax.axhline(0.0, color="k", linewidth=0.6)
    ax.set(ylabel="energy (MWh/day)",
           title=_title("Daily generation mix", title, scenario, controller))
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize="small")
    _day_axis(ax, x, style, calendar)
    return _save(fig, path)


def daily_violation_hours(metrics: pd.DataFrame, scenario: int = 0) -> pd.DataFrame:
    """Per day (= t_h // 24) of one scenario: ``hours`` (rows in the day), the hours with each
    class of :data:`VIOLATION_CLASSES` violated (int), ``reward_mean`` (the day's mean hourly
    reward) and, where the table has a ``timestamp``, ``start`` (the day's first hour)."""
    _require(metrics, "metrics", ("t_h", "scenario", "reward", *VIOLATION_CLASSES))
    rows = _one_scenario(metrics, "metrics", scenario)
    day = rows["t_h"].to_numpy() // 24
    flags = rows[list(VIOLATION_CLASSES)].astype(bool).astype(np.int64).groupby(day)
    daily = flags.sum().rename_axis("day")
    daily.insert(0, "hours", flags.size())
    daily["reward_mean"] = rows["reward"].astype(float).groupby(day).mean()
    if (stamps := _calendar(rows)) is not None:
        daily["start"] = stamps.groupby(day).min()
    return daily


def daily_violations(metrics: pd.DataFrame, path: str | os.PathLike, *, scenario: int = 0,
                     title: str = "", controller: str = "") -> Path:
    """Hours per day with each constraint class violated, one panel per class, under the
    day's mean hourly reward (Eq. reward_func).

    The classes are those the reward penalises (:data:`VIOLATION_CLASSES`): a load
    bus outside its voltage limits, a generator outside its reactive limits, a branch
    over its rating, and a power flow that did not converge. Each panel names its
    total hours in the run; an hour breaking two classes counts in both panels.
    """
    daily = daily_violation_hours(metrics, scenario)
    hours = daily["hours"].to_numpy()
    x, calendar = _day_x(daily)
    style = _bar_style(len(x))
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    axes = fig.subplots(1 + len(VIOLATION_CLASSES), 1, sharex=True,
                        height_ratios=(1.6,) + (1,) * len(VIOLATION_CLASSES))
    axes[0].plot(x, daily["reward_mean"].to_numpy(), color="#1f4e79", linewidth=1.2,
                 marker="o" if len(x) <= 60 else None, markersize=3)
    axes[0].set(ylabel="reward per hour\n(daily mean)",
                title=_title("Constraint violations per day", title, scenario, controller))
    axes[0].grid(alpha=0.3)
    top = max(int(hours.max()), 1)
    for ax, (col, name) in zip(axes[1:], VIOLATION_CLASSES.items()):
        n = daily[col].to_numpy()
        _bars(ax, x, n, style, color=_C_LIMIT)
        total = int(n.sum())
        ax.text(0.005, 0.92, f"{name}: {total} h of {int(hours.sum())}" if total
                else f"{name}: none", transform=ax.transAxes, va="top", fontsize="small",
                color=_C_LIMIT if total else "0.35")
        ax.set_ylim(0, top * 1.25)
        ax.set_yticks([0, top])
        ax.set_ylabel("h/day", fontsize="small")
    _day_axis(axes[-1], x, style, calendar)
    return _save(fig, path)


FIGURES = ("voltage_heatmap", "voltage_profile", "daily_renewables", "generation_mix",
           "violations")
"""The figures :func:`write_all` draws, by file stem, in its order."""


def write_all(tables: Mapping[str, pd.DataFrame], out_dir: str | os.PathLike, *,
              title: str = "", controller: str = "", scenario: int = 0,
              vm_limits: tuple[float, float] = (0.95, 1.05),
              feeder: Mapping[int, int] | None = None,
              figures: Collection[str] | None = None) -> list[Path]:
    """Write every figure the present tables allow into ``out_dir``; return their paths.

    ``buses`` gives ``voltage_heatmap.png`` and ``voltage_profile.png``; ``metrics``
    gives ``daily_renewables.png``, ``generation_mix.png`` and ``violations.png``.
    ``title`` (the scenario) and ``controller`` name the run in every title. An
    absent table skips its figures; a present table lacking columns raises.
    ``figures``: only these of :data:`FIGURES` (default all), e.g. to share the figures
    between two processes (:class:`twin.protocol.Beside`).
    """
    want = set(FIGURES if figures is None else figures)
    if want - set(FIGURES):
        raise ValueError(f"unknown figures {sorted(want - set(FIGURES))}; known: {list(FIGURES)}")
    out = Path(out_dir)
    written: list[Path] = []
    if (buses := tables.get("buses")) is not None:
        if "voltage_heatmap" in want:
            written.append(voltage_heatmap(buses, out / "voltage_heatmap.png", scenario=scenario,
                                           title=title, controller=controller,
                                           vm_limits=vm_limits))
        if "voltage_profile" in want:
            written.append(voltage_profile(buses, out / "voltage_profile.png", scenario=scenario,
                                           title=title, controller=controller,
                                           vm_limits=vm_limits, feeder=feeder))
    if (metrics := tables.get("metrics")) is not None:
        for func, name in ((daily_renewables, "daily_renewables"),
                           (generation_mix, "generation_mix"),
                           (daily_violations, "violations")):
            if name in want:
                written.append(func(metrics, out / f"{name}.png", scenario=scenario,
                                    title=title, controller=controller))
    return written
