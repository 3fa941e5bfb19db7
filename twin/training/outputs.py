"""What a training run writes: the file names, the episode log (``train_log.csv``), the
reward plot (paper Fig. att_train_res) and the progress bars."""

from __future__ import annotations

import csv
import io
import math
import os
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from twin.results import temp_beside
from twin.scenario import Scenario

LOG_COLUMNS = ("episode", "reward", "alpha_vol", "steps", "wall_s", "critic_loss", "actor_loss",
               "eval_reward", "eval_alpha_vol", "eval_learning")
POLICY_FILE = "policy.safetensors"
BEST_FILE = "best_policy.safetensors"
STATE_DIR = "state"
LOG_FILE = "train_log.csv"
PLOT_FILE = "train_reward.png"


def default_out(scenario: Scenario) -> Path:
    return Path("results") / (scenario.name or Path(scenario.source).stem or "scenario") / "train"


def _bar(enabled: bool, **kw):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(file=sys.stderr, dynamic_ncols=True, mininterval=0.5, **kw)


def _replace_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_beside(path)           # 666 less the umask, not mkstemp's 600
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_log(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=LOG_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, math.nan) for k in LOG_COLUMNS})
    _replace_text(path, buf.getvalue())


def moving_average(values, window: int) -> np.ndarray:
    """Mean of each value and the ``window - 1`` before it (fewer at the start)."""
    v = np.asarray(values, dtype=float)
    c = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(1, v.size + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def _evaluations(ax, episodes, values, reference, label: str, reference_label: str) -> None:
    """The evaluations (NaN between them) as points, and nominal's value as a dashed line."""
    ok = np.isfinite(values)
    if ok.any():
        ax.plot(episodes[ok], values[ok], "o-", color="#d95f02", markersize=3, linewidth=1.0,
                label=label)
    if reference is not None and np.isfinite(reference):
        ax.axhline(reference, color="#555555", linestyle="--", linewidth=1.0,
                   label=reference_label)


def reward_plot(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike, *, title: str = "",
                reference: float | None = None,
                reference_alpha_vol: float | None = None) -> Path:
    """Episode rewards and their average over 100 episodes (min(100, n)); paper Fig. att_train_res.

    With evaluations, their rewards beside ``reference`` (nominal's), and a second panel of
    their alpha_vol beside ``reference_alpha_vol``.
    """
    from matplotlib.figure import Figure

    ep = np.array([r["episode"] for r in rows], dtype=float)
    rew = np.array([r["reward"] for r in rows], dtype=float)
    w = max(1, min(100, rew.size))
    ev_alpha = np.array([r.get("eval_alpha_vol", math.nan) for r in rows], dtype=float)
    two = bool(np.isfinite(ev_alpha).any())
    fig = Figure(figsize=(8, 6.5 if two else 4.5), layout="constrained")
    if two:
        ax, ax_v = fig.subplots(2, 1, sharex=True, height_ratios=[2, 1])
    else:
        ax = fig.add_subplot()
    ax.plot(ep, rew, color="#9ecae1", linewidth=0.8, label="episode reward")
    ax.plot(ep, moving_average(rew, w), color="#1f4e79", linewidth=1.8,
            label=f"average over {w} episodes")
    ev = np.array([r.get("eval_reward", math.nan) for r in rows], dtype=float)
    _evaluations(ax, ep, ev, reference, "evaluation (no exploration noise)",
                 "nominal on the evaluation episodes")
    ax.set(xlabel="" if two else "episode", ylabel="reward per episode",
           title=f"DDPG training{' — ' + title if title else ''}")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    if two:
        _evaluations(ax_v, ep, ev_alpha, reference_alpha_vol, "evaluation", "nominal")
        ax_v.set(xlabel="episode", ylabel="alpha_vol (%)")
        ax_v.grid(alpha=0.3)
        ax_v.legend(loc="best", fontsize="small")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_beside(path)
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=120)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
