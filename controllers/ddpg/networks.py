"""The networks of DDPG (paper Sec. III-B) and the policy that ships.

State, Eq. state: s_t = [x_{t,1}, ..., x_{t,N}, y_t], the node states X_t of
the hour (Eq. node_feature_vec, flattened; the constant zero padding of
Eq. graph_feature_vec left out, K entries) and the encoder's output y_t
(Eq. output_ASTGCN) of the recent/daily/weekly windows (Eqs. recent_segment,
daily_segment, weekly_segment); for a policy with an
:class:`~twin.controllers.ddpg.hourstate.HourNormaliser` also Z_t, the hour the
action is for (:func:`twin.features.hour_features`), after X_t.

- :class:`Actor`: pi_theta(s), the tanh action in [-1, 1]^(2 n_gen), each
  unit's [p, q] or the paper's [p, v] (Eq. action).
- :class:`Critic`: Q_phi(s, a) (Eq. critic_net).
- :class:`Normaliser`: the fixed input scaling, (|V| - 1) / 0.05 onto the band
  of Eq. cons_load_voltage, every other entry standardised (docs/ddpg.md,
  "Input normalisation").
- :class:`Policy`: normaliser, encoder and actor, what a policy file holds.
- :func:`soft_update`: theta' <- rho theta + (1 - rho) theta' of Algorithm algo:ddpg.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from twin.controllers.ddpg.astgcn import GRAIN_NAMES
from twin.controllers.ddpg.encoders import Encoder
from twin.controllers.ddpg.hourstate import HourNormaliser

__all__ = ["Normaliser", "Actor", "Critic", "Policy", "NormalisedPolicy", "as_windows",
           "soft_update", "chebyshev_of", "V_BAND_PU", "CLIP"]

V_BAND_PU = 0.05
"""Half width of the voltage band of Eq. cons_load_voltage: (|V| - 1) / 0.05 in [-1, 1]."""
CLIP = 10.0
"""Normalised inputs are clipped to [-CLIP, CLIP]."""


def chebyshev_of(net, k: int) -> np.ndarray:
    """The encoder's graph operators: Chebyshev polynomials of ``net``'s scaled Laplacian."""
    from twin.grid.graph import chebyshev_polynomials, scaled_laplacian

    return chebyshev_polynomials(scaled_laplacian(net), k)


class Normaliser(nn.Module):
    """Fixed affine input scaling of node features (docs/ddpg.md, "Input normalisation").

    ``mean`` and ``scale`` are (N, F') buffers; padded entries have mean 0 and
    a positive scale, so they stay exactly 0.
    """

    mean: torch.Tensor              # buffers (register_buffer), named for a type checker
    scale: torch.Tensor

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

    def _standardise(self, x: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        z = (x - mean) / scale
        return torch.nan_to_num(z, nan=0.0, posinf=self.clip, neginf=-self.clip).clamp_(-self.clip, self.clip)

    def nodes(self, x: torch.Tensor) -> torch.Tensor:
        """(..., N, F') node feature matrices."""
        return self._standardise(x, self.mean, self.scale)

    def windows(self, x: torch.Tensor) -> torch.Tensor:
        """(..., N, F', T) windows."""
        return self._standardise(x, self.mean[..., None], self.scale[..., None])

    def packed(self, x: torch.Tensor, flat_keep: torch.Tensor) -> torch.Tensor:
        """(..., K) stored entries (``flat_keep`` indexes the flattened (N, F'))."""
        return self._standardise(x, self.mean.reshape(-1)[flat_keep], self.scale.reshape(-1)[flat_keep])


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

    prior: torch.Tensor             # a buffer (register_buffer), named for a type checker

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

    action_scale: torch.Tensor      # a buffer (register_buffer), named for a type checker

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
    """What ships: normaliser, encoder (any variant of :mod:`~twin.controllers.ddpg.encoders`)
    and actor. ``forward(recent, daily, weekly)`` takes raw
    windows (B, N, F', T) as ``TwinEnv`` observes them and returns the tanh action (B, 2 n_gen).

    With ``hour`` (:class:`~twin.controllers.ddpg.hourstate.HourNormaliser`) the state also holds
    Z_t, the hour the action is for (:func:`twin.features.hour_features`), passed as ``hour``
    (B, N, F_h): the actor reads [X_t, Z_t, y_t]."""

    flat_keep: torch.Tensor         # a buffer (register_buffer), named for a type checker

    def __init__(self, encoder: Encoder, actor: Actor, normaliser: Normaliser,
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


class NormalisedPolicy(nn.Module):
    """``Policy.act_normalised`` as a module's forward, for tracing."""

    def __init__(self, policy: Policy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, x, recent, daily, weekly):
        return self.policy.act_normalised(x, recent, daily, weekly)


def as_windows(obs: Mapping[str, Any]) -> list[torch.Tensor]:
    """An observation dict (one (N, F', T) or a batch (B, N, F', T) per grain) as batched tensors."""
    out = []
    for name in GRAIN_NAMES:
        w = torch.as_tensor(np.asarray(obs[name], dtype=np.float32))
        out.append(w.unsqueeze(0) if w.ndim == 3 else w)
    return out


@torch.no_grad()
def soft_update(target: nn.Module, online: nn.Module, rho: float) -> None:
    """theta' <- rho theta + (1 - rho) theta' (Algorithm algo:ddpg), parameters only."""
    for p_t, p in zip(target.parameters(), online.parameters(), strict=True):
        p_t.mul_(1.0 - rho).add_(p, alpha=rho)
