"""Evaluating a policy during training: the deterministic policy (no exploration noise) on
fixed episodes drawn from the training seed, stepped together through the twin's vector
environment, and what ``nominal`` scores on the same episodes."""

from __future__ import annotations

import math

import numpy as np

from twin.training.rewards import learning_reward


def eval_seed(seed: int) -> int:
    """The vector environment seed of the evaluation episodes: from the training seed alone."""
    return int(np.random.SeedSequence([int(seed), 0xE7A1]).generate_state(1)[0] >> 1)


def _n_load(net) -> int:
    from twin.components.reward import HourlyMetrics
    return HourlyMetrics("metrics", net).n_load


def _alpha_vol(j_vol, n_load: int) -> float:
    """alpha_vol in percent of hourly J_vol, over the hours it is defined (NaN if none is)."""
    jv = np.asarray(j_vol, dtype=float)
    if not np.isfinite(jv).any():
        return math.nan
    return float(np.nanmean(jv) / n_load * 100.0)


def _evaluation(rewards, j_vols, n_load: int, vol_shaping: float) -> dict[str, float]:
    """``reward`` (mean episode sum of Eq. reward_func), ``alpha_vol`` (percent, over the
    converged hours) and ``learning`` (mean episode sum of :func:`learning_reward`) of (T, B)
    hourly rewards and J_vol, NaN after an episode's end."""
    r, jv = np.asarray(rewards, dtype=float), np.asarray(j_vols, dtype=float)
    played = ~np.isnan(r)
    learn = np.where(played, learning_reward(np.nan_to_num(r), jv, n_load, vol_shaping), 0.0)
    return {"reward": float(np.nansum(r, axis=0).mean()), "alpha_vol": _alpha_vol(jv, n_load),
            "learning": float(learn.sum(axis=0).mean())}


def evaluate_policy(agent, vec, seed: int, vol_shaping: float = 0.0) -> dict[str, float]:
    """``agent``'s deterministic policy on ``vec``'s episodes from :func:`eval_seed` of the
    training ``seed`` (each sub-environment one episode): :func:`_evaluation`'s mean episode
    reward, alpha_vol and learning reward (hours after an episode's end count 0)."""
    obs, _ = vec.reset(seed=eval_seed(seed))
    rewards, j_vols = [], []
    live = np.ones(vec.num_envs, dtype=bool)
    for _ in range(vec.episode_hours):
        obs, r, term, trunc, info = vec.step(agent.act(obs))
        rewards.append(np.where(live, r, np.nan))
        j_vols.append(np.where(live, info["j_vol"], np.nan))
        live &= ~(term | trunc)
        if not live.any():
            break
    return _evaluation(rewards, j_vols, _n_load(vec.net), vol_shaping)


def nominal_reference(vec, seed: int, vol_shaping: float = 0.0) -> dict[str, float]:
    """What ``nominal`` scores on the evaluation episodes of :func:`evaluate_policy` (the same
    start hours, weather and warm-up), for comparison; the same keys."""
    from twin.build import build

    _, info = vec.reset(seed=eval_seed(seed))
    warmup = vec.single.lookback + 1
    tw = build(vec.single.scenario, seeds=[int(w) for w in info["weather_seed"]],
               start_hours=[int(h) - warmup for h in info["start_hour"]], controller="nominal",
               net=vec.net)
    tw.setup()
    rewards, j_vols, live = [], [], np.ones(vec.num_envs, dtype=bool)

    def keep(t, out):
        rewards.append(np.where(live, out["metrics"]["reward"], np.nan))
        j_vols.append(np.where(live, out["metrics"]["j_vol"], np.nan))
        if len(rewards) > warmup:
            live[:] &= out["grid"]["converged"]

    tw.run(warmup + vec.episode_hours, [keep])
    return _evaluation(rewards[warmup:], j_vols[warmup:], _n_load(vec.net), vol_shaping)
