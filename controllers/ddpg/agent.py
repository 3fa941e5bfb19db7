"""DDPG with the MG-ASTGCN encoder (paper Sec. III-B, Algorithm algo:ddpg), and the ``ddpg`` controller.

State, Eq. state: s_t = [x_{t,1}, ..., x_{t,N}, y_t], the node states X_t of
the hour (Eq. node_feature_vec, flattened; the constant zero padding of
Eq. graph_feature_vec left out, K entries) and the encoder's output y_t
(Eq. output_ASTGCN) of the recent/daily/weekly windows; for a policy with an
:class:`~controllers.ddpg.hourstate.HourNormaliser` also Z_t, the hour the
action is for (:func:`twin.features.hour_features`), after X_t. Action: each
unit's [p, q] (``action_mode`` "q", the default) or the paper's [p, v]
(Eq. action, "v") in [-1, 1] (tanh), mapped onto the hour's bounds exactly as
:class:`twin.env.ExternalController` does. Reward, Eq. reward_func, from the
twin, times ``reward_scale``. Training runs in stages (``python -m
twin.train``): behaviour cloning of a teacher (:mod:`twin.clone`), then DDPG
from the cloned policy (``--init``), its actor anchored to it
(``anchor = "policy"``).

Networks and parameters (Table tab:parameters and the brief): actor
pi_theta(s) and critic Q_phi(s, a) each with three hidden layers of 400
(ReLU), Adam with eta_theta = eta_phi = 3e-4, gamma = 0.99, soft updates
theta' <- rho theta + (1 - rho) theta' with rho = 0.01 for every target
network, batches of 256, exploration a_t = clip(pi(s_t) + N(0, 0.1), -1, 1).
The critic minimises Eq. critic_net_update, (Q_phi(s_t, a_t) - q_t)^2 with
q_t = r_t + gamma Q_phi'(s_{t+1}, pi_theta'(s_{t+1})) (no bootstrap after a
power flow that did not converge: the episode terminated there); the actor
ascends Q_phi(s, pi_theta(s)) (Eq. policy_gradient, the deterministic policy
gradient the critic of Eq. critic_net provides).

How the encoder learns (the paper leaves it open): through the critic's
loss only. The critic gets [X_t, y_t, a_t] and its TD error is back-propagated
into the encoder; the actor reads y_t detached. Why: the TD regression against
slowly moving targets is a dense, stable signal for a representation, while
the actor's objective (maximise Q) would let the actor move y towards where
the critic over-estimates, a known source of divergence (SAC-AE, Yarats et
al. 2021, detach the actor's encoder input for this reason). The target
critic reads y'_{t+1} from a target encoder, soft-updated with the same rho.
``encoder_every`` > 1 trains the encoder only every that many critic updates
(CPU time; the encoder is most of it).

Historical embeddings (``encoder_batch``, CPU time): encoding all 256 states
and next states through the MG-ASTGCN at every update costs seconds per
update on ieee118 on two CPU cores. With ``encoder_batch = m`` only m of the
batch's rows are encoded afresh (with gradient, so the encoder learns from
them); the other rows use the y_t and y'_{t+1} last computed for their hours,
which the replay buffer caches (computed when the hour was played, refreshed
whenever the hour is encoded afresh in a batch), as GNNAutoScale (Fey et al.
2021) does with historical node embeddings. The critic and actor MLPs still
learn from the whole batch. The default, 16 rows, keeps a 128-hour
episode on ieee118 near 30 s; ``encoder_batch = None`` encodes every row,
Algorithm algo:ddpg as written. The price is staleness: a cached y was
computed by an older encoder (at a full buffer of 1e5 transitions an hour
is re-encoded about every 6000 updates), so the critic learns on a mixture
of encoder versions, and only the fresh rows teach the encoder.

What plain Algorithm algo:ddpg does on these grids, and what twin adds
(``DDPGConfig()`` is the recipe below; ``DDPGConfig.paper()`` is the plain
algorithm; every deviation is a field). Measured on ieee33, seed 0, 128-hour
episodes, against ``nominal`` on the same episodes (about 2800-2950 per
episode; 22 per hour, 98 % of hours with a unit outside its q limits):

- Plain DDPG fell from 990 to 40 per episode in 150 episodes, the critic's
  values growing while the episodes ended earlier and earlier in voltage
  collapse. Its first actions (mid-range: half of every renewable curtailed)
  score half of what ``nominal`` does.
- *Where the actor starts* (``action_prior = "nominal"``): the last layer's bias
  is set so that the first action is ``nominal``'s mean normalised action
  over the first warm-up (renewables at their available power, v = 1.0, the
  thermal units at their mean output). The first episodes then score 2710-2790.
- *Voltage exploration* (``noise_std_v = 0.01``, not 0.1): one unit's q depends
  on the voltage setpoints of its neighbours within about 1e-3 p.u., and the
  v window [0.95, 1.05] maps 0.1 of action onto 0.005 p.u. With N(0, 0.1) on
  the v entries every exploratory hour broke a q limit and 97 % a branch
  rating (12.3 per hour against 21 with none), so the buffer held no example
  of a feasible hour to learn from. The p entries keep N(0, 0.1).
- *TD3's three fixes* (Fujimoto et al. 2018: ``twin_critic``, ``target_noise``
  0.2 clipped at 0.5, ``policy_delay`` 2): with the two changes above but one
  critic, no smoothing and no delay, episodes 3 and 4 ended in voltage
  collapse after 36 and 3 hours (472 and 42); with them no episode ended
  early, but the reward still fell to about 1600 (the drift below).
- *An anchor* (``actor_l2``, ``actor_l2_v``): the actor's loss is
  -Q(s, tanh(u)) + mean(w (u - u_0)^2), u_0 the prior's pre-tanh action, w 30
  for p and 300 for v entries. Adam moves the actor by about its learning
  rate per step whatever the size of the critic's gradient, so while the
  critic's action gradient is mostly noise (its values are still rising
  towards r / (1 - gamma)) the actor drifted: v offsets of 0.1-0.2 (0.005-0.01
  p.u.) after 20 episodes, with a branch rating broken every hour (1608 per
  episode). Weights 1, 3, 10 still drifted (after 3-20 episodes); a tenth of
  the actor's learning rate drifted too, only later. With 30 the policy
  scored above ``nominal`` on its evaluation episodes from episode 5 on;
  the v weight of 300 took alpha_vol from 0.029-0.033 % (weight 30) to 0.015 %
  (``nominal``: 0.012 %) at about the same SCORE. At 3000 (40 episodes, 20
  evaluation episodes of 100 h) alpha_vol is nominal's within 0.3 % and the
  SCORE gain shrinks to 1.9 % (300 after 120 episodes: 7.7 %), the price of
  holding every v at 1.0.
- gamma = 0.9 instead of 0.99 did not help (2056 against 2304 after 15
  episodes on 10 evaluation episodes of 100 h; ``nominal`` 2204); the
  paper's 0.99 is kept.
- *Voltage shaping* (``python -m twin.train --vol-shaping W``,
  :func:`twin.train.learning_reward`): the agent learns from Eq. reward_func
  less W per percent of the hour's alpha_vol. Eq. reward_func's voltage term
  moves by about 1e-9 per hour for the 1e-3 p.u. deviations of these grids, so
  without it nothing pays for tight voltages: with the v anchor of 300 the
  policy bought its SCORE (+7.7 % over ``nominal`` on 20 x 100 h) with
  alpha_vol 0.0167 % against 0.0118 %. Measured with W = 1000 (about 12 per
  hour at nominal's alpha_vol, against rewards of about 22) on the 4
  evaluation episodes (``nominal``: alpha_vol 0.0123 %): with the v anchor of
  300 alpha_vol rose from 0.0122 % (episode 5) to 0.0129 % (episode 45;
  W = 300: 0.0149 %); with a v anchor of 30 (p 300, v noise 0.02) to 0.0200 %
  by episode 35; with ``critic_scale_v = 10`` and ``target_noise_v = 0.02``
  to 0.0167 % by episode 20. In each the learning reward fell: the critic
  does not resolve v changes of 5e-4 p.u. among the p entries' effects, and
  the actor drifts. With the v anchor of 3000 alpha_vol stayed at
  0.0120-0.0125 % over 120 episodes, falling after episode 65, and the policy
  beats ``nominal`` on both SCORE and alpha_vol (the shipped 33-bus policy,
  ``twin/data/policies/ieee33.md``: 20 x 100 h, +0.8 % SCORE, -5.9 %
  alpha_vol), but by only about 1 % in SCORE: most of the SCORE the weaker
  anchor found came from v setpoints off 1.0. W = 3000 with the same anchor
  gave about the same (its best evaluation of 60 episodes, episode 45: +1.0 %,
  alpha_vol 0.0111 % on the same 20 x 100 h).

Input normalisation: fixed at the start of training, stored in the policy
checkpoint. Voltage magnitudes by their physics, (|V| - 1) / 0.05, the
operating band [0.95, 1.05] of Eq. cons_load_voltage onto [-1, 1]; every
other entry (angle, load p and q, branch flows in p.u. of the system base,
which differ by orders of magnitude between the substation and the leaves)
standardised per bus and feature by its mean and standard deviation over
the first episode's 505 warm-up hours under ``nominal`` (the standard
deviation floored at 5 % of the largest one of that feature, so that a
nearly constant entry is not blown up). Non-finite values (the last iterate
of a power flow that did not converge) become 0 and everything is clipped to
[-10, 10]. Fixed rather than running statistics so that the cached
embeddings and a resumed run see exactly the same inputs.

Cost (two shared CPU cores, one torch thread, default encoder, batch 256,
one update per step, ``encoder_batch`` 16): a 128-step training episode
takes about 11 s on ieee33 and 25 s on ieee118 (plus ~1-2 s for the reset's
505 warm-up hours); an update is ~75 ms and ~180 ms, of which the critic
and actor MLPs on 256 rows are ~65 ms on ieee118. With every row encoded
(``encoder_batch = None``) an update takes ~1.2 s and ~4.4 s. The ``ddpg``
controller decides in ~4.7 ms per hour on ieee118 for one scenario (the
encoder 3.7 ms of it), ~2.2 ms per scenario for ten at once.

Reproducibility: the networks' initialisation draws from torch's generator
seeded from the training seed inside a fork (the caller's generator state
is restored afterwards), exploration noise and the buffer's sampling from
numpy generators spawned from the same seed; :meth:`DDPGAgent.state_dict` holds the weights, the
optimiser states, the generators and the counters, so a resumed run is bit
for bit the uninterrupted one on the same machine and thread count.
"""

from __future__ import annotations

import copy
import json
import math
import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from controllers.ddpg.astgcn import GRAIN_NAMES, MGASTGCN, EncoderConfig, config_dict
from controllers.ddpg.buffer import Batch, ReplayBuffer, feature_mask
from controllers.ddpg.hourstate import HourNormaliser
import twin
from twin.control import Action, Controller, Observation
from twin.env import ExternalController, history_lookback, window_offsets
from twin.errors import TwinError
from twin.features import hour_features, node_feature_size, node_features
from twin.sensitivity import Limits

__all__ = ["DDPGConfig", "DDPGAgent", "Normaliser", "Policy", "CheckpointError",
           "save_checkpoint", "load_checkpoint", "DDPGController", "shipped_policies",
           "resolve_policy", "default_reward_scale",
           "chebyshev_of"]

FORMAT = "twin-ddpg-policy"
FORMAT_VERSION = 1
V_BAND_PU = 0.05
"""Half width of the voltage band of Eq. cons_load_voltage: (|V| - 1) / 0.05 in [-1, 1]."""
CLIP = 10.0
"""Normalised inputs are clipped to [-CLIP, CLIP]."""


class CheckpointError(TwinError, ValueError):
    """A policy checkpoint or training state that is missing, unreadable or does not match.

    ``file`` is the path; the message names it and the mismatch.
    """

    def __init__(self, file: str | os.PathLike, message: str) -> None:
        self.file = str(file)
        super().__init__(f"{self.file}: {message}")


# -- hyperparameters ---------------------------------------------------------------------------
@dataclass(frozen=True)
class DDPGConfig:
    """DDPG's hyperparameters (Table tab:parameters where it gives them)."""

    hidden: tuple[int, ...] = (400, 400, 400)
    """Hidden layers of the actor and of the critic."""
    lr_actor: float = 3e-4
    """eta_theta."""
    lr_critic: float = 3e-4
    """eta_phi."""
    lr_encoder: float = 3e-4
    """The encoder learns with the critic's loss, at the critic's rate by default."""
    gamma: float = 0.99
    rho: float = 0.01
    """Soft update of every target network."""
    batch_size: int = 256
    noise_std: float = 0.1
    """Exploration noise N(0, noise_std) on the tanh action (Algorithm algo:ddpg)."""
    noise_std_v: float | None = 0.01
    """The noise on the voltage entries, if other than ``noise_std`` (None: the same; see the
    module docstring for why 0.01)."""
    buffer_capacity: int = 100_000
    """Transitions the replay buffer holds."""
    warmup: int = 256
    """Transitions stored before the first update (at least one batch)."""
    encoder_every: int = 1
    """Train the encoder every that many critic updates."""
    encoder_batch: int | None = 16
    """Rows of a batch encoded afresh, the others from the embedding cache; None: every row,
    Algorithm algo:ddpg as written (about 18 times slower on ieee118; module docstring)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by it before they enter the TD targets."""
    actor_l2: float = 30.0
    """Weight of a penalty on the actor's pre-tanh output u (mean u^2) in its loss (see the
    module docstring); 0 is the plain DDPG actor loss."""
    actor_l2_v: float | None = 300.0
    """The ``actor_l2`` weight of the voltage entries, if other than ``actor_l2``."""
    twin_critic: bool = True
    """Two critics, the TD target from the smaller of their target values (Fujimoto et al.
    2018, TD3); False is DDPG."""
    target_noise: float = 0.2
    """Std of the clipped Gaussian noise on the target action (TD3's target smoothing); 0 off."""
    target_noise_clip: float = 0.5
    target_noise_v: float | None = None
    """The target noise on the voltage entries, if other than ``target_noise`` (its clip scaled
    alike: ``target_noise_clip * target_noise_v / target_noise``). 0.2 on a v entry is 0.01 p.u.,
    ten times the setpoint changes that matter (module docstring)."""
    critic_scale_v: float = 1.0
    """The critic reads the voltage entries of the action times this (the p entries as they are),
    so that the v differences that matter, about 1e-2 of the action range, are not lost among
    inputs of order 1."""
    policy_delay: int = 2
    """Actor and target updates every that many critic updates (TD3 uses 2); 1 is DDPG."""
    action_prior: str = "nominal"
    """Where the actor starts: "middle" of the bounds (a = 0), or "nominal", the mean
    normalised action of ``nominal`` over the first warm-up (:meth:`DDPGAgent.set_action_prior`;
    in q mode nominal's q entries are unknown and start mid-range)."""
    anchor: str = "prior"
    """What ``actor_l2`` pulls the actor's pre-tanh output towards: "prior", the constant
    :meth:`DDPGAgent.set_action_prior` set, or "policy", the output of the policy the agent
    started from (:meth:`DDPGAgent.start_from`, e.g. a cloned one) on the same state."""
    action_mode: str = "q"
    """What the second n_gen action entries set (:class:`twin.env.ExternalController`): "q",
    each unit's reactive output inside its capability, or "v", its voltage setpoint (the
    paper's Eq. action). The ``*_v`` options apply to these entries in either mode."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        problems = []
        for name in ("batch_size", "buffer_capacity", "encoder_every", "policy_delay"):
            if int(getattr(self, name)) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.encoder_batch is not None and int(self.encoder_batch) < 1:
            problems.append(f"encoder_batch must be >= 1 or None, got {self.encoder_batch}")
        if self.target_noise_v is not None and not self.target_noise_v >= 0:
            problems.append(f"target_noise_v must be >= 0 or None, got {self.target_noise_v}")
        if not (math.isfinite(self.critic_scale_v) and self.critic_scale_v > 0):
            problems.append(f"critic_scale_v must be > 0, got {self.critic_scale_v}")
        if self.anchor not in ("prior", "policy"):
            problems.append(f"anchor must be 'prior' or 'policy', got {self.anchor!r}")
        if self.action_mode not in ("q", "v"):
            problems.append(f"action_mode must be 'q' or 'v', got {self.action_mode!r}")
        if self.action_prior not in ("middle", "nominal"):
            problems.append(f"action_prior must be 'middle' or 'nominal', got {self.action_prior!r}")
        if not 0.0 < self.rho <= 1.0:
            problems.append(f"rho must be in (0, 1], got {self.rho}")
        if not 0.0 <= self.gamma <= 1.0:
            problems.append(f"gamma must be in [0, 1], got {self.gamma}")
        if not self.hidden or min(self.hidden) < 1:
            problems.append(f"hidden must be layer sizes >= 1, got {self.hidden}")
        if problems:
            raise ValueError("DDPGConfig: " + "; ".join(problems))

    @staticmethod
    def added_since_v1() -> dict[str, Any]:
        """Fields added after training states were first saved, with the defaults (the
        behaviour before them) a state without them ran with."""
        return {"target_noise_v": None, "critic_scale_v": 1.0, "action_mode": "v",
                "anchor": "prior"}

    @classmethod
    def paper(cls, **changes: Any) -> "DDPGConfig":
        """Algorithm algo:ddpg as the paper writes it: one critic, no target smoothing, the actor
        every update, N(0, 0.1) on every entry, no actor penalty, the actor starting mid-range."""
        plain = dict(noise_std_v=None, actor_l2=0.0, actor_l2_v=None, twin_critic=False,
                     target_noise=0.0, policy_delay=1, action_prior="middle", action_mode="v")
        return cls(**{**plain, **changes})

    @property
    def warmup_transitions(self) -> int:
        return max(int(self.warmup), int(self.batch_size))

    def to_dict(self) -> dict[str, Any]:
        return config_dict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "DDPGConfig":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"DDPGConfig.from_dict: unknown keys {unknown}")
        return cls(**dict(d))


def default_reward_scale(net, reward) -> float:
    """1 / the largest reward of an hour without penalties, Eq. reward_func.

    w_vol sqrt(N_L) + w_RER e N_R + w_gen (N_T + N_R): every exponential at its
    bound. It brings the scaled reward to at most 1 and the critic's values to
    at most 1 / (1 - gamma), a range Adam at 3e-4 reaches quickly. ``reward``
    has ``w_vol``, ``w_rer``, ``w_gen`` (:class:`twin.scenario.RewardSpec`).
    """
    kind = np.asarray(net.gens.kind)
    n_r = int(np.isin(kind, ("wind", "pv")).sum())
    top = (reward.w_vol * math.sqrt(net.n_bus - 1) + reward.w_rer * math.e * n_r
           + reward.w_gen * kind.size)
    return 1.0 / top if top > 0 else 1.0


def chebyshev_of(net, k: int) -> np.ndarray:
    """The encoder's graph operators: Chebyshev polynomials of ``net``'s scaled Laplacian."""
    from twin.grid.graph import chebyshev_polynomials, scaled_laplacian

    return chebyshev_polynomials(scaled_laplacian(net), k)


# -- modules -----------------------------------------------------------------------------------
class Normaliser(nn.Module):
    """Fixed affine input scaling of node features (see the module docstring).

    ``mean`` and ``scale`` are (N, F') buffers; padded entries have mean 0 and
    a positive scale, so they stay exactly 0.
    """

    def __init__(self, mean: np.ndarray | torch.Tensor, scale: np.ndarray | torch.Tensor,
                 clip: float = CLIP) -> None:
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32).clone())
        self.register_buffer("scale", torch.as_tensor(np.asarray(scale), dtype=torch.float32).clone())
        if self.mean.shape != self.scale.shape or self.mean.ndim != 2:
            raise ValueError(f"mean {tuple(self.mean.shape)} and scale {tuple(self.scale.shape)} "
                             "must both be (N, F')")
        if not bool((self.scale > 0).all()):
            raise ValueError("every scale must be positive")
        self.clip = float(clip)

    @classmethod
    def from_history(cls, history: np.ndarray, keep: np.ndarray, clip: float = CLIP) -> "Normaliser":
        """From the hours of a warm-up (H, N, F') and the stored-entry mask (N, F')."""
        h = np.nan_to_num(np.asarray(history, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        keep = np.asarray(keep, bool)
        mean = np.where(keep, h.mean(axis=0), 0.0)
        std = np.where(keep, h.std(axis=0), 0.0)
        floor = np.maximum(0.05 * std.max(axis=0, keepdims=True), 1e-6)
        scale = np.maximum(std, floor)
        mean[:, 0], scale[:, 0] = 1.0, V_BAND_PU            # |V|: the physical band
        return cls(mean, scale, clip)

    def _apply(self, x: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        z = (x - mean) / scale
        return torch.nan_to_num(z, nan=0.0, posinf=self.clip, neginf=-self.clip).clamp_(-self.clip, self.clip)

    def nodes(self, x: torch.Tensor) -> torch.Tensor:
        """(..., N, F') node feature matrices."""
        return self._apply(x, self.mean, self.scale)

    def windows(self, x: torch.Tensor) -> torch.Tensor:
        """(..., N, F', T) windows."""
        return self._apply(x, self.mean[..., None], self.scale[..., None])

    def packed(self, x: torch.Tensor, flat_keep: torch.Tensor) -> torch.Tensor:
        """(..., K) stored entries (``flat_keep`` indexes the flattened (N, F'))."""
        return self._apply(x, self.mean.reshape(-1)[flat_keep], self.scale.reshape(-1)[flat_keep])


def _mlp(n_in: int, hidden: Sequence[int], n_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(n_in, h), nn.ReLU()]
        n_in = h
    last = nn.Linear(n_in, n_out)
    # small last layer (Lillicrap et al. 2016): the first actions sit mid-range and the first
    # values near 0, instead of tanh saturating on an untrained layer
    nn.init.uniform_(last.weight, -3e-3, 3e-3)
    nn.init.uniform_(last.bias, -3e-3, 3e-3)
    layers.append(last)
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi_theta(s): [X_t (K), y_t (D)] -> tanh action in [-1, 1]^(2 n_gen)."""

    def __init__(self, n_state: int, hidden: Sequence[int], n_action: int) -> None:
        super().__init__()
        self.net = _mlp(n_state, hidden, n_action)
        self.register_buffer("prior", torch.zeros(n_action))
        """Pre-tanh action the ``actor_l2`` penalty pulls towards (0: the middle of the bounds)."""

    def preactivation(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The last layer's output u, a = tanh(u)."""
        return self.net(torch.cat([x, y], dim=-1))

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.preactivation(x, y))


class Critic(nn.Module):
    """Q_phi(s, a): [X_t (K), y_t (D), a * action_scale] -> one value (Eq. critic_net).

    ``action_scale`` (n_action,), 1 by default, stretches entries whose useful range is
    narrow (``DDPGConfig.critic_scale_v``); not a parameter, not saved.
    """

    def __init__(self, n_state: int, hidden: Sequence[int], n_action: int,
                 action_scale: torch.Tensor | None = None) -> None:
        super().__init__()
        self.net = _mlp(n_state + n_action, hidden, 1)
        scale = torch.ones(n_action) if action_scale is None else torch.as_tensor(action_scale)
        self.register_buffer("action_scale", scale.to(torch.float32), persistent=False)
        self._scaled = bool((scale != 1).any())

    def forward(self, x: torch.Tensor, y: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        if self._scaled:
            a = a * self.action_scale
        return self.net(torch.cat([x, y, a], dim=-1)).squeeze(-1)


class Policy(nn.Module):
    """What ships: normaliser, encoder and actor. ``forward(recent, daily, weekly)`` takes raw
    windows (B, N, F', T) as ``TwinEnv`` observes them and returns the tanh action (B, 2 n_gen).

    With ``hour`` (:class:`~controllers.ddpg.hourstate.HourNormaliser`) the state also holds
    Z_t, the hour the action is for (:func:`twin.features.hour_features`), passed as ``hour``
    (B, N, F_h): the actor reads [X_t, Z_t, y_t]."""

    def __init__(self, encoder: MGASTGCN, actor: Actor, normaliser: Normaliser,
                 keep: np.ndarray, hour: HourNormaliser | None = None) -> None:
        super().__init__()
        self.encoder, self.actor, self.normaliser = encoder, actor, normaliser
        self.hour = hour
        keep = np.asarray(keep, bool)
        self.register_buffer("flat_keep", torch.as_tensor(np.flatnonzero(keep.ravel())))
        self.keep = keep
        self.meta: dict[str, Any] = {}

    def state_features(self, recent: torch.Tensor, daily: torch.Tensor, weekly: torch.Tensor,
                       hour: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(the state's node part: X_t packed and normalised (B, K), with Z_t's kept entries
        after it (B, K + K_h) for a policy that reads the hour; y_t (B, D)) of raw windows."""
        wins = [self.normaliser.windows(w) for w in (recent, daily, weekly)]
        x = wins[0][..., -1].reshape(wins[0].shape[0], -1)[:, self.flat_keep]
        if self.hour is not None:
            if hour is None:
                raise ValueError("this policy reads the current hour: pass hour=Z_t (B, N, F_h)")
            x = torch.cat([x, self.hour(hour)], dim=-1)
        return x, self.encoder(*wins)

    def forward(self, recent: torch.Tensor, daily: torch.Tensor, weekly: torch.Tensor,
                hour: torch.Tensor | None = None) -> torch.Tensor:
        x, y = self.state_features(recent, daily, weekly, hour)
        return self.actor(x, y)

    def act_normalised(self, x: torch.Tensor, recent: torch.Tensor, daily: torch.Tensor,
                       weekly: torch.Tensor) -> torch.Tensor:
        """The action of windows already normalised (B, N, F', T) and X_t packed and normalised
        (B, K): :meth:`forward` without its normalisation step."""
        return self.actor(x, self.encoder(recent, daily, weekly))


class _NormalisedPolicy(nn.Module):
    """``Policy.act_normalised`` as a module's forward, for tracing."""

    def __init__(self, policy: Policy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, x, recent, daily, weekly):
        return self.policy.act_normalised(x, recent, daily, weekly)


def _as_windows(obs: Mapping[str, Any]) -> list[torch.Tensor]:
    """An observation dict (one (N, F', T) or a batch (B, N, F', T) per grain) as batched tensors."""
    out = []
    for name in GRAIN_NAMES:
        w = torch.as_tensor(np.asarray(obs[name], dtype=np.float32))
        out.append(w.unsqueeze(0) if w.ndim == 3 else w)
    return out


@torch.no_grad()
def _soft_update(target: nn.Module, online: nn.Module, rho: float) -> None:
    """theta' <- rho theta + (1 - rho) theta' (Algorithm algo:ddpg), parameters only."""
    for p_t, p in zip(target.parameters(), online.parameters(), strict=True):
        p_t.mul_(1.0 - rho).add_(p, alpha=rho)


# -- the agent ---------------------------------------------------------------------------------
class DDPGAgent:
    """DDPG over the twin's environment (see the module docstring).

    Parameters
    ----------
    net : twin.grid.Network
        The network (N, n_gen, the feature padding, the graph of the encoder).
    encoder_config : EncoderConfig
        The MG-ASTGCN's architecture; N and F' must be the network's.
    normaliser : Normaliser
        Input scaling (:meth:`Normaliser.from_history` of the first warm-up).
    config : DDPGConfig
    seed : int
        Training seed: initialisation, exploration noise and sampling derive from it.
    grains, n_d : the windows' lengths and hours per day, as the environment's.
    """

    def __init__(self, net, encoder_config: EncoderConfig, normaliser: Normaliser, *,
                 config: DDPGConfig = DDPGConfig(), seed: int = 0,
                 grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24,
                 hour: HourNormaliser | None = None) -> None:
        f = node_feature_size(net)
        if (encoder_config.n_nodes, encoder_config.n_features) != (net.n_bus, f):
            raise ValueError(f"encoder config is for {encoder_config.n_nodes} buses x "
                             f"{encoder_config.n_features} features; network {net.name} has "
                             f"{net.n_bus} x {f}")
        if tuple(encoder_config.grains) != tuple(grains):
            raise ValueError(f"encoder grains {encoder_config.grains} differ from the "
                             f"environment's {tuple(grains)}")
        self.net, self.config, self.encoder_config = net, config, encoder_config
        self.seed = int(seed)
        self.grains, self.n_d = tuple(int(g) for g in grains), int(n_d)
        self.keep = feature_mask(net)
        self.action_dim = 2 * net.n_gen
        ss = np.random.SeedSequence(self.seed)
        init_ss, noise_ss, buffer_ss = ss.spawn(3)
        self.noise_rng = np.random.default_rng(noise_ss)
        n_x, n_y = int(self.keep.sum()) + (hour.size if hour is not None else 0), encoder_config.out_dim
        with torch.random.fork_rng(devices=[]):
            # the global generator is forked: initialising an agent draws nothing from it
            torch.manual_seed(int(init_ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))
            encoder = MGASTGCN(encoder_config, chebyshev_of(net, encoder_config.k))
            actor = Actor(n_x + n_y, config.hidden, self.action_dim)
            g = self.action_dim // 2
            scale = torch.cat([torch.ones(g), torch.full((g,), float(config.critic_scale_v))])
            self.critic = Critic(n_x + n_y, config.hidden, self.action_dim, scale)
            self.critic2 = (Critic(n_x + n_y, config.hidden, self.action_dim, scale)
                            if config.twin_critic else None)
        self.policy = Policy(encoder, actor, normaliser, self.keep, hour)
        self.encoder_target = copy.deepcopy(encoder)
        self.actor_target = copy.deepcopy(actor)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic2_target = copy.deepcopy(self.critic2)
        for m in (self.encoder_target, self.actor_target, self.critic_target, self.critic2_target):
            if m is not None:
                m.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=config.lr_actor)
        critic_params = list(self.critic.parameters())
        if self.critic2 is not None:
            critic_params += list(self.critic2.parameters())
        self.critic_opt = torch.optim.Adam(critic_params, lr=config.lr_critic)
        self.encoder_opt = torch.optim.Adam(encoder.parameters(), lr=config.lr_encoder)
        cache = n_y if config.encoder_batch is not None else 0
        self.buffer = ReplayBuffer(config.buffer_capacity, self.keep, self.action_dim,
                                   grains=self.grains, n_d=self.n_d, embed_dim=cache,
                                   seed=buffer_ss, hour_dim=hour.size if hour is not None else 0)
        self.anchor_actor: Actor | None = None
        """The actor the agent started from (``anchor = "policy"``), frozen."""
        self.n_updates = 0
        self.n_steps = 0

    # -- shortcuts ------------------------------------------------------------------------------
    @property
    def encoder(self) -> MGASTGCN:
        return self.policy.encoder

    @property
    def actor(self) -> Actor:
        return self.policy.actor

    @property
    def normaliser(self) -> Normaliser:
        return self.policy.normaliser

    @property
    def noise_scale(self) -> np.ndarray:
        """Exploration noise std per action entry: p entries, then v entries."""
        g = self.action_dim // 2
        cfg = self.config
        v = cfg.noise_std if cfg.noise_std_v is None else cfg.noise_std_v
        return np.concatenate([np.full(g, cfg.noise_std), np.full(g, v)])

    @property
    def anchor_weight(self) -> torch.Tensor:
        """``actor_l2`` per action entry: p entries, then v entries."""
        g = self.action_dim // 2
        cfg = self.config
        v = cfg.actor_l2 if cfg.actor_l2_v is None else cfg.actor_l2_v
        return torch.cat([torch.full((g,), float(cfg.actor_l2)), torch.full((g,), float(v))])

    @property
    def cached(self) -> bool:
        """Historical embeddings on (``encoder_batch`` set)."""
        return self.config.encoder_batch is not None

    # -- acting ---------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: Mapping[str, Any], *, explore: bool = False, record: bool = False) -> np.ndarray:
        """The action of an observation (one, or a batch): pi(s_t), plus N(0, sigma) clipped to
        [-1, 1] with ``explore``. ``record``: s_t is the buffer's current hour (training), whose
        y_t goes into the embedding cache."""
        wins = _as_windows(obs)
        x, y = self.policy.state_features(*wins, hour=self._hour_tensor(obs))
        a = self.actor(x, y).numpy().astype(np.float64)
        if record and self.cached:
            self.buffer.store_current(y[0].numpy(), None)
        if explore:
            a = np.clip(a + self.noise_rng.normal(0.0, 1.0, a.shape) * self.noise_scale, -1.0, 1.0)
        a = a.astype(np.float32)
        return a[0] if np.asarray(obs["recent"]).ndim == 3 else a

    def _hour_tensor(self, obs: Mapping[str, Any]) -> torch.Tensor | None:
        if self.policy.hour is None:
            return None
        z = torch.as_tensor(np.asarray(obs["hour"], dtype=np.float32))
        return z.unsqueeze(0) if z.ndim == 2 else z

    def begin_episode(self, history: np.ndarray, max_steps: int,
                      hour: np.ndarray | None = None) -> int:
        """A new episode in the buffer from the environment's stream after ``reset``; ``hour``
        is the first observation's Z_t (a policy that reads the hour)."""
        z = None if self.policy.hour is None or hour is None else self.policy.hour.pack(hour)
        return self.buffer.begin_episode(history, max_steps, z)

    @torch.no_grad()
    def record(self, action: np.ndarray, reward: float, terminated: bool,
               next_obs: Mapping[str, Any]) -> None:
        """Store the transition of the step just taken; X_{t+1} is ``next_obs``'s last recent slice."""
        next_x = np.asarray(next_obs["recent"])[..., -1]
        z = None if self.policy.hour is None else self.policy.hour.pack(next_obs["hour"])
        self.buffer.add(action, reward, terminated, next_x, z)
        self.n_steps += 1
        if self.cached:
            # y'_{t+1} is needed as soon as the transition can be drawn (the next update)
            wins = [self.normaliser.windows(w) for w in _as_windows(next_obs)]
            self.buffer.store_current(None, self.encoder_target(*wins)[0].numpy())

    @property
    def ready(self) -> bool:
        """Enough transitions for the updates to start (a warm-up of at least one batch)."""
        return len(self.buffer) >= self.config.warmup_transitions

    # -- learning -------------------------------------------------------------------------------
    def _encode(self, encoder: MGASTGCN, slot: np.ndarray, hours: np.ndarray) -> torch.Tensor:
        """y of the windows ending at ``hours``, assembled from the buffer and normalised."""
        fk = self.policy.flat_keep
        n, f = self.keep.shape
        wins = []
        for w in self.buffer.packed_windows(slot, hours):           # (B, T, K)
            z = self.normaliser.packed(torch.from_numpy(w), fk)
            full = z.new_zeros(z.shape[0], z.shape[1], n * f)
            full[:, :, fk] = z
            wins.append(full.view(z.shape[0], z.shape[1], n, f).permute(0, 2, 3, 1))
        return encoder(*wins)

    def update(self, batch: Batch | None = None) -> dict[str, float]:
        """One critic, actor and target update on a batch (drawn when not given).

        Returns the critic loss (Eq. critic_net_update) and the actor loss -Q(s, pi(s)).
        """
        cfg = self.config
        b = self.buffer.sample(cfg.batch_size) if batch is None else batch
        n = len(b)
        train_enc = self.n_updates % cfg.encoder_every == 0
        fresh = n if not self.cached else (min(int(cfg.encoder_batch), n) if train_enc else 0)
        fk = self.policy.flat_keep
        x = self.normaliser.packed(torch.from_numpy(self.buffer.node_states(b.slot, b.t)), fk)
        xn = self.normaliser.packed(torch.from_numpy(self.buffer.node_states(b.slot, b.next)), fk)
        if self.policy.hour is not None:                   # the state's current-hour part
            hz = self.policy.hour.packed
            x = torch.cat([x, hz(torch.from_numpy(self.buffer.hour_states(b.slot, b.t)))], -1)
            xn = torch.cat([xn, hz(torch.from_numpy(self.buffer.hour_states(b.slot, b.next)))], -1)
        a = torch.from_numpy(b.action)
        r = torch.from_numpy(b.reward) * cfg.reward_scale
        done = torch.from_numpy(b.done)
        sl, ts, tn = b.slot, b.t, b.next

        # y_t: fresh rows through the encoder (with gradient on encoder steps), the rest cached
        parts, parts_next = [], []
        if fresh:
            with torch.set_grad_enabled(train_enc):
                y_fresh = self._encode(self.encoder, sl[:fresh], ts[:fresh])
            with torch.no_grad():
                yn_fresh = self._encode(self.encoder_target, sl[:fresh], tn[:fresh])
            parts.append(y_fresh)
            parts_next.append(yn_fresh)
        if fresh < n:
            parts.append(torch.from_numpy(self.buffer.embeddings(sl[fresh:], ts[fresh:], target=False)))
            parts_next.append(torch.from_numpy(self.buffer.embeddings(sl[fresh:], tn[fresh:], target=True)))
        y, yn = torch.cat(parts), torch.cat(parts_next)
        if fresh < n and bool(torch.isnan(y[fresh:]).any() or torch.isnan(yn[fresh:]).any()):
            raise RuntimeError("a transition without cached embeddings: fill the buffer through "
                               "act(record=True) and record()")

        with torch.no_grad():                                            # q_t of Eq. critic_net_update
            a_next = self.actor_target(xn, yn)
            if cfg.target_noise > 0 and cfg.target_noise_v is None:
                eps = torch.from_numpy(self.noise_rng.normal(0.0, cfg.target_noise, tuple(a_next.shape))
                                       .astype(np.float32))
                eps = eps.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
                a_next = (a_next + eps).clamp(-1.0, 1.0)
            elif cfg.target_noise > 0 or cfg.target_noise_v:
                # p and v entries each with their own std, each clipped at the same multiple of it
                ratio = cfg.target_noise_clip / cfg.target_noise if cfg.target_noise > 0 else 2.5
                std = torch.from_numpy(np.repeat([cfg.target_noise, cfg.target_noise_v],
                                                 self.action_dim // 2).astype(np.float32))
                z = torch.from_numpy(self.noise_rng.normal(0.0, 1.0, tuple(a_next.shape))
                                     .astype(np.float32))
                eps = torch.maximum(torch.minimum(z * std, ratio * std), -ratio * std)
                a_next = (a_next + eps).clamp(-1.0, 1.0)
            q_next = self.critic_target(xn, yn, a_next)
            if self.critic2 is not None:
                q_next = torch.minimum(q_next, self.critic2_target(xn, yn, a_next))
            q_t = r + cfg.gamma * torch.where(done, torch.zeros_like(q_next), q_next)
        critic_loss = torch.mean((self.critic(x, y, a) - q_t) ** 2)
        if self.critic2 is not None:
            critic_loss = critic_loss + torch.mean((self.critic2(x, y, a) - q_t) ** 2)
        self.critic_opt.zero_grad(set_to_none=True)
        self.encoder_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        if train_enc and fresh:
            self.encoder_opt.step()

        y_d = y.detach()                                                 # the actor reads y detached
        actor_loss = torch.tensor(math.nan)
        if self.n_updates % cfg.policy_delay == 0:
            u = self.actor.preactivation(x, y_d)
            actor_loss = -self.critic(x, y_d, torch.tanh(u)).mean()
            if cfg.actor_l2 or cfg.actor_l2_v:
                if cfg.anchor == "policy" and self.anchor_actor is not None:
                    with torch.no_grad():
                        centre = self.anchor_actor.preactivation(x, y_d)
                else:
                    centre = self.actor.prior
                actor_loss = actor_loss + torch.mean(self.anchor_weight * (u - centre) ** 2)
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()

            _soft_update(self.critic_target, self.critic, cfg.rho)
            if self.critic2 is not None:
                _soft_update(self.critic2_target, self.critic2, cfg.rho)
            _soft_update(self.actor_target, self.actor, cfg.rho)
            _soft_update(self.encoder_target, self.encoder, cfg.rho)
        if self.cached and fresh:
            self.buffer.store_embeddings(sl[:fresh], ts[:fresh], y_d[:fresh].numpy(), target=False)
            self.buffer.store_embeddings(sl[:fresh], tn[:fresh], yn[:fresh].numpy(), target=True)
        self.n_updates += 1
        return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item()}

    # -- state ----------------------------------------------------------------------------------
    def _modules(self) -> dict[str, nn.Module]:
        mods = {"encoder": self.encoder, "actor": self.actor, "critic": self.critic,
                "normaliser": self.normaliser, "encoder_target": self.encoder_target,
                "actor_target": self.actor_target, "critic_target": self.critic_target}
        if self.critic2 is not None:
            mods.update(critic2=self.critic2, critic2_target=self.critic2_target)
        if self.policy.hour is not None:
            mods["hour"] = self.policy.hour
        if self.anchor_actor is not None:
            mods["anchor_actor"] = self.anchor_actor
        return mods

    def set_action_prior(self, action: np.ndarray, limit: float = 0.999) -> None:
        """Start the actor at ``action`` (2 n_gen entries in [-1, 1]): its last layer's bias
        becomes atanh(clip(action, -limit, limit)), in the target actor too, and ``actor_l2``
        pulls towards it instead of towards the middle of the bounds."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -limit, limit)
        if a.size != self.action_dim:
            raise ValueError(f"action prior has {a.size} entries; expected {self.action_dim}")
        u0 = torch.as_tensor(np.arctanh(a), dtype=torch.float32)
        with torch.no_grad():
            for actor in (self.actor, self.actor_target):
                actor.net[-1].bias.copy_(u0)
                actor.prior.copy_(u0)

    def start_from(self, policy: "Policy") -> None:
        """Start from a trained policy (e.g. the cloning stage's): its encoder, actor and
        normalisation, in the target networks too; with ``anchor = "policy"`` the actor is
        pulled towards that actor's output. The architectures must match."""
        with torch.no_grad():
            self.policy.load_state_dict(policy.state_dict(), strict=True)
            self.encoder_target.load_state_dict(self.encoder.state_dict())
            self.actor_target.load_state_dict(self.actor.state_dict())
        self.anchor_actor = copy.deepcopy(self.actor).requires_grad_(False)

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "critic": self.critic_opt, "encoder": self.encoder_opt}

    def state_dict(self) -> dict:
        """Everything a resumed run needs, as numpy arrays and plain data (no pickle)."""
        return {
            "config": self.config.to_dict(), "encoder_config": self.encoder_config.to_dict(),
            "network": self.net.name, "seed": self.seed,
            "modules": {k: {n: t.detach().numpy().copy() for n, t in m.state_dict().items()}
                        for k, m in self._modules().items()},
            "optimizers": {k: _optimizer_state(o) for k, o in self._optimizers().items()},
            "noise_rng": self.noise_rng.bit_generator.state,
            "n_updates": self.n_updates, "n_steps": self.n_steps,
            "buffer": self.buffer.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Inverse of :meth:`state_dict`; the agent must be built with the same configuration."""
        for key, mine in (("config", self.config.to_dict()),
                          ("encoder_config", self.encoder_config.to_dict()),
                          ("network", self.net.name), ("seed", self.seed)):
            theirs = state[key]
            if key == "config":                 # fields added since ran with their defaults
                theirs = {**DDPGConfig.added_since_v1(), **theirs}
            if _plain(theirs) != _plain(mine):
                raise ValueError(f"the saved training state has {key} {state[key]!r}, this "
                                 f"agent {mine!r}")
        if "anchor_actor" in state["modules"] and self.anchor_actor is None:
            self.anchor_actor = copy.deepcopy(self.actor).requires_grad_(False)
        for k, m in self._modules().items():
            m.load_state_dict({n: torch.from_numpy(np.array(v)) for n, v in state["modules"][k].items()})
        for k, o in self._optimizers().items():
            _load_optimizer_state(o, state["optimizers"][k])
        self.noise_rng.bit_generator.state = state["noise_rng"]
        self.n_updates, self.n_steps = int(state["n_updates"]), int(state["n_steps"])
        self.buffer.load_state_dict(state["buffer"])


def _plain(x):
    """JSON round trip: tuples and lists compare equal."""
    return json.loads(json.dumps(x))


def _optimizer_state(opt: torch.optim.Optimizer) -> dict:
    sd = opt.state_dict()
    return {"state": {str(i): {k: (v.detach().numpy().copy() if torch.is_tensor(v) else v)
                               for k, v in s.items()} for i, s in sd["state"].items()},
            "param_groups": _plain(sd["param_groups"])}


def _load_optimizer_state(opt: torch.optim.Optimizer, saved: Mapping[str, Any]) -> None:
    sd = opt.state_dict()
    groups = saved["param_groups"]
    if [len(g["params"]) for g in groups] != [len(g["params"]) for g in sd["param_groups"]]:
        raise ValueError("the saved optimiser state belongs to other parameters")
    state = {int(i): {k: (torch.from_numpy(np.array(v)) if isinstance(v, np.ndarray) else v)
                      for k, v in s.items()} for i, s in saved["state"].items()}
    for g, mine in zip(groups, sd["param_groups"]):
        for k, v in mine.items():
            if isinstance(v, tuple) and isinstance(g.get(k), list):
                g[k] = tuple(g[k])                         # betas
    opt.load_state_dict({"state": state, "param_groups": groups})


# -- policy checkpoints ------------------------------------------------------------------------
def save_checkpoint(path: str | os.PathLike, agent: DDPGAgent, meta: Mapping[str, Any] | None = None) -> Path:
    """Write the policy (actor, encoder, normaliser) as one safetensors file, atomically.

    The header's metadata holds, as JSON under ``"twin"``: the format, the
    network (name, n_bus, n_gen, F'), the encoder configuration
    (:meth:`EncoderConfig.to_dict`), the actor's layers, the normalisation,
    the DDPG hyperparameters, and ``meta`` (training seed, episodes, command
    line, scenario: whatever the trainer passes).
    """
    from safetensors.torch import save_file

    path = Path(path)
    policy = agent.policy
    tensors = {k: v.detach().contiguous().clone() for k, v in policy.state_dict().items()}
    info = {
        "format": FORMAT, "version": FORMAT_VERSION,
        "network": agent.net.name, "n_bus": int(agent.net.n_bus), "n_gen": int(agent.net.n_gen),
        "n_features": int(agent.keep.shape[1]), "n_state": int(agent.keep.sum()),
        "encoder": agent.encoder_config.to_dict(), "hidden": list(agent.config.hidden),
        "normalisation": {"kind": "fixed: (|V| - 1) / 0.05; other entries standardised by the "
                                  "first warm-up's mean and std per bus and feature",
                          "clip": policy.normaliser.clip},
        "ddpg": agent.config.to_dict(), "grains": list(agent.grains), "n_d": agent.n_d,
        "action_mode": agent.config.action_mode,
        "hour": None if policy.hour is None else policy.hour.describe(),
        **dict(meta or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata={"twin": json.dumps(info)})
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


POLICY_DIR = Path(twin.__file__).resolve().parent / "data" / "policies"
"""The policies that ship, one ``<network>.safetensors`` per system (its training record beside it)."""


def shipped_policies() -> list[str]:
    """Names of the shipped policies (their networks), e.g. ``["ieee118", "ieee33", "ieee69"]``."""
    return sorted(p.stem for p in POLICY_DIR.glob("*.safetensors"))


def resolve_policy(checkpoint: str | os.PathLike) -> Path:
    """A checkpoint path, or the name of a shipped policy (``ieee33``) as its file."""
    path = Path(checkpoint)
    if path.suffix or path.exists() or os.sep in str(checkpoint) or "/" in str(checkpoint):
        return path
    shipped = POLICY_DIR / f"{checkpoint}.safetensors"
    if not shipped.is_file():
        raise CheckpointError(path, f"neither a file nor a shipped policy (shipped: "
                                    f"{', '.join(shipped_policies()) or 'none'})")
    return shipped


def read_checkpoint_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a policy checkpoint; :class:`CheckpointError` if missing or unreadable."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = f.metadata()
    except Exception as exc:                                  # noqa: BLE001 (any unreadable file)
        raise CheckpointError(path, f"not a readable safetensors file, truncated or corrupt "
                                    f"({type(exc).__name__}: {exc})") from None
    try:
        info = json.loads((raw or {})["twin"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(path, "not a twin DDPG policy checkpoint (no 'twin' metadata)") from None
    if info.get("format") != FORMAT or info.get("version") != FORMAT_VERSION:
        raise CheckpointError(path, f"format {info.get('format')!r} version {info.get('version')!r}; "
                                    f"expected {FORMAT!r} version {FORMAT_VERSION}")
    return info


def load_checkpoint(path: str | os.PathLike, *, net=None,
                    encoder_config: EncoderConfig | Mapping[str, Any] | None = None) -> Policy:
    """The policy a :func:`save_checkpoint` file holds, checked against ``net`` and ``encoder_config``.

    Raises :class:`CheckpointError` (naming the file and the mismatch) for a
    missing, truncated or corrupt file, one of another network (name, buses,
    units, feature layout or graph) or of another encoder configuration.
    ``net`` defaults to the network the checkpoint names. The returned
    :class:`Policy` is in eval mode; ``policy.meta`` is the metadata.
    """
    from safetensors.torch import load_file

    from twin.grid import load_case

    path = Path(path)
    info = read_checkpoint_meta(path)
    if net is None:
        try:
            net = load_case(info["network"])
        except Exception as exc:                              # noqa: BLE001
            raise CheckpointError(path, f"network {info['network']!r} cannot be loaded: {exc}") from None
    f = node_feature_size(net)
    mine = (net.name, int(net.n_bus), int(net.n_gen), f)
    theirs = (info.get("network"), info.get("n_bus"), info.get("n_gen"), info.get("n_features"))
    if mine != theirs:
        raise CheckpointError(path, f"trained on network {theirs[0]!r} ({theirs[1]} buses, "
                                    f"{theirs[2]} units, F' = {theirs[3]}), not {mine[0]!r} "
                                    f"({mine[1]} buses, {mine[2]} units, F' = {mine[3]})")
    try:
        cfg = EncoderConfig.from_dict(info["encoder"])
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(path, f"bad encoder configuration in the metadata: {exc}") from None
    if encoder_config is not None:
        want = (encoder_config.to_dict() if isinstance(encoder_config, EncoderConfig)
                else EncoderConfig.from_dict(encoder_config).to_dict())
        have = cfg.to_dict()
        diff = [f"{k} {have.get(k)!r} (checkpoint) vs {want.get(k)!r} (requested)"
                for k in sorted(set(have) | set(want)) if have.get(k) != want.get(k)]
        if diff:
            raise CheckpointError(path, "another encoder configuration: " + "; ".join(diff))
    try:
        tensors = load_file(str(path))
    except Exception as exc:                                  # noqa: BLE001
        raise CheckpointError(path, f"cannot read the weights, truncated or corrupt "
                                    f"({type(exc).__name__}: {exc})") from None
    keep = feature_mask(net)
    if int(info.get("n_state", -1)) != int(keep.sum()):
        raise CheckpointError(path, f"state of {info.get('n_state')} node entries, the network "
                                    f"has {int(keep.sum())}")
    cheb = chebyshev_of(net, cfg.k)
    saved_cheb = tensors.get("encoder.cheb")
    if saved_cheb is None or tuple(saved_cheb.shape) != cheb.shape or not np.allclose(
            saved_cheb.numpy(), cheb, rtol=1e-5, atol=1e-6):
        raise CheckpointError(path, f"the encoder's graph (Chebyshev polynomials) is not that "
                                    f"of network {net.name!r}: another topology")
    hidden = [int(h) for h in info.get("hidden", [])]
    n = node_feature_size(net)
    hour_info = info.get("hour")
    try:
        hour = None if not hour_info else HourNormaliser.empty(
            int(hour_info["n_kept"]), n_bus=int(hour_info["n_bus"]),
            n_quantiles=int(hour_info["n_quantiles"]))
        encoder = MGASTGCN(cfg, cheb)
        actor = Actor(int(keep.sum()) + (hour.size if hour is not None else 0) + cfg.out_dim,
                      hidden, 2 * net.n_gen)
        norm = Normaliser(np.zeros((net.n_bus, n)), np.ones((net.n_bus, n)),
                          float(info.get("normalisation", {}).get("clip", CLIP)))
        policy = Policy(encoder, actor, norm, keep, hour)
        policy.load_state_dict(tensors, strict=True)
    except (RuntimeError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(path, f"weights do not match the configuration in the metadata: "
                                    f"{exc}") from None
    if policy.hour is not None and policy.hour.n_bus != net.n_bus:
        raise CheckpointError(path, f"its current-hour features are for {policy.hour.n_bus} "
                                    f"buses, not {net.n_bus}")
    policy.meta = info
    return policy.eval()


# -- the controller ----------------------------------------------------------------------------
SNAP = 0.2
"""Default of the ``ddpg`` parameter ``snap``: renewable units' p entries within this of -1
or 1 are set to it (measured, README "The learning controller")."""


def snap_bounds(a: np.ndarray, units: np.ndarray, snap: float) -> np.ndarray:
    """The tanh action ``a`` (B, 2 n_gen) with the p entries of ``units`` (indices) within
    ``snap`` of a bound set to that bound.

    A tanh output reaches +-1 only in the limit, so a policy that learned "all the
    available power" (what the teacher gives its renewable units nearly every hour)
    answers 0.9 or so and the unit curtails part of its power: on the shipped
    policies alpha_RER was 99.5-99.8 % against the teacher's 99.8-99.98 %. Thermal
    units' p and every q entry keep their value: their windows' bounds are ramp and
    capability limits the teacher stays inside, so a value near one is a decision,
    not a rounding of one.
    """
    if snap <= 0.0 or units.size == 0:
        return a
    p = a[:, units]
    a[:, units] = np.where(p >= 1.0 - snap, 1.0, np.where(p <= snap - 1.0, -1.0, p))
    return a


class DDPGController(Controller):
    """The ``ddpg`` controller: a trained policy (``checkpoint``, a :func:`save_checkpoint` file,
    or the name of a shipped one; by default the one shipped for the network, if any).

    Each hour it rebuilds the node features of the hour just solved, X =
    node features of this observation's voltages, angles and branch flows
    (the grid of last hour) with the last observation's load (that hour's
    load), as ``TwinEnv`` records them; keeps the last 505 hours of every
    scenario, normalised as they come in; assembles the recent, daily and
    weekly windows (before enough hours exist, the missing ones are the oldest
    X available: a run starting cold has no history); runs encoder and actor
    on all B scenarios at once (traced, with one thread for a few scenarios
    and every core for many: ``threads``, ``trace``); and maps the tanh action onto the hour's bounds with
    :class:`twin.env.ExternalController` (the environment's mapping itself).
    At the first hour there is no last observation: its own load stands in.

    A policy that reads the hour gets Z_t of this observation. The action mode is
    the policy's (``action_mode``, if given, must match it: a policy of the other mode
    is refused naming the file). Renewable units' p entries within ``snap`` of a bound are
    set to it (:func:`snap_bounds`; 0 leaves the tanh output as it is). A q policy's action goes
    through the correction step
    (``correction``, on by default for q: :func:`twin.sensitivity.correct`, a few
    iterations on LinDistFlow sensitivities and one power flow that pull it back inside
    the limits with margins, leaving an action already inside them as it is).
    """

    alias = "ddpg"

    def __init__(self, net, *, checkpoint: str | os.PathLike | None = None,
                 reserve_margin: float = 0.1, threads: int | str | None = "auto",
                 trace: bool = True, action_mode: str | None = None,
                 correction: bool | None = None, snap: float = SNAP) -> None:
        super().__init__(net)
        if not (isinstance(snap, (int, float)) and 0.0 <= snap < 1.0):
            raise ValueError(f"ddpg: snap must be a number in [0, 1), got {snap!r}")
        self.snap = float(snap)
        self._renewable = np.flatnonzero(np.isin(np.asarray(net.gens.kind), ("wind", "pv")))
        if not (threads in (None, "auto") or (isinstance(threads, int) and threads >= 1)):
            raise ValueError(f"ddpg: threads must be 'auto', None or an int >= 1, got {threads!r}")
        self.threads = threads
        self.trace = bool(trace)
        self._traced: dict[int, Any] = {}
        if checkpoint is None:
            if net.name not in shipped_policies():
                raise ValueError(
                    f"ddpg: no policy ships for network {net.name!r} (shipped: "
                    f"{', '.join(shipped_policies()) or 'none'}); give the policy file it acts "
                    "with: controller: {name: ddpg, params: {checkpoint: PATH}} (python -m "
                    "twin.train writes one, policy.safetensors)")
            checkpoint = net.name
        self.checkpoint = str(resolve_policy(checkpoint))
        self.policy = load_checkpoint(self.checkpoint, net=net)
        grains = tuple(self.policy.meta.get("grains", self.policy.encoder.config.grains))
        n_d = int(self.policy.meta.get("n_d", 24))
        self.offsets = window_offsets(grains, n_d)
        self.span = history_lookback(grains, n_d) + 1
        trained = str(self.policy.meta.get("action_mode",
                                            self.policy.meta.get("ddpg", {}).get("action_mode", "v")))
        if action_mode is not None and action_mode != trained:
            raise CheckpointError(self.checkpoint, f"the policy was trained with action_mode "
                                                   f"{trained!r}, not {action_mode!r}")
        self.action_mode = trained
        if correction is None:
            correction = trained == "q"
        if not isinstance(correction, bool):
            raise ValueError(f"ddpg: correction must be true or false, got {correction!r}")
        if correction and trained != "q":
            raise CheckpointError(self.checkpoint, "the correction step works on q actions; "
                                                   "this policy sets v (action_mode 'v')")
        self.correction = correction
        self.mapping = ExternalController(net, reserve_margin=reserve_margin, action_mode=trained,
                                          correction=Limits() if correction else None)
        self.flat_keep = np.flatnonzero(self.policy.keep.ravel())
        self._flat_keep_t = torch.as_tensor(self.flat_keep)
        self._normalised = _NormalisedPolicy(self.policy).eval()
        self._offsets_all = np.concatenate(self.offsets)
        self._grain_sizes = [int(o.size) for o in self.offsets]
        self.last_action: np.ndarray | None = None
        """(B, 2 n_gen) tanh action of the last hour as the policy gave it (before
        :func:`snap_bounds`), for diagnostics."""
        self._hist: np.ndarray | None = None
        self._filled = 0
        self._load: tuple[np.ndarray, np.ndarray] | None = None

    def bind(self, model) -> None:
        super().bind(model)
        self.mapping.bind(model)                 # q actions are held by the scenario's power flow

    def reset(self, *, seeds) -> None:
        super().reset(seeds=seeds)
        self._hist, self._filled, self._load = None, 0, None

    def _windows(self) -> list[torch.Tensor]:
        """[X_t (B, K), recent, daily, weekly (B, N, F', T)], normalised: the history holds
        normalised hours, so each hour costs one gather and one scatter onto (N, F')."""
        now = self._filled - 1
        b = self._hist.shape[0]
        n, f = self.policy.keep.shape
        pos = np.maximum(now - self._offsets_all, 0) % self.span            # oldest X pads the start
        packed = torch.from_numpy(self._hist[:, pos])                        # (B, T_all, K)
        full = torch.zeros((b, pos.size, n * f), dtype=torch.float32)
        full.index_copy_(2, self._flat_keep_t, packed)                       # 15x numpy's scatter
        grains = full.view(b, pos.size, n, f).split(self._grain_sizes, dim=1)
        return [packed[:, self._grain_sizes[0] - 1], *(g.permute(0, 2, 3, 1) for g in grains)]

    def act(self, obs: Observation) -> Action:
        load = (obs.p_load_mw, obs.q_load_mvar) if self._load is None else self._load
        x = node_features(self.net, vm_pu=obs.vm_pu, va_rad=obs.va_rad, p_load_mw=load[0],
                          q_load_mvar=load[1], branch_p_mw=obs.branch_p_mw,
                          branch_q_mvar=obs.branch_q_mvar).astype(np.float32)
        b = x.shape[0]
        if self._hist is None:
            self._hist = np.zeros((b, self.span, self.flat_keep.size), dtype=np.float32)
        z = self.policy.normaliser.packed(torch.from_numpy(x.reshape(b, -1)[:, self.flat_keep]),
                                          self._flat_keep_t)
        self._hist[:, self._filled % self.span] = z.numpy()
        self._filled += 1
        self._load = (np.array(obs.p_load_mw, float), np.array(obs.q_load_mvar, float))
        windows = self._windows()
        hour = self.policy.hour
        if hour is not None:
            z = hour_features(self.net, obs, hour.n_quantiles).astype(np.float32)
            windows[0] = torch.cat([windows[0], hour(torch.from_numpy(z))], dim=-1)
        a = self._forward(windows).numpy().astype(np.float64)
        self.last_action = a
        self.mapping.pending = snap_bounds(a.copy(), self._renewable, self.snap)
        return self.mapping.act(obs)

    def _set_threads(self, batch: int) -> None:
        """torch's intra-op threads for a batch: ``threads``, or with "auto" one thread for
        fewer than 16 scenarios (a decision is then a few ms of small tensor operations, which
        a second thread only synchronises: 8x slower on a busy 2-core machine) and every core
        (at most 8) for more (the evaluation protocol's 100 at once: 0.21 s a decision on one
        core of this 2-core machine, 0.12 s on two). None leaves torch's setting alone."""
        if self.threads is None:
            return
        want = (self.threads if self.threads != "auto"
                else 1 if batch < 16 else max(1, min(8, os.cpu_count() or 1)))
        if torch.get_num_threads() != want:
            torch.set_num_threads(want)

    def _forward(self, windows: list[torch.Tensor]) -> torch.Tensor:
        """The policy on the windows; traced and frozen per batch size (``trace``: about 30 %
        less time per decision, the Python overhead of the encoder's many small modules), used
        only where it gives exactly the eager result on the first batch, else eager."""
        b = int(windows[0].shape[0])
        self._set_threads(b)
        fast = self._traced.get(b) if self.trace else None
        if fast is None and self.trace and b not in self._traced:
            import warnings

            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")                      # tracer warnings
                try:
                    fast = torch.jit.freeze(torch.jit.trace(self._normalised, tuple(windows),
                                                            check_trace=False).eval())
                    if not torch.equal(fast(*windows), self._normalised(*windows)):
                        fast = None
                except Exception:                                    # noqa: BLE001 (eager still works)
                    fast = None
            self._traced[b] = fast
        with torch.inference_mode():
            return (fast or self._normalised)(*windows)

    def get_state(self) -> dict:
        state = super().get_state()
        state.update(filled=self._filled,
                     hist=None if self._hist is None else self._hist.copy(),
                     load=None if self._load is None else [self._load[0].copy(), self._load[1].copy()])
        return state

    def set_state(self, state: Mapping) -> None:
        super().set_state(state)
        self._filled = int(state["filled"])
        self._hist = None if state["hist"] is None else np.array(state["hist"], dtype=np.float32)
        self._load = None if state["load"] is None else (np.array(state["load"][0], float),
                                                          np.array(state["load"][1], float))
