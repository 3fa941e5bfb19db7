"""DDPG's hyperparameters (Table tab:parameters, Algorithm algo:ddpg) and the reward scale.

:class:`DDPGConfig` holds the values of Table tab:parameters where it gives
them (actor and critic 3 x 400, eta_theta = eta_phi = 3e-4, gamma = 0.99,
rho = 0.01, batches of 256, exploration N(0, 0.1)) and a field for every
deviation from Algorithm algo:ddpg: ``DDPGConfig()`` is twin's recipe,
``DDPGConfig.paper()`` the algorithm as written. What each deviation does on
these grids, measured: docs/ddpg.md. :func:`default_reward_scale` scales the
reward of Eq. reward_func so that the TD targets of Eq. critic_net_update
stay within 1 / (1 - gamma).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from twin.controllers.ddpg.astgcn import config_dict
from twin.controllers.ddpg.encoders import DEFAULT_ENCODER, ENCODERS

__all__ = ["DDPGConfig", "default_reward_scale"]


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
    """The noise on the voltage entries, if other than ``noise_std`` (None: the same; docs/ddpg.md
    says why 0.01)."""
    buffer_capacity: int = 100_000
    """Transitions the replay buffer holds."""
    warmup: int = 256
    """Transitions stored before the first update (at least one batch)."""
    encoder_every: int = 1
    """Train the encoder every that many critic updates."""
    encoder_batch: int | None = 16
    """Rows of a batch encoded afresh, the others from the embedding cache; None: every row,
    Algorithm algo:ddpg as written (about 18 times slower on ieee118; docs/ddpg.md)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by it before they enter the TD targets."""
    actor_l2: float = 30.0
    """Weight of a penalty on the actor's pre-tanh output u (mean u^2) in its loss
    (docs/ddpg.md, "An anchor"); 0 is the plain DDPG actor loss."""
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
    ten times the setpoint changes that matter (docs/ddpg.md)."""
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
    encoder: str = DEFAULT_ENCODER
    """The encoder variant (:data:`twin.controllers.ddpg.encoders.ENCODERS`): "sta", the
    MG-ASTGCN; "conv", "cs", "js", "mlp", the ablations of the DRL study (docs/drl_study.md)."""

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
        if self.encoder not in ENCODERS:
            problems.append(f"encoder must be one of {', '.join(ENCODERS)}, got {self.encoder!r}")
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
                "anchor": "prior", "encoder": DEFAULT_ENCODER}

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
