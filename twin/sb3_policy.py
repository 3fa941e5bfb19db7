"""The DDPG controller's encoders inside Stable-Baselines3: PPO, SAC and A2C on the same state.

:class:`EncoderExtractor` is an SB3 features extractor over the windows observation of
:class:`twin.env.TwinEnv` (``recent``, ``daily``, ``weekly``): it normalises the windows as
the DDPG agent does (:class:`~twin.controllers.ddpg.networks.Normaliser`, fixed from the
first warm-up), and returns the DDPG state of Eq. state without the current hour, [X_t, y_t],
X_t the kept node entries and y_t the encoder variant's output
(:func:`twin.controllers.ddpg.encoders.build_encoder`). So every algorithm of the DRL study
reads the same state through the same encoder; only the learning rule differs.
:func:`sb3_model` builds PPO, SAC or A2C with it; :class:`EpisodeLog` scales the reward as
DDPG's ``reward_scale`` does and logs each episode as ``train_log.csv`` rows do.
:func:`sb3_actor` exposes an SB3 policy's noise-free action as the DDPG policy's call
(windows in, action out, ``encoder`` and ``actor`` parameters), so that
:func:`twin.clone.fit` behaviour-clones it on a teacher's hours as it clones the DDPG actor.

Why SB3 rather than implementations of our own: its PPO, SAC and A2C are maintained and
tested against published results, and the encoder plugs in as a features extractor without
touching them; what it costs (a second encoder for SAC's critics, no historical embeddings):
docs/drl_study.md. This module imports Stable-Baselines3; nothing else of twin does except
:mod:`twin.sb3` and :mod:`twin.study.drl`.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from twin.envobs import GRAINS

__all__ = ["EncoderExtractor", "EpisodeLog", "ActorMean", "sb3_actor", "sb3_model", "ALGORITHMS"]

ALGORITHMS = ("ppo", "sac", "a2c")
"""The SB3 algorithms of the DRL study."""


class EncoderExtractor(BaseFeaturesExtractor):
    """[X_t (K), y_t (out_dim)] of the windows observation, as the DDPG actor reads them.

    ``kind``: the encoder variant; ``encoder``: :class:`EncoderConfig` fields (plain data,
    as :meth:`EncoderConfig.to_dict`); ``cheb``: the Chebyshev polynomials of the network;
    ``mean``, ``scale``: the normaliser's (N, F') arrays; ``keep``: the kept entries (N, F').
    """

    flat_keep: torch.Tensor         # a buffer (register_buffer), named for a type checker

    def __init__(self, observation_space: spaces.Dict, *, kind: str, encoder: dict[str, Any],
                 cheb: np.ndarray, mean: np.ndarray, scale: np.ndarray,
                 keep: np.ndarray) -> None:
        from twin.controllers.ddpg.astgcn import EncoderConfig
        from twin.controllers.ddpg.encoders import build_encoder
        from twin.controllers.ddpg.networks import Normaliser

        config = EncoderConfig.from_dict(encoder)
        keep = np.asarray(keep, bool)
        super().__init__(observation_space, int(keep.sum()) + config.out_dim)
        self.kind = kind
        self.encoder = build_encoder(kind, config, cheb)
        self.normaliser = Normaliser(mean, scale)
        self.register_buffer("flat_keep", torch.as_tensor(np.flatnonzero(keep.ravel())))

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        wins = [self.normaliser.windows(observations[name].float()) for name in GRAINS]
        x = wins[0][..., -1].reshape(wins[0].shape[0], -1)[:, self.flat_keep]
        return torch.cat([x, self.encoder(*wins)], dim=-1)


class EpisodeLog(VecEnvWrapper):
    """Rewards times ``scale`` for the learner; each finished episode of Eq. reward_func's
    unscaled reward as a row (``episode``, ``reward``, ``alpha_vol`` in percent, ``steps``,
    ``wall_s``, ``cpu_s``: the process's CPU time, :func:`time.process_time`) in :attr:`rows`."""

    def __init__(self, venv: VecEnv, scale: float, n_load: int) -> None:
        super().__init__(venv)
        self.scale, self.n_load = float(scale), int(n_load)
        self.rows: list[dict[str, Any]] = []
        self._reset_sums()

    def _reset_sums(self) -> None:
        n = self.num_envs
        self._reward, self._steps = np.zeros(n), np.zeros(n, dtype=int)
        self._j_vol: list[list[float]] = [[] for _ in range(n)]
        self._t0 = np.full(n, time.perf_counter())
        self._cpu0 = np.full(n, time.process_time())

    def reset(self):
        self._reset_sums()
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self._reward += rewards
        self._steps += 1
        now, cpu = time.perf_counter(), time.process_time()
        for i, info in enumerate(infos):
            self._j_vol[i].append(float(info.get("j_vol", math.nan)))
            if dones[i]:
                jv = np.asarray(self._j_vol[i])
                alpha = (float(np.nanmean(jv) / self.n_load * 100.0) if np.isfinite(jv).any()
                         else math.nan)
                self.rows.append({"episode": len(self.rows) + 1, "reward": float(self._reward[i]),
                                  "alpha_vol": alpha, "steps": int(self._steps[i]),
                                  "wall_s": now - float(self._t0[i]),
                                  "cpu_s": cpu - float(self._cpu0[i])})
                self._reward[i], self._steps[i], self._j_vol[i] = 0.0, 0, []
                self._t0[i], self._cpu0[i] = now, cpu
        return obs, (rewards * self.scale).astype(np.float32), dones, infos


class ActorMean(torch.nn.Module):
    """An SB3 policy's noise-free action as a function of the raw windows, in the shape of
    :class:`twin.controllers.ddpg.networks.Policy`'s call: ``encoder`` (its features
    extractor) and ``actor`` (the layers after it) hold the parameters a behaviour-cloning fit
    moves; nothing else of the model (PPO's and A2C's value head and log std, SAC's critics)
    is touched. PPO and A2C: the Gaussian's mean (SB3 clips it to [-1, 1] when it acts); SAC:
    tanh of the mean, its deterministic action."""

    hour = None                      # reads no Z_t: EncoderExtractor's state is [X_t, y_t]

    def __init__(self, extractor: torch.nn.Module, layers: torch.nn.Module,
                 head: torch.nn.Module, squash: bool) -> None:
        super().__init__()
        self.encoder = extractor
        self.actor = torch.nn.ModuleList([layers, head])
        self.squash = squash

    def forward(self, recent: torch.Tensor, daily: torch.Tensor, weekly: torch.Tensor,
                hour: torch.Tensor | None = None) -> torch.Tensor:
        features = self.encoder(dict(zip(GRAINS, (recent, daily, weekly))))
        mean = self.actor[1](self.actor[0](features))
        return torch.tanh(mean) if self.squash else mean


def sb3_actor(model) -> ActorMean:
    """:class:`ActorMean` of a model of :func:`sb3_model` (its modules, shared, not copied)."""
    from stable_baselines3 import SAC

    policy = model.policy
    if isinstance(model, SAC):
        a = policy.actor
        return ActorMean(a.features_extractor, a.latent_pi, a.mu, squash=True)
    return ActorMean(policy.pi_features_extractor, policy.mlp_extractor.policy_net,
                     policy.action_net, squash=False)


def sb3_model(algorithm: str, venv: VecEnv, extractor: dict[str, Any], *, seed: int,
              hidden: tuple[int, ...], episode_hours: int, batch_size: int = 256,
              buffer_size: int = 10_000):
    """PPO, SAC or A2C (SB3's defaults otherwise) on ``venv`` with :class:`EncoderExtractor`
    (``extractor``: its keyword arguments), the actor and critic of DDPG's ``hidden`` layers.

    Where the algorithm has them, the budgets follow DDPG's: SAC's batch and warm-up are
    DDPG's 256, one gradient step per environment step; PPO collects one episode per rollout.
    SAC's buffer holds whole window observations (about 140 kB a transition on 33 buses, twice
    over), so ``buffer_size`` is small; the study sets it to the run's steps.
    """
    from stable_baselines3 import A2C, PPO, SAC

    kwargs: dict[str, Any] = {"features_extractor_class": EncoderExtractor,
                              "features_extractor_kwargs": extractor}
    if algorithm == "sac":
        kwargs["net_arch"] = list(hidden)
        return SAC("MultiInputPolicy", venv, seed=seed, policy_kwargs=kwargs,
                   batch_size=batch_size, learning_starts=batch_size,
                   buffer_size=max(batch_size, int(buffer_size)), learning_rate=3e-4, verbose=0)
    kwargs["net_arch"] = {"pi": list(hidden), "vf": list(hidden)}
    if algorithm == "ppo":
        n_steps = episode_hours * venv.num_envs
        return PPO("MultiInputPolicy", venv, seed=seed, policy_kwargs=kwargs,
                   n_steps=episode_hours, batch_size=math.gcd(64, n_steps),
                   learning_rate=3e-4, verbose=0)
    if algorithm == "a2c":
        return A2C("MultiInputPolicy", venv, seed=seed, policy_kwargs=kwargs, verbose=0)
    raise ValueError(f"algorithm {algorithm!r} is not one of {', '.join(ALGORITHMS)}")
