"""PNG figures of a run's hourly tables: bus voltages, renewables, generation mix, reward.

Inputs are the long tables a run writes (one row per ``(t_h, scenario)``):
``metrics`` (hourly powers in MW, reward terms) and ``buses`` (one ``vm_pu_<id>``
column per bus). Rows are hourly, so a day's energy in MWh is the sum of its
hourly MW values; day = ``t_h // 24`` and a partial last day sums only its hours.

Figures are built on :class:`matplotlib.figure.Figure` without pyplot, so the
module touches no global backend state and is safe in a headless run. Every
PNG is written to a temporary name in its folder and then ``os.replace``-d,
so a reader never sees half a file.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

__all__ = ["daily_energy", "voltage_heatmap", "daily_renewables", "generation_mix",
           "reward_trace", "write_all"]

DPI = 120
_ENERGY_COLUMNS = ("p_load_mw", "p_renewable_avail_mw", "p_renewable_mw",
                   "p_curtailed_mw", "p_thermal_mw", "p_slack_mw")
# Colours: renewable green, curtailed pale orange, thermal grey-brown, grid blue.
_C_REN, _C_CURT, _C_THERM, _C_IMP, _C_EXP = "#2a9d4b", "#f4a261", "#8d6e63", "#4a7ebb", "#9ecae1"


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


def _title(what: str, title: str, scenario: int) -> str:
    return f"{what} — {title}, scenario {scenario}" if title else f"{what} — scenario {scenario}"


def _save(fig: Figure, path: str | os.PathLike) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=DPI)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def daily_energy(metrics: pd.DataFrame, scenario: int = 0) -> pd.DataFrame:
    """Daily energies (MWh) of one scenario, indexed by ``day`` (= t_h // 24).

    Columns: ``hours`` (rows in the day), ``load_mwh``, ``renewable_avail_mwh``,
    ``renewable_mwh`` (accommodated), ``curtailed_mwh``, ``thermal_mwh``,
    ``import_mwh`` (sum of the hourly positive part of ``p_slack_mw``),
    ``export_mwh`` (sum of the hourly negative part, as a positive number) and
    ``accommodation_pct`` = 100 renewable / available (NaN on a day with
    nothing available). Import and export are split hour by hour, so a day
    that imports at night and exports at noon shows both.
    """
    _require(metrics, "metrics", ("t_h", "scenario", *_ENERGY_COLUMNS))
    rows = _one_scenario(metrics, "metrics", scenario)
    mw = rows[list(_ENERGY_COLUMNS)].astype(float)   # 1-h rows: MW x 1 h = MWh
    hourly = mw.drop(columns="p_slack_mw").rename(columns=lambda c: c[2:] + "h")
    hourly.insert(0, "hours", 1)
    hourly["import_mwh"] = mw["p_slack_mw"].clip(lower=0.0)     # split hour by hour,
    hourly["export_mwh"] = -mw["p_slack_mw"].clip(upper=0.0)    # before the daily sum
    daily = hourly.groupby(rows["t_h"].to_numpy() // 24).sum().rename_axis("day")
    avail = daily["renewable_avail_mwh"]
    daily["accommodation_pct"] = (100.0 * daily["renewable_mwh"] / avail).where(avail > 0)
    return daily


def _bar_style(n_days: int) -> dict:
    # Many days: touching bars without edges read as an area and draw fast.
    return {"width": 1.0, "linewidth": 0} if n_days > 60 else {"width": 0.8}


def _day_axis(ax, days: np.ndarray, style: dict) -> None:
    # A tick per day for short runs; a one-day run would otherwise get fractional days.
    if len(days) <= 31:
        ax.set_xticks(days)
    ax.set_xlim(days[0] - 0.5 - style["width"] / 4, days[-1] + 0.5 + style["width"] / 4)
    ax.set_xlabel("day of run")


def _day_line(ax, days: np.ndarray, values: np.ndarray, style: dict, label: str) -> None:
    """A daily total drawn as a level segment across each day's bar."""
    half = style["width"] / 2
    ax.hlines(values, days - half, days + half, colors="k", linewidth=1.5, label=label)


def voltage_heatmap(buses: pd.DataFrame, path: str | os.PathLike, *, scenario: int = 0,
                    title: str = "", vm_limits: tuple[float, float] = (0.95, 1.05)) -> Path:
    """Bus x hour heat map of |V| (p.u.), colours diverging about 1.0 p.u.

    The colour range is symmetric about 1.0 and covers both ``vm_limits`` and
    every value present; the limits are drawn as lines on the colour bar.
    Hours missing from the table show as blank columns.
    """
    lo, hi = vm_limits
    if not lo < 1.0 < hi:
        raise ValueError(f"vm_limits={vm_limits!r} must satisfy lo < 1.0 < hi (p.u.)")
    vm_cols = [c for c in buses.columns if str(c).startswith("vm_pu_")]
    _require(buses, "buses", ("t_h", "scenario") + (() if vm_cols else ("vm_pu_<bus id>",)))
    ids = [c[len("vm_pu_"):] for c in vm_cols]
    if all(i.isdigit() for i in ids):
        order = np.argsort([int(i) for i in ids], kind="stable")
        vm_cols, ids = [vm_cols[k] for k in order], [ids[k] for k in order]
    rows = _one_scenario(buses, "buses", scenario)
    t_h = rows["t_h"].to_numpy(dtype=np.int64)
    t0, t1 = int(t_h.min()), int(t_h.max())
    grid = np.full((len(vm_cols), t1 - t0 + 1), np.nan)   # bus x hour, gaps stay NaN
    grid[:, t_h - t0] = rows[vm_cols].to_numpy(dtype=float).T
    dev = np.nanmax(np.abs(grid - 1.0)) if np.isfinite(grid).any() else 0.0
    half = max(1.0 - lo, hi - 1.0, float(dev))
    fig = Figure(figsize=(11, 5.5), layout="constrained")
    ax = fig.add_subplot()
    im = ax.imshow(grid, aspect="auto", origin="lower", interpolation="nearest",
                   cmap="RdBu_r", norm=Normalize(1.0 - half, 1.0 + half),
                   extent=(t0, t1 + 1, -0.5, len(ids) - 0.5))
    ticks = np.unique(np.linspace(0, len(ids) - 1, min(len(ids), 12)).round().astype(int))
    ax.set_yticks(ticks, [ids[k] for k in ticks])
    ax.set(xlabel="hour of run (h)", ylabel="bus id",
           title=_title("Bus voltage magnitude", title, scenario))
    cbar = fig.colorbar(im, ax=ax, label="|V| (p.u.)")
    for v in vm_limits:
        cbar.ax.axhline(v, color="k", linewidth=1.0, linestyle="--")
    return _save(fig, path)


def daily_renewables(metrics: pd.DataFrame, path: str | os.PathLike, *, scenario: int = 0,
                     title: str = "") -> Path:
    """Daily available vs accommodated renewable energy, curtailment shaded, and the accommodation rate."""
    daily = daily_energy(metrics, scenario)
    days = daily.index.to_numpy()
    style = _bar_style(len(days))
    fig = Figure(figsize=(11, 6.5), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    acc = daily["renewable_mwh"].to_numpy()
    curt = np.clip(daily["renewable_avail_mwh"].to_numpy() - acc, 0.0, None)
    top.bar(days, acc, color=_C_REN, label="accommodated", **style)
    top.bar(days, curt, bottom=acc, color=_C_CURT, hatch="//" if len(days) <= 60 else None,
            label="curtailed", **style)
    _day_line(top, days, daily["renewable_avail_mwh"].to_numpy(), style, "available")
    top.set(ylabel="energy (MWh/day)", title=_title("Daily renewable energy", title, scenario))
    top.legend(loc="best", fontsize="small", framealpha=0.9)
    bottom.bar(days, daily["accommodation_pct"].to_numpy(), color=_C_REN, **style)
    bottom.set(ylim=(0, 105), ylabel="accommodation (%)")
    _day_axis(bottom, days, style)
    return _save(fig, path)


def generation_mix(metrics: pd.DataFrame, path: str | os.PathLike, *, scenario: int = 0,
                   title: str = "") -> Path:
    """Daily energy by source, stacked: renewable, thermal, grid import; export below zero; load as a line.

    The stack exceeds the load line by the network losses (supply = load + losses).
    """
    daily = daily_energy(metrics, scenario)
    days = daily.index.to_numpy()
    style = _bar_style(len(days))
    fig = Figure(figsize=(11, 5.5), layout="constrained")
    ax = fig.add_subplot()
    bottom = np.zeros(len(days))
    for col, colour, label in (("renewable_mwh", _C_REN, "renewable (accommodated)"),
                               ("thermal_mwh", _C_THERM, "thermal"),
                               ("import_mwh", _C_IMP, "grid import")):
        values = daily[col].to_numpy()
        ax.bar(days, values, bottom=bottom, color=colour, label=label, **style)
        bottom = bottom + values
    ax.bar(days, -daily["export_mwh"].to_numpy(), color=_C_EXP, label="grid export", **style)
    _day_line(ax, days, daily["load_mwh"].to_numpy(), style, "load")
    ax.axhline(0.0, color="k", linewidth=0.6)
    ax.set(ylabel="energy (MWh/day)", title=_title("Daily generation mix", title, scenario))
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize="small")
    _day_axis(ax, days, style)
    return _save(fig, path)


def reward_trace(metrics: pd.DataFrame, path: str | os.PathLike, *, scenario: int = 0,
                 title: str = "", hours: int | None = None) -> Path:
    """Hourly reward, Eq. (reward_func), over the first ``hours`` hours (all by default).

    Hours with a constraint penalty (``penalty`` != 0) are marked on the trace.
    """
    if hours is not None and hours < 1:
        raise ValueError(f"hours={hours!r} must be a positive number of hours, or None for all")
    _require(metrics, "metrics", ("t_h", "scenario", "reward", "penalty"))
    rows = _one_scenario(metrics, "metrics", scenario)
    if hours is not None:
        rows = rows[rows["t_h"] < rows["t_h"].iloc[0] + hours]
    t_h = rows["t_h"].to_numpy()
    reward = rows["reward"].to_numpy(dtype=float)
    hit = rows["penalty"].to_numpy(dtype=float) != 0.0
    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax = fig.add_subplot()
    ax.plot(t_h, reward, color="#1f4e79", linewidth=1.0,
            marker="o" if len(t_h) <= 200 else None, markersize=3, label="reward")
    if hit.any():
        ax.plot(t_h[hit], reward[hit], linestyle="none", marker="x", color="#c0392b",
                markersize=6, label=f"penalised hour ({int(hit.sum())})")
    ax.set(xlabel="hour of run (h)", ylabel="reward per hour",
           title=_title("Hourly reward", title, scenario))
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


def write_all(tables: Mapping[str, pd.DataFrame], out_dir: str | os.PathLike, *,
              title: str = "", scenario: int = 0) -> list[Path]:
    """Write every figure the present tables allow into ``out_dir``; return their paths.

    ``buses`` gives ``voltage_heatmap.png``; ``metrics`` gives
    ``daily_renewables.png``, ``generation_mix.png`` and ``reward.png``. An
    absent table skips its figures; a present table lacking columns raises.
    """
    out = Path(out_dir)
    written: list[Path] = []
    if (buses := tables.get("buses")) is not None:
        written.append(voltage_heatmap(buses, out / "voltage_heatmap.png",
                                       scenario=scenario, title=title))
    if (metrics := tables.get("metrics")) is not None:
        for func, name in ((daily_renewables, "daily_renewables.png"),
                           (generation_mix, "generation_mix.png"),
                           (reward_trace, "reward.png")):
            written.append(func(metrics, out / name, scenario=scenario, title=title))
    return written
