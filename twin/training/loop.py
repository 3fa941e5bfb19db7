"""The training loop of the DDPG controller (paper Algorithm algo:ddpg): episodes from seeded
start hours, evaluations, checkpoints and resuming (``python -m twin.train`` is its command
line; the files it writes: docs/training.md)."""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from twin.checkpoint import load_state, save_state
from twin.scenario import Scenario, load_scenario
from twin.training.evaluation import _alpha_vol, _n_load, evaluate_policy, nominal_reference
from twin.training.outputs import (BEST_FILE, LOG_FILE, PLOT_FILE, POLICY_FILE, STATE_DIR, _bar,
                                   _write_log, default_out, reward_plot)
from twin.training.rewards import hinge_reward, learning_reward


@dataclass
class TrainOptions:
    """What defines a training run (a resumed run must be given the same)."""

    episodes: int = 1000
    seed: int = 0
    episode_hours: int = 128
    updates_per_step: int = 1
    checkpoint_every: int = 10
    eval_every: int = 5
    """Evaluate the policy (no exploration noise) every that many episodes; 0: never."""
    eval_episodes: int = 4
    """Fixed evaluation episodes (drawn from the seed), stepped together through the twin."""
    encoder: dict[str, Any] = field(default_factory=dict)
    """:class:`twin.controllers.ddpg.astgcn.EncoderConfig` fields other than N and F'."""
    ddpg: dict[str, Any] = field(default_factory=dict)
    """:class:`twin.controllers.ddpg.config.DDPGConfig` fields; ``reward_scale`` defaults to
    :func:`twin.controllers.ddpg.config.default_reward_scale` of the scenario."""
    vol_shaping: float = 0.0
    """Reward units per percent of the hour's alpha_vol (100 J_vol / N_L) taken off the reward
    the agent learns from (:func:`learning_reward`); 0: Eq. reward_func alone."""
    hinge: float = 0.0
    """With a weight > 0 the agent learns, in place of the -10 steps of the load-voltage and
    branch-rating penalties, dense hinges that start inside the limits (:func:`hinge_reward`);
    0: Eq. reward_func's steps."""
    init: str = ""
    """A policy file to start from (the cloning stage's): its encoder, actor, normalisation,
    current-hour features and action mode; "" starts from scratch."""


RUN_DEFAULTS = {"vol_shaping": 0.0, "init": "", "hinge": 0.0}
"""Run settings added after training states were first saved: a state without one ran with this."""


def episode_seed(seed: int, episode: int) -> int:
    """The environment seed of episode ``episode`` (0-based): from the training seed and e alone."""
    return int(np.random.SeedSequence([int(seed), int(episode), 0x7EA1]).generate_state(1)[0])


UNUSED_SECTIONS = ("description", "controller", "comparison", "evaluation", "outputs")
"""Scenario keys training does not read; a resumed run may differ in them."""


def _trained_on(scenario_dict: Mapping[str, Any]) -> dict:
    return {k: v for k, v in scenario_dict.items() if k not in UNUSED_SECTIONS}


def _run_config(scenario: Scenario, opts: TrainOptions, enc_cfg, ddpg_cfg) -> dict:
    return json.loads(json.dumps({
        "scenario": _trained_on(scenario.replace(source="").to_dict()), "seed": opts.seed,
        "episode_hours": opts.episode_hours, "updates_per_step": opts.updates_per_step,
        "eval_every": opts.eval_every, "eval_episodes": opts.eval_episodes,
        "vol_shaping": opts.vol_shaping, "init": opts.init, "hinge": opts.hinge,
        "encoder": enc_cfg.to_dict(), "ddpg": ddpg_cfg.to_dict()}))


def train(scenario: Scenario | str | os.PathLike, *, out: str | os.PathLike | None = None,  # noqa: C901 (stages, resume and outputs; to split by stage)
          options: TrainOptions | None = None, resume: bool = False, progress: bool = True,
          command: str | None = None, log=print) -> dict:
    """Train (or continue training) the DDPG agent on ``scenario``; returns a summary.

    The files: docs/training.md. ``command`` goes into the
    checkpoint's metadata (the CLI passes its command line).
    """
    from twin.controllers.ddpg.agent import DDPGAgent
    from twin.controllers.ddpg.astgcn import EncoderConfig
    from twin.controllers.ddpg.buffer import feature_mask
    from twin.controllers.ddpg.config import DDPGConfig, default_reward_scale
    from twin.controllers.ddpg.hourstate import HourNormaliser
    from twin.controllers.ddpg.networks import Normaliser
    from twin.controllers.ddpg.policyfile import CheckpointError, load_checkpoint, save_checkpoint
    from twin.env import TwinEnv, TwinVectorEnv

    opts = options or TrainOptions()
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    if (opts.episodes < 1 or opts.checkpoint_every < 1 or opts.updates_per_step < 0
            or opts.eval_every < 0 or opts.eval_episodes < 1):
        raise ValueError("episodes, checkpoint_every and eval_episodes must be >= 1, "
                         "updates_per_step and eval_every >= 0")
    if not (math.isfinite(opts.vol_shaping) and opts.vol_shaping >= 0):
        raise ValueError(f"vol_shaping must be a number >= 0, got {opts.vol_shaping}")
    out = Path(out) if out is not None else default_out(scenario)
    state_dir = out / STATE_DIR
    start = None
    if opts.init:
        start = load_checkpoint(opts.init)
        trained = start.meta.get("action_mode", start.meta.get("ddpg", {}).get("action_mode", "v"))
        asked = opts.ddpg.get("action_mode", trained)
        if asked != trained:
            raise CheckpointError(opts.init, f"the policy was trained with action_mode "
                                             f"{trained!r}, not {asked!r}")
        opts = TrainOptions(**{**opts.__dict__, "ddpg": {
            "hidden": tuple(start.meta.get("hidden", ())), "anchor": "policy", **opts.ddpg,
            "action_mode": trained}})
    mode = str(opts.ddpg.get("action_mode", DDPGConfig.action_mode))
    env = TwinEnv(scenario, episode_hours=opts.episode_hours, action_mode=mode)
    if start is not None:
        load_checkpoint(opts.init, net=env.net)            # names the file and the mismatch
    eval_env = reference = None
    if opts.eval_every:
        eval_env = TwinVectorEnv(scenario, opts.eval_episodes, episode_hours=opts.episode_hours,
                                 action_mode=mode)
        reference = nominal_reference(eval_env, opts.seed, opts.vol_shaping)
        log(f"evaluation every {opts.eval_every} episodes on {opts.eval_episodes} fixed "
            f"episodes; nominal scores {reference['reward']:.1f} on them "
            f"(alpha_vol {reference['alpha_vol']:.4f} %)")
    net = env.net
    enc_cfg = EncoderConfig(n_nodes=net.n_bus, n_features=env.n_features, grains=env.grains,
                            **opts.encoder)
    if start is not None:
        if opts.encoder and start.encoder.config.to_dict() != enc_cfg.to_dict():
            raise CheckpointError(opts.init, "--encoder differs from the policy's encoder")
        enc_cfg = start.encoder.config

    def hour_of(policy):
        return None if policy is None or policy.hour is None else HourNormaliser.empty(
            policy.hour.size, n_bus=policy.hour.n_bus, n_quantiles=policy.hour.n_quantiles)
    ddpg_args = dict(opts.ddpg)
    ddpg_args.setdefault("reward_scale", default_reward_scale(net, scenario.reward))
    ddpg_cfg = DDPGConfig(**ddpg_args)
    run_cfg = _run_config(scenario, opts, enc_cfg, ddpg_cfg)
    rows: list[dict[str, Any]] = []
    first_obs = None
    if resume:
        try:
            saved = load_state(state_dir)
        except FileNotFoundError:
            raise CheckpointError(state_dir, "no training state to resume from") from None
        diff = []
        for k, mine in run_cfg.items():
            theirs = _plain(saved["run"].get(k, RUN_DEFAULTS.get(k)))
            if k == "scenario" and isinstance(theirs, dict):
                theirs = _trained_on(theirs)
            if k == "ddpg" and isinstance(theirs, dict):
                # fields added since the state was saved ran with their defaults
                theirs = {**_plain(DDPGConfig.added_since_v1()), **theirs}
            if theirs != mine and isinstance(mine, dict) and isinstance(theirs, dict):
                diff += [f"{k}.{j} ({theirs.get(j)!r} saved, {mine.get(j)!r} now)"
                         for j in sorted(set(mine) | set(theirs)) if theirs.get(j) != mine.get(j)]
            elif theirs != mine:
                diff.append(f"{k} ({theirs!r} saved, {mine!r} now)")
        if diff:
            raise CheckpointError(state_dir, f"the saved run differs in {', '.join(diff)}; "
                                             "resume with the options it was started with")
        n, f = net.n_bus, env.n_features
        agent = DDPGAgent(net, enc_cfg, Normaliser(np.zeros((n, f)), np.ones((n, f))),
                          config=ddpg_cfg, seed=opts.seed, grains=env.grains, n_d=24,
                          hour=hour_of(start))
        agent.load_state_dict(saved["agent"])
        rows = [dict(r) for r in saved["log"]]
        done = int(saved["episodes_done"])
        log(f"resuming {scenario.name or scenario.source} after episode {done} of {opts.episodes}")
        out.mkdir(parents=True, exist_ok=True)
        _write_log(out / LOG_FILE, rows)            # rows after the checkpoint are replayed
    else:
        done = 0
        t_reset = time.perf_counter()
        first_obs = env.reset(seed=episode_seed(opts.seed, 0))[0]
        t_reset = time.perf_counter() - t_reset
        normaliser = Normaliser.from_history(env.history, feature_mask(net))
        agent = DDPGAgent(net, enc_cfg, normaliser, config=ddpg_cfg, seed=opts.seed,
                          grains=env.grains, n_d=24, hour=hour_of(start))
        if start is not None:
            agent.start_from(start)
        elif ddpg_cfg.action_prior == "nominal":
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)     # a unit never free to move
                prior = np.nanmean(env.nominal_actions, axis=0)
            agent.set_action_prior(np.nan_to_num(prior, nan=0.0))
    out.mkdir(parents=True, exist_ok=True)
    meta = {"scenario": scenario.name or str(scenario.source), "seed": opts.seed,
            "command": command or "", "episode_hours": opts.episode_hours}

    def judged(row) -> float:              # what "best" means: the reward the agent learns from
        return row.get("eval_learning", row.get("eval_reward", math.nan))

    evals = [judged(r) for r in rows if np.isfinite(judged(r))]
    best = max(evals) if evals else -math.inf
    n_load = _n_load(net)

    def checkpoint(n_done: int) -> None:
        save_checkpoint(out / POLICY_FILE, agent, {**meta, "episodes": n_done})
        save_state(state_dir, {"run": run_cfg, "agent": agent.state_dict(), "log": rows,
                               "episodes_done": n_done})

    outer = _bar(progress, total=opts.episodes, initial=done, desc="training", unit="episode")
    t_all = time.perf_counter()
    try:
        for e in range(done, opts.episodes):
            row = _episode(env, agent, e, opts, first_obs if e == 0 else None, progress, n_load)
            if e == 0 and first_obs is not None:
                row["wall_s"] += t_reset                   # its reset ran before the agent existed
            first_obs = None
            row.update(eval_reward=math.nan, eval_alpha_vol=math.nan, eval_learning=math.nan)
            if eval_env is not None and reference is not None and (e + 1) % opts.eval_every == 0:
                ev = evaluate_policy(agent, eval_env, opts.seed, opts.vol_shaping)
                row.update(eval_reward=ev["reward"], eval_alpha_vol=ev["alpha_vol"],
                           eval_learning=ev["learning"])
                if ev["learning"] > best:
                    best = ev["learning"]
                    save_checkpoint(out / BEST_FILE, agent,
                                    {**meta, "episodes": e + 1, "eval_reward": ev["reward"],
                                     "eval_alpha_vol": ev["alpha_vol"],
                                     "eval_learning": ev["learning"],
                                     "eval_episodes": opts.eval_episodes,
                                     "eval_nominal_reward": reference["reward"],
                                     "eval_nominal_alpha_vol": reference["alpha_vol"]})
            rows.append(row)
            _write_log(out / LOG_FILE, rows)
            if outer is not None:
                outer.set_postfix(reward=f"{row['reward']:.1f}", steps=row["steps"],
                                  best_eval=f"{best:.1f}")
                outer.update(1)
            if (e + 1) % opts.checkpoint_every == 0 or e + 1 == opts.episodes:
                checkpoint(e + 1)
                reward_plot(rows, out / PLOT_FILE, title=scenario.name or "",
                            reference=None if reference is None else reference["reward"],
                            reference_alpha_vol=None if reference is None
                            else reference["alpha_vol"])
    finally:
        if outer is not None:
            outer.close()
    rewards = [r["reward"] for r in rows]
    w = min(100, len(rewards))
    best_row = next((r for r in rows if np.isfinite(judged(r)) and judged(r) == best), {})
    return {"episodes": len(rows), "out": str(out), "policy": str(out / POLICY_FILE),
            "best_policy": str(out / BEST_FILE) if np.isfinite(best) else None,
            "best_eval_reward": best_row.get("eval_reward", math.nan),
            "best_eval_alpha_vol": best_row.get("eval_alpha_vol", math.nan),
            "nominal_eval_reward": None if reference is None else reference["reward"],
            "nominal_eval_alpha_vol": None if reference is None else reference["alpha_vol"],
            "wall_s": time.perf_counter() - t_all, "n_updates": agent.n_updates,
            "last_reward": rewards[-1] if rewards else math.nan,
            "mean_reward_last": float(np.mean(rewards[-w:])) if rewards else math.nan,
            "buffer_transitions": len(agent.buffer), "buffer_bytes": agent.buffer.nbytes}


def _episode(env, agent, e: int, opts: TrainOptions, obs, progress: bool,
             n_load: int) -> dict[str, Any]:
    """One episode of Algorithm algo:ddpg: act with noise, store, update; a log row."""
    t0 = time.perf_counter()
    if obs is None:
        obs = env.reset(seed=episode_seed(opts.seed, e))[0]
    agent.begin_episode(env.history, env.episode_hours, obs.get("hour"))
    bar = _bar(progress, total=env.episode_hours, desc=f"episode {e + 1}", unit="h", leave=False)
    total, steps, j_vol = 0.0, 0, []
    losses: dict[str, list[float]] = {"critic_loss": [], "actor_loss": []}
    try:
        while True:
            a = agent.act(obs, explore=True, record=True)
            obs, r, terminated, truncated, info = env.step(a)
            learn = hinge_reward(learning_reward(r, info["j_vol"], n_load, opts.vol_shaping),
                                 info, opts.hinge)
            agent.record(a, learn, terminated, obs)
            total += r
            j_vol.append(info["j_vol"])
            steps += 1
            for _ in range(opts.updates_per_step):
                if agent.ready:
                    for k, v in agent.update().items():
                        losses[k].append(v)
            if bar is not None:
                bar.set_postfix(reward=f"{total:.1f}")
                bar.update(1)
            if terminated or truncated:
                break
    finally:
        if bar is not None:
            bar.close()
    return {"episode": e + 1, "reward": total, "alpha_vol": _alpha_vol(j_vol, n_load),
            "steps": steps,
            "wall_s": time.perf_counter() - t0,
            **{k: float(np.nanmean(v)) if np.isfinite(v).any() else math.nan
               for k, v in losses.items()}}


def _plain(x):
    return json.loads(json.dumps(x))
