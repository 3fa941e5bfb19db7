"""``python -m twin.train SCENARIO``: train the DDPG controller (paper Algorithm algo:ddpg) on a scenario.

Trains on ``TwinEnv(scenario)`` (episodes of ``--episode-hours`` hours, 128 by
default, from random start hours with the weekly history in front) and writes
into ``--out`` (default ``results/<scenario name>/train``):

- ``policy.safetensors``: the policy that ships (actor, encoder, normaliser
  and the metadata that checks it fits; :func:`controllers.ddpg.policyfile.load_checkpoint`),
  for the ``ddpg`` controller's ``checkpoint`` parameter;
- ``best_policy.safetensors``: the policy as it was at the evaluation with
  the highest reward so far (every ``--eval-every`` episodes the policy acts
  without exploration noise on ``--eval-episodes`` fixed episodes, drawn from
  the seed and stepped together through the twin's vector environment), as
  Stable-Baselines3's evaluation callback keeps its best model;
- ``state/``: the whole training state (weights, target networks, optimiser
  states, generators, counters, the replay buffer), for ``--resume``;
- ``train_log.csv``: one row per episode: episode, reward (sum over the
  episode), alpha_vol (percent, Eq. SCORE's voltage fluctuation rate over the
  episode), steps, wall time, mean critic and actor loss of its updates, and
  the evaluation's reward, alpha_vol and learning reward (means over the
  evaluation episodes; empty between);
- ``train_reward.png``: the average episode reward over windows of 100
  episodes (paper Fig. att_train_res), min(100, n) while fewer have run, and
  the evaluations' rewards and alpha_vol beside ``nominal``'s.

``--vol-shaping W`` has the agent learn from Eq. reward_func less W per
percent of the hour's alpha_vol (:func:`learning_reward` says why); every
logged reward stays Eq. reward_func, and "best" means the highest learning
reward of an evaluation (with W = 0, the highest reward).

Both checkpoints are written every ``--checkpoint-every`` episodes and at
the end, each atomically (temporary name, then ``os.replace``). ``--resume``
continues from ``state/`` and gives, on the same machine and thread count,
the weights an uninterrupted run would (episode e's start hour and weather
come from the seed and e alone). ``--episodes`` is the total to reach.

Updates start once the buffer holds a warm-up of at least one batch, then
``--updates-per-step`` per environment step. Exit status: 0 done, 2 invalid
scenario, options or checkpoint.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from twin.checkpoint import load_state, save_state
from twin.clone import CloneOptions, clone_policy
from twin.errors import TwinError
from twin.scenario import Scenario, ScenarioError, load_scenario

LOG_COLUMNS = ("episode", "reward", "alpha_vol", "steps", "wall_s", "critic_loss", "actor_loss",
               "eval_reward", "eval_alpha_vol", "eval_learning")
POLICY_FILE = "policy.safetensors"
BEST_FILE = "best_policy.safetensors"
STATE_DIR = "state"
LOG_FILE = "train_log.csv"
PLOT_FILE = "train_reward.png"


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
    """:class:`controllers.ddpg.astgcn.EncoderConfig` fields other than N and F'."""
    ddpg: dict[str, Any] = field(default_factory=dict)
    """:class:`controllers.ddpg.config.DDPGConfig` fields; ``reward_scale`` defaults to
    :func:`controllers.ddpg.config.default_reward_scale` of the scenario."""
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


def learning_reward(reward, j_vol, n_load: int, vol_shaping: float):
    """The reward the agent learns from: Eq. reward_func less ``vol_shaping`` per percent of the
    hour's alpha_vol, ``100 J_vol / N_L`` (Eq. SCORE's voltage fluctuation rate of one hour).

    Why a shaping term at all: Eq. reward_func's voltage term,
    w_vol sqrt(sum_n exp(-(1 - |V_n|)^2)), is flat where the twin's grids operate. Load
    voltages within about 1e-3 p.u. of 1.0 move it by about 1e-9 per hour, against rewards of
    20-100 per hour and penalties of 10, so a learner is paid nothing for holding voltages
    tight, and ``nominal``'s all-1.0 setpoints are hard to beat on alpha_vol (measured:
    docs/ddpg.md, "Voltage shaping"). The term is J_vol, the quantity alpha_vol averages and Eq. optimization_obj minimises, in the units alpha_vol is reported
    in. Hours whose power flow did not converge (J_vol NaN) are not shaped: they end the
    episode with the reward's own penalty. The environment's reward, the SCORE and every
    logged reward stay Eq. reward_func.
    """
    if not vol_shaping:
        return reward
    alpha = 100.0 * np.nan_to_num(np.asarray(j_vol, dtype=float), nan=0.0) / n_load
    return reward - vol_shaping * alpha


HINGE_LOADING = 0.97
"""The branch-loading hinge starts at this share of the rating."""
HINGE_VM_PU = 0.045
"""The voltage hinge starts at this deviation from 1 p.u. (the band is +-0.05)."""


def hinge_reward(reward: float, info: Mapping[str, float], weight: float) -> float:
    """The reward with the step penalties of the load-voltage and branch-rating classes replaced
    by dense hinges, for learning only: ``weight`` x (max(0, L_max / 100 - 0.97) / 0.03 +
    max(0, dV_max - 0.045) / 0.005), L_max the largest branch loading in percent and dV_max
    the largest load-bus deviation from 1 p.u. of the hour.

    Why: a -10 step says only that a limit was crossed, the same for 0.1 % over as for 20 %,
    and nothing before it is crossed; a hinge that starts inside the limit gives the critic a
    slope towards the margin. Every logged reward and SCORE stay Eq. reward_func.
    """
    if not weight or not np.isfinite(info.get("branch_loading_max_percent", np.nan)):
        return reward
    n = float(info.get("n_violated", 0.0))
    per_class = float(info.get("penalty", 0.0)) / n if n else 0.0      # -10 each (Eq. reward_func)
    steps = per_class * (float(info.get("load_voltage", 0.0)) + float(info.get("branch_rating", 0.0)))
    over_l = max(0.0, info["branch_loading_max_percent"] / 100.0 - HINGE_LOADING) / (1 - HINGE_LOADING)
    over_v = max(0.0, info["vm_dev_max_pu"] - HINGE_VM_PU) / (0.05 - HINGE_VM_PU)
    return reward - steps - weight * (over_l + over_v)


def episode_seed(seed: int, episode: int) -> int:
    """The environment seed of episode ``episode`` (0-based): from the training seed and e alone."""
    return int(np.random.SeedSequence([int(seed), int(episode), 0x7EA1]).generate_state(1)[0])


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


def default_out(scenario: Scenario) -> Path:
    return Path("results") / (scenario.name or Path(scenario.source).stem or "scenario") / "train"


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


def train(scenario: Scenario | str | os.PathLike, *, out: str | os.PathLike | None = None,
          options: TrainOptions | None = None, resume: bool = False, progress: bool = True,
          command: str | None = None, log=print) -> dict:
    """Train (or continue training) the DDPG agent on ``scenario``; returns a summary.

    See the module docstring for the files. ``command`` goes into the
    checkpoint's metadata (the CLI passes its command line).
    """
    from controllers.ddpg.agent import DDPGAgent
    from controllers.ddpg.astgcn import EncoderConfig
    from controllers.ddpg.buffer import feature_mask
    from controllers.ddpg.config import DDPGConfig, default_reward_scale
    from controllers.ddpg.hourstate import HourNormaliser
    from controllers.ddpg.networks import Normaliser
    from controllers.ddpg.policyfile import CheckpointError, load_checkpoint, save_checkpoint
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
            if eval_env is not None and (e + 1) % opts.eval_every == 0:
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


def _bar(enabled: bool, **kw):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(file=sys.stderr, dynamic_ncols=True, mininterval=0.5, **kw)


def _replace_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_log(path: Path, rows: list[Mapping[str, Any]]) -> None:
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


def reward_plot(rows: list[Mapping[str, Any]], path: str | os.PathLike, *, title: str = "",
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
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=120)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# -- command line ----------------------------------------------------------------------------
def _key_values(text: str) -> dict[str, Any]:
    """``k=v,k=v`` with JSON values (numbers, true/false, [lists]); bare words stay strings."""
    out: dict[str, Any] = {}
    if not text:
        return out
    depth, start, parts = 0, 0, []
    for i, ch in enumerate(text):                      # split on commas outside brackets
        depth += ch in "[("
        depth -= ch in "])"
        if ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    for part in filter(None, (p.strip() for p in parts)):
        key, sep, value = part.partition("=")
        if not sep:
            raise ValueError(f"{part!r} is not KEY=VALUE")
        try:
            out[key.strip()] = json.loads(value.replace("(", "[").replace(")", "]"))
        except json.JSONDecodeError:
            out[key.strip()] = value.strip()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m twin.train", description=__doc__.splitlines()[0])
    parser.add_argument("scenario", help="scenario YAML (e.g. scenarios/year_33.yaml)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="total DDPG episodes (default 1000; 0 with --clone)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    parser.add_argument("--out", help="output folder (default results/<scenario>/train)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/state")
    parser.add_argument("--checkpoint-every", type=int, default=10, metavar="K",
                        help="episodes between checkpoints (default 10)")
    parser.add_argument("--updates-per-step", type=int, default=1, metavar="U",
                        help="DDPG updates per environment step (default 1)")
    parser.add_argument("--episode-hours", type=int, default=128, help="hours per episode (128)")
    parser.add_argument("--eval-every", type=int, default=5, metavar="K",
                        help="evaluate the noise-free policy every K episodes, keep the best "
                             "(default 5; 0: never)")
    parser.add_argument("--eval-episodes", type=int, default=4, metavar="N",
                        help="fixed evaluation episodes (default 4)")
    parser.add_argument("--vol-shaping", type=float, default=0.0, metavar="W",
                        help="learn from the reward less W per percent of the hour's alpha_vol "
                             "(default 0: Eq. reward_func alone; see learning_reward)")
    parser.add_argument("--hinge", type=float, default=0.0, metavar="W",
                        help="learn from dense hinges on branch loading and voltage-band excess "
                             "in place of their -10 steps (default 0: the steps; see hinge_reward)")
    parser.add_argument("--batch-size", type=int, default=None, help="DDPG batch (default 256)")
    parser.add_argument("--encoder-batch", type=int, default=None, metavar="M",
                        help="rows of a batch encoded afresh, the rest from the embedding cache "
                             "(default 16; 0: every row, Algorithm 1 as written)")
    parser.add_argument("--encoder-every", type=int, default=None, metavar="E",
                        help="train the encoder every E critic updates (default 1)")
    parser.add_argument("--encoder", default="", metavar="K=V,...",
                        help="EncoderConfig fields, e.g. n_blocks=1,cheb_filters=4")
    parser.add_argument("--ddpg", default="", metavar="K=V,...",
                        help="further DDPGConfig fields, e.g. buffer_capacity=50000")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: on a shared 2-core machine a second "
                             "thread mostly waits for a core)")
    stage = parser.add_argument_group(
        "behaviour cloning (the first stage; twin.clone)",
        "--clone TEACHER fits the actor and encoder to TEACHER's hours on the batched twin and "
        "writes OUT/policy.safetensors, clone_log.csv and clone_loss.png")
    stage.add_argument("--clone", metavar="TEACHER", default=None,
                       help="the controller to clone (e.g. qsens); with --episodes > 0 the "
                            "cloned policy goes to OUT/clone/ and DDPG fine-tunes it")
    stage.add_argument("--init", metavar="POLICY", default=None,
                       help="start DDPG from this policy file (e.g. a cloned one), its actor "
                            "anchored to it (anchor=policy)")
    stage.add_argument("--clone-rows", type=int, default=CloneOptions.rows, metavar="R",
                       help=f"weather years collected side by side (default {CloneOptions.rows})")
    stage.add_argument("--clone-hours", type=int, default=CloneOptions.hours, metavar="H",
                       help=f"decision hours per year (default {CloneOptions.hours})")
    stage.add_argument("--clone-epochs", type=int, default=CloneOptions.epochs, metavar="E",
                       help=f"epochs of the fit (default {CloneOptions.epochs})")
    stage.add_argument("--clone-batch", type=int, default=CloneOptions.batch_size, metavar="B",
                       help=f"minibatch (default {CloneOptions.batch_size})")
    stage.add_argument("--clone-lr", type=float, default=CloneOptions.lr,
                       help=f"Adam's step (default {CloneOptions.lr})")
    stage.add_argument("--clone-val-rows", type=int, default=CloneOptions.val_rows, metavar="V",
                       help=f"years held out of the fit (default {CloneOptions.val_rows})")
    stage.add_argument("--no-hour-features", action="store_true",
                       help="the policy does not read Z_t, the hour it acts for (ablation)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    if args.episodes is None:
        args.episodes = 0 if args.clone else 1000
    if args.clone and args.init:
        print("error: --clone and --init both say where training starts; give one",
              file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(max(1, args.threads))
    try:
        ddpg = _key_values(args.ddpg)
        for key, value in (("batch_size", args.batch_size), ("encoder_batch", args.encoder_batch),
                           ("encoder_every", args.encoder_every)):
            if value is not None:
                ddpg[key] = None if key == "encoder_batch" and value == 0 else value
        opts = TrainOptions(episodes=args.episodes, seed=args.seed,
                            episode_hours=args.episode_hours,
                            updates_per_step=args.updates_per_step,
                            checkpoint_every=args.checkpoint_every,
                            eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                            vol_shaping=args.vol_shaping, init=args.init or "",
                            hinge=args.hinge,
                            encoder=_key_values(args.encoder), ddpg=ddpg)
        scenario = load_scenario(args.scenario)
        command = " ".join(["python -m twin.train", *(argv if argv is not None else sys.argv[1:])])
        if args.clone:
            copts = CloneOptions(teacher=args.clone, rows=args.clone_rows,
                                 hours=args.clone_hours, epochs=args.clone_epochs,
                                 batch_size=args.clone_batch, lr=args.clone_lr,
                                 val_rows=args.clone_val_rows,
                                 hour_features=not args.no_hour_features)
            out = Path(args.out) if args.out else default_out(scenario)
            done = clone_policy(scenario, out / "clone" if args.episodes else out, copts,
                                seed=args.seed, encoder=_key_values(args.encoder), ddpg=ddpg,
                                command=command, progress=not args.quiet,
                                log=(lambda *a, **k: None) if args.quiet else print)
            if not args.quiet:
                print(f"cloned {copts.teacher} in {done['collect_s'] + done['fit_s']:.0f} s "
                      f"(collect {done['collect_s']:.0f} s, fit {done['fit_s']:.0f} s): "
                      f"mse {done['train_mse']:.5f} on its hours, {done['val_mse']:.5f} held "
                      f"out; policy in {done['policy']}")
            if not args.episodes:
                return 0
            opts.init = done["policy"]
        summary = train(scenario, out=args.out, options=opts, resume=args.resume,
                        progress=not args.quiet, command=command,
                        log=(lambda *a, **k: None) if args.quiet else print)
    except (ScenarioError, TwinError, ValueError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"{summary['episodes']} episodes, {summary['n_updates']} updates in "
              f"{summary['wall_s']:.0f} s, "
              f"mean reward of the last {min(100, summary['episodes'])}: "
              f"{summary['mean_reward_last']:.2f}; policy in {summary['policy']}")
        if summary["best_policy"]:
            print(f"best evaluation: reward {summary['best_eval_reward']:.2f}, alpha_vol "
                  f"{summary['best_eval_alpha_vol']:.4f} % (nominal "
                  f"{summary['nominal_eval_reward']:.2f}, "
                  f"{summary['nominal_eval_alpha_vol']:.4f} %): {summary['best_policy']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
