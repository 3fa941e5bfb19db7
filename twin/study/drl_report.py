"""The DRL study's files (:mod:`twin.study.drl`): curves, evaluation plot and tables.

From the runs' flat results and their folders (``runs/<name>/train_log.csv``,
``eval_hourly.csv``), per network:

- ``curves.png``: reward per episode averaged over windows of 100 episodes (min(100, n) while
  fewer have run, as Fig. att_train_res), mean over seeds with a 95 % band;
- ``eval_reward.png``: the evaluation's reward of each of its first hours (Fig. att_eval_res),
  mean over the evaluation episodes, then over seeds with a 95 % band;
- ``time_per_episode.csv`` / ``.md``: training time per episode (Table drl_time_cost): the CPU
  time of the run's process (:func:`time.process_time`, the figure to compare on a shared
  machine) beside the wall time, and a cloned start's cloning stage (CPU seconds, once per run);
- ``scores.csv`` / ``.md``: SCORE, alpha_vol, alpha_RER and violated hours per group.

Bands and intervals are Student-t 95 % intervals of the mean over seeds (none for one seed).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["write_report", "mean_ci", "REPORT_FILES"]

REPORT_FILES = ("curves.png", "eval_reward.png", "time_per_episode.csv", "time_per_episode.md",
                "scores.csv", "scores.md")

_METRICS = (("score", "SCORE"), ("alpha_vol", "alpha_vol (%)"), ("alpha_rer", "alpha_RER (%)"),
            ("violated_hours", "violated hours (%)"))


def mean_ci(values: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """(mean, half width of its 95 % Student-t interval) of the finite values; the half width
    is NaN for fewer than two."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    from scipy.stats import t

    return float(v.mean()), float(t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


def _band(curves: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, mean, half width) over seeds of curves cut to the shortest."""
    n = min(c.size for c in curves)
    stack = np.stack([c[:n] for c in curves])
    mean_half = [mean_ci(stack[:, i]) for i in range(n)]
    return (np.arange(1, n + 1), np.array([m for m, _ in mean_half]),
            np.array([h for _, h in mean_half]))


def _groups(results: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        if "error" not in r:
            out.setdefault(r["group"], []).append(r)
    return out


def _column(path: Path, name: str) -> np.ndarray:
    with open(path, newline="") as fh:
        return np.array([float(row[name]) if row[name] not in ("", "nan") else math.nan
                         for row in csv.DictReader(fh)])


def _eval_mean(path: Path) -> np.ndarray:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))[1:]
    return np.nanmean(np.array([[float(v) for v in r[1:]] for r in rows]), axis=1)


def write_report(out: Path, results: list[dict[str, Any]], *, title: str = "",
                 eval_hours: int = 100) -> list[Path]:
    """Every file of the module docstring into ``out``; returns their paths."""
    groups = _groups(results)
    paths = [_curves(out, groups, title), _eval_plot(out, groups, title, eval_hours)]
    paths += _tables(out, groups)
    return paths


def _plot_bands(ax, series: dict[str, list[np.ndarray]]) -> None:
    for name, curves in series.items():
        if not curves:
            continue
        x, m, h = _band(curves)
        (line,) = ax.plot(x, m, label=f"{name} (n={len(curves)})")
        if np.isfinite(h).any():
            ax.fill_between(x, m - h, m + h, color=line.get_color(), alpha=0.2, linewidth=0)


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    from twin.results import temp_beside

    fd, tmp = temp_beside(path)
    import os

    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110, format="png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        Path(tmp).unlink(missing_ok=True)
    return path


def _figure(n_panels: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, n_panels, figsize=(6 * n_panels, 4), squeeze=False)


def _start(r: dict[str, Any]) -> str:
    return r.get("start") or "scratch"          # results written before the starts: scratch


def _split(groups: dict[str, list[dict[str, Any]]]) -> list[tuple[str, list[str]]]:
    """The panels: DDPG's encoder variants, the algorithms (their shared encoder), both from
    scratch; and every group from the cloned policy."""
    scratch = {g: rs for g, rs in groups.items() if _start(rs[0]) == "scratch"}
    cloned = [g for g, rs in groups.items() if _start(rs[0]) != "scratch"]
    ddpg = [g for g, rs in scratch.items() if rs[0]["algorithm"] == "ddpg"]
    other = [g for g, rs in scratch.items() if rs[0]["algorithm"] != "ddpg"]
    if other:
        enc = groups[other[0]][0]["encoder"]
        other = [g for g in ddpg if groups[g][0]["encoder"] == enc] + other
    return [(t, p) for t, p in (("encoders (DDPG)", ddpg), ("algorithms", other),
                                ("from the cloned policy", cloned)) if p]


def _curves(out: Path, groups, title: str) -> Path:
    from twin.training.outputs import moving_average

    panels = _split(groups) or [("", [])]
    fig, axes = _figure(len(panels))
    for ax, (name, members) in zip(axes[0], panels):
        series = {}
        for g in members:
            curves = []
            for r in groups[g]:
                rewards = _column(out / "runs" / r["run"] / "train_log.csv", "reward")
                curves.append(moving_average(rewards, 100))
            series[g] = curves
        _panel(ax, series, "episode", "episode reward, mean of the last min(100, n)",
               f"{title}: {name}" if title else name)
    fig.tight_layout()
    return _save(fig, out / "curves.png")


def _eval_plot(out: Path, groups, title: str, eval_hours: int) -> Path:
    panels = _split(groups) or [("", [])]
    fig, axes = _figure(len(panels))
    for ax, (name, members) in zip(axes[0], panels):
        series = {g: [_eval_mean(out / "runs" / r["run"] / "eval_hourly.csv")[:eval_hours]
                      for r in groups[g]] for g in members}
        _panel(ax, series, "evaluation hour", "reward of the hour (Eq. reward_func)",
               f"{title}: {name}, evaluation" if title else name)
    fig.tight_layout()
    return _save(fig, out / "eval_reward.png")


def _panel(ax, series: dict, xlabel: str, ylabel: str, title: str) -> None:
    """One panel: each group's mean and band (:func:`_plot_bands`), labelled, with a legend
    where there are groups."""
    _plot_bands(ax, series)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize=8, loc="lower right")


def _fmt(mean: float, half: float, digits: int) -> str:
    if not np.isfinite(mean):
        return "-"
    return f"{mean:.{digits}f}" + (f" ± {half:.{digits}f}" if np.isfinite(half) else "")


def _tables(out: Path, groups) -> list[Path]:
    from twin.training.outputs import _replace_text

    time_rows, score_rows = [], []
    for g, rs in groups.items():
        base = {"group": g, "algorithm": rs[0]["algorithm"], "encoder": rs[0]["encoder"],
                "start": _start(rs[0]), "seeds": len(rs), "episodes": min(r["episodes"] for r in rs)}
        row = dict(base)
        for key in ("cpu_s_per_episode", "s_per_episode", "clone_cpu_s"):
            row[key], row[f"{key}_ci95"] = mean_ci([r.get(key) for r in rs])
        time_rows.append(row)
        row = dict(base)
        for key, _ in _METRICS:
            row[key], row[f"{key}_ci95"] = mean_ci([r[key] for r in rs])
        score_rows.append(row)
    paths = []
    for stem, rows, cols in (
            ("time_per_episode", time_rows, [("cpu_s_per_episode", "CPU s per episode", 2),
                                             ("s_per_episode", "wall s per episode", 2),
                                             ("clone_cpu_s", "cloning stage, CPU s", 1)]),
            ("scores", score_rows, [(k, label, 4 if k.startswith("alpha") else 1)
                                    for k, label in _METRICS])):
        fields = ["group", "algorithm", "encoder", "start", "seeds", "episodes"]
        fields += [f for k, _, _ in cols for f in (k, f"{k}_ci95")]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
        paths.append(out / f"{stem}.csv")
        _replace_text(paths[-1], buf.getvalue())
        head = ["run group", "seeds", "episodes"] + [label + " (95 % CI)" for _, label, _ in cols]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in rows:
            cells = [r["group"], str(r["seeds"]), str(r["episodes"])]
            cells += [_fmt(r[k], r[f"{k}_ci95"], d) for k, _, d in cols]
            lines.append("| " + " | ".join(cells) + " |")
        paths.append(out / f"{stem}.md")
        _replace_text(paths[-1], "\n".join(lines) + "\n")
    return paths
