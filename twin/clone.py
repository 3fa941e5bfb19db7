"""Behaviour cloning: the learning controller's actor and encoder fitted to a teacher's hours.

The first stage of ``python -m twin.train --clone TEACHER``. A DDPG actor that
starts anywhere near ``nominal`` never finds the narrow set of actions that
keep every unit inside its reactive limits; a teacher that does (``qsens``, a
controller of its own) shows it. The stage:

1. **collects** hours from the batched twin with the teacher in charge
   (:func:`collect`): ``rows`` weather years side by side, each from a start
   hour drawn from the seed, the first ``lookback + 1`` hours filling the
   windows' history, then ``hours`` decision hours. For each decision hour it
   keeps the windows' node features (the same X_t the ``ddpg`` controller and
   ``TwinEnv`` build), Z_t (:func:`twin.features.hour_features`) and the
   teacher's action as the units carried it out, normalised as
   :class:`twin.env.ExternalController` maps actions: p onto the hour's window,
   q (``action_mode`` q) onto the unit's capability at that p, or v onto
   [v_min, v_max]. Entries without a choice (a point window, a unit out of
   service) are NaN and not fitted.
2. **fits** the policy (:func:`fit`): the encoder and actor together, the mean
   squared error of the tanh action against those targets, Adam, minibatches
   drawn from the seed; the last rows are held out and their error is reported
   beside the training error every epoch.

Cloning ``ip`` or ``lqp`` directly was measured to fail (their solutions sit
exactly on the limits, and a regression error of any size crosses them); the
teacher should keep margins.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, cast

import numpy as np

from twin.build import build
from twin.components.base import HOURS_PER_YEAR
from twin.control import Action, ControllerStage
from twin.env import ExternalController, check_action_mode, history_lookback, window_offsets
from twin.features import (HOUR_QUANTILES, hour_feature_size, hour_features,
                           node_feature_size, node_features)
from twin.scenario import Scenario

__all__ = ["CloneData", "CloneOptions", "collect", "fit", "clone_policy"]


@dataclass(frozen=True)
class CloneOptions:
    """The cloning stage's settings (``python -m twin.train --clone ...``)."""

    teacher: str = "qsens"
    """The controller whose hours are cloned (an alias or ``module:Class``)."""
    rows: int = 16
    """Weather years collected side by side."""
    hours: int = 1000
    """Decision hours per row (after the windows' history)."""
    epochs: int = 10
    batch_size: int = 128
    lr: float = 1e-3
    val_rows: int = 2
    """Rows held out to measure the fit on hours it did not see."""
    hour_features: bool = True
    """The policy reads Z_t, the hour it acts for; False is the ablation without it."""

    def check(self) -> None:
        problems = []
        for name in ("rows", "hours", "epochs", "batch_size"):
            if int(getattr(self, name)) < 1:
                problems.append(f"clone {name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= int(self.val_rows) < int(self.rows):
            problems.append(f"clone val_rows must be in [0, rows), got {self.val_rows}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            problems.append(f"clone lr must be > 0, got {self.lr}")
        if problems:
            raise ValueError("; ".join(problems))


@dataclass
class CloneData:
    """The teacher's hours: everything :func:`fit` needs, float32."""

    history: np.ndarray
    """(rows, lookback + 1 + hours, N, F') node features after each hour (X_{t+1})."""
    hour: np.ndarray
    """(rows, hours, N, F_h) Z_t of each decision hour."""
    target: np.ndarray
    """(rows, hours, 2 n_gen) the teacher's normalised action; NaN where there was no choice."""
    reward: np.ndarray
    """(rows, hours) Eq. reward_func of the teacher's hours."""
    n_violated: np.ndarray
    """(rows, hours) violated constraints of the teacher's hours."""
    lookback: int
    offsets: tuple[np.ndarray, np.ndarray, np.ndarray]
    wall_s: float
    start_hours: tuple[int, ...] = ()
    """Each row's first hour of the year (its history starts there)."""
    weather_seeds: tuple[int, ...] = ()

    @property
    def shape(self) -> tuple[int, int]:
        return self.target.shape[:2]

    def windows(self, rows: np.ndarray, t: np.ndarray) -> list[np.ndarray]:
        """Raw recent, daily and weekly windows (B, N, F', T) of decision hours ``t`` of ``rows``
        (hour index into the decision hours), as ``TwinEnv`` observes them."""
        now = self.lookback + np.asarray(t)                    # X_t: features after hour t - 1
        out = []
        for o in self.offsets:
            w = self.history[np.asarray(rows)[:, None], now[:, None] - o[None, :]]  # (B, T, N, F')
            out.append(np.ascontiguousarray(w.transpose(0, 2, 3, 1)))
        return out


def collect(scenario: Scenario, *, teacher: str = "qsens", rows: int = 16, hours: int = 1000,
            seed: int = 0, grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24,
            action_mode: str = "q", net=None, progress: bool = False,
            teacher_params: dict[str, Any] | None = None) -> CloneData:
    """Run the teacher on ``rows`` weather years and keep what cloning needs (module docstring)."""
    check_action_mode(action_mode)
    lookback = history_lookback(grains, n_d)
    span = lookback + 1 + int(hours)
    if span > HOURS_PER_YEAR:
        raise ValueError(f"{lookback + 1} h of history and {hours} decision hours do not fit in "
                         "a year")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7919]))
    starts = rng.integers(0, HOURS_PER_YEAR - span + 1, int(rows))
    weathers = rng.integers(0, 2 ** 31, int(rows))
    params = dict(teacher_params if teacher_params is not None else
                  (scenario.controller.params if scenario.controller.name == teacher else {}))
    twin = build(scenario, seeds=[int(w) for w in weathers], start_hours=[int(s) for s in starts],
                 controller=teacher, controller_params=params, net=net)
    twin.setup()
    net = twin.net
    stage = cast(ControllerStage, twin.components["controller"])
    mapping = ExternalController(net, action_mode=action_mode)
    b, n, g = int(rows), net.n_bus, net.n_gen
    history = np.zeros((b, span, n, node_feature_size(net)), dtype=np.float32)
    hour_arr = np.zeros((b, int(hours), n, hour_feature_size(HOUR_QUANTILES)), dtype=np.float32)
    target = np.full((b, int(hours), 2 * g), np.nan, dtype=np.float32)
    reward = np.zeros((b, int(hours)), dtype=np.float32)
    violated = np.zeros((b, int(hours)), dtype=np.int16)
    count = [0]

    def keep(t_h: float, out: dict) -> None:
        k = count[0]
        grid = out["grid"]
        history[:, k] = node_features(
            net, vm_pu=grid["vm_pu"], va_rad=grid["va_rad"], p_load_mw=out["load"]["p_load_mw"],
            q_load_mvar=out["load"]["q_load_mvar"], branch_p_mw=grid["branch_p_mw"],
            branch_q_mvar=grid["branch_q_mvar"])
        j = k - (lookback + 1)
        if j >= 0:
            obs = stage.last_observation
            assert obs is not None                     # the stage has stepped this hour
            hour_arr[:, j] = hour_features(net, obs, HOUR_QUANTILES)
            p = np.asarray(grid["gen_p_mw"], float)
            done = Action(p_mw=p, vm_pu=np.asarray(grid["vm_pu"])[:, net.gens.bus])
            a = mapping.normalise(obs, done, q_mvar=grid["gen_q_mvar"])
            on = np.asarray(grid["gen_in_service"], bool)
            a[:, g:] = np.where(on, a[:, g:], np.nan)
            target[:, j] = a
            reward[:, j] = out["metrics"]["reward"]
            violated[:, j] = out["metrics"]["n_violated"]
        count[0] += 1

    t0 = time.perf_counter()
    bar = _bar(progress, total=span, desc=f"cloning: {teacher}'s hours", unit="h")
    observers: list[Callable] = [keep] + ([lambda t, out: bar.update(1)] if bar else [])
    try:
        twin.run(span, observers)
    finally:
        if bar is not None:
            bar.close()
    return CloneData(history=history, hour=hour_arr, target=target, reward=reward,
                     n_violated=violated, lookback=lookback,
                     offsets=window_offsets(grains, n_d), wall_s=time.perf_counter() - t0,
                     start_hours=tuple(int(x) for x in starts),
                     weather_seeds=tuple(int(x) for x in weathers))


def fit(policy, data: CloneData, *, epochs: int = 10, batch_size: int = 128, lr: float = 1e-3,
        val_rows: int = 2, seed: int = 0, progress: bool = False,
        log: Callable[..., None] = print) -> list[dict[str, float]]:
    """Fit ``policy`` (encoder and actor, in place) to the teacher's normalised actions.

    Returns one row per epoch: ``epoch``, ``train_mse`` (the epoch's mean), ``val_mse``
    (on the held-out rows' hours; NaN without), ``wall_s``.
    """
    import torch

    n_rows, n_hours = data.shape
    fit_rows = np.arange(n_rows - int(val_rows))
    val = np.arange(n_rows - int(val_rows), n_rows)
    params = list(policy.encoder.parameters()) + list(policy.actor.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    gen = np.random.default_rng(np.random.SeedSequence([int(seed), 104729]))
    pairs = np.stack(np.meshgrid(fit_rows, np.arange(n_hours), indexing="ij"), -1).reshape(-1, 2)
    reads_hour = getattr(policy, "hour", None) is not None

    def loss_of(rows: np.ndarray, t: np.ndarray) -> torch.Tensor:
        wins = [torch.from_numpy(w) for w in data.windows(rows, t)]
        z = torch.from_numpy(data.hour[rows, t]) if reads_hour else None
        a = policy(*wins, hour=z)
        y = torch.from_numpy(data.target[rows, t])
        mask = torch.isfinite(y)
        err = torch.where(mask, a - torch.nan_to_num(y), torch.zeros_like(a))
        return (err ** 2).sum() / mask.sum().clamp(min=1)

    out: list[dict[str, float]] = []
    bar = _bar(progress, total=int(epochs), desc="cloning: fit", unit="epoch")
    t0 = time.perf_counter()
    try:
        for epoch in range(int(epochs)):
            policy.train()
            order = gen.permutation(len(pairs))
            losses = []
            for i in range(0, len(order), int(batch_size)):
                chunk = pairs[order[i:i + int(batch_size)]]
                loss = loss_of(chunk[:, 0], chunk[:, 1])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
            policy.eval()
            val_mse = math.nan
            if val.size:
                with torch.no_grad():
                    vp = np.stack(np.meshgrid(val, np.arange(n_hours), indexing="ij"),
                                  -1).reshape(-1, 2)
                    parts = [float(loss_of(vp[i:i + 512, 0], vp[i:i + 512, 1]))
                             for i in range(0, len(vp), 512)]
                    val_mse = float(np.mean(parts))
            row = {"epoch": epoch + 1, "train_mse": float(np.mean(losses)), "val_mse": val_mse,
                   "wall_s": time.perf_counter() - t0}
            out.append(row)
            if bar is not None:
                bar.set_postfix(train=f"{row['train_mse']:.4f}", val=f"{val_mse:.4f}")
                bar.update(1)
            else:
                log(f"clone epoch {epoch + 1}: train mse {row['train_mse']:.5f}, "
                    f"held-out mse {val_mse:.5f}")
    finally:
        if bar is not None:
            bar.close()
    policy.eval()
    return out


def _bar(enabled: bool, **kw):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(leave=False, dynamic_ncols=True, **kw)


CLONE_LOG = "clone_log.csv"
CLONE_PLOT = "clone_loss.png"


def clone_policy(scenario: Scenario, out, options: CloneOptions, *, seed: int = 0,
                 encoder: dict[str, Any] | None = None, ddpg: dict[str, Any] | None = None,
                 command: str = "", progress: bool = True,
                 log: Callable[..., None] = print) -> dict[str, Any]:
    """The cloning stage of ``python -m twin.train``: collect, fit, write ``policy.safetensors``.

    Writes into ``out``: the policy (with the stage's record in its metadata),
    ``clone_log.csv`` (train and held-out error per epoch) and ``clone_loss.png``.
    Returns a summary (wall times, errors, the teacher's hours).
    """
    from pathlib import Path

    from twin.controllers.ddpg.agent import DDPGAgent
    from twin.controllers.ddpg.astgcn import EncoderConfig
    from twin.controllers.ddpg.buffer import feature_mask
    from twin.controllers.ddpg.config import DDPGConfig, default_reward_scale
    from twin.controllers.ddpg.hourstate import HourNormaliser
    from twin.controllers.ddpg.networks import Normaliser
    from twin.controllers.ddpg.policyfile import save_checkpoint

    options.check()
    from twin.control import resolve_controller

    try:
        resolve_controller(options.teacher)
    except ValueError as exc:
        raise ValueError(f"--clone: {exc}") from None
    out = Path(out)
    args = dict(ddpg or {})
    args.setdefault("reward_scale", 1.0)
    cfg = DDPGConfig(**args)
    data = collect(scenario, teacher=options.teacher, rows=options.rows, hours=options.hours,
                   seed=seed, action_mode=cfg.action_mode, progress=progress)
    log(f"cloning {options.teacher}: {options.rows} x {options.hours} h collected in "
        f"{data.wall_s:.0f} s; the teacher's reward {data.reward.mean():.3f} per hour, "
        f"{100 * (data.n_violated > 0).mean():.2f} % of its hours violated")
    net = build(scenario, seeds=[0], controller="nominal").net
    if "reward_scale" not in (ddpg or {}):
        cfg = DDPGConfig(**{**args, "reward_scale": default_reward_scale(net, scenario.reward)})
    keep = feature_mask(net)
    seen = data.history[:, data.lookback:]
    norm = Normaliser.from_history(seen.reshape(-1, *seen.shape[2:]), keep)
    hour = (HourNormaliser.from_data(data.hour.reshape(-1, *data.hour.shape[2:]))
            if options.hour_features else None)
    enc = EncoderConfig(n_nodes=net.n_bus, n_features=data.history.shape[-1], **(encoder or {}))
    agent = DDPGAgent(net, enc, norm, config=cfg, seed=seed, hour=hour)
    t0 = time.perf_counter()
    rows = fit(agent.policy, data, epochs=options.epochs, batch_size=options.batch_size,
               lr=options.lr, val_rows=options.val_rows, seed=seed, progress=progress, log=log)
    fit_s = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    record = {"teacher": options.teacher, "rows": options.rows, "hours": options.hours,
              "epochs": options.epochs, "batch_size": options.batch_size, "lr": options.lr,
              "val_rows": options.val_rows, "hour_features": options.hour_features,
              "collect_s": round(data.wall_s, 1), "fit_s": round(fit_s, 1),
              "train_mse": rows[-1]["train_mse"], "val_mse": rows[-1]["val_mse"],
              "teacher_reward_per_h": float(data.reward.mean()),
              "teacher_violated_hours_percent": float(100 * (data.n_violated > 0).mean())}
    path = save_checkpoint(out / "policy.safetensors", agent,
                           {"scenario": scenario.name or str(scenario.source), "seed": seed,
                            "command": command, "stages": ["clone"], "clone": record})
    _write_rows(out / CLONE_LOG, rows)
    _loss_plot(rows, out / CLONE_PLOT, f"{scenario.name or ''}: cloning {options.teacher}")
    return {**record, "policy": str(path), "out": str(out)}


def _write_rows(path, rows: list[dict[str, float]]) -> None:
    import csv
    import os

    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def _loss_plot(rows: list[dict[str, float]], path, title: str) -> None:
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ep = [r["epoch"] for r in rows]
    ax.plot(ep, [r["train_mse"] for r in rows], marker="o", label="training hours")
    ax.plot(ep, [r["val_mse"] for r in rows], marker="s", label="held-out weather years")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of the normalised action")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
