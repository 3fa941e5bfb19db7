"""The state's current-hour part: Z_t (:func:`twin.features.hour_features`) packed and scaled.

The windows of Eqs. (recent_segment)-(weekly_segment) end with X_t, the grid
as solved in the hour before the one the agent acts for. Every controller that
came close to ``ip`` decided from the hour itself: its loads, available power
and its quantiles, each unit's p window and last hour's q against its limits.
Z_t carries those as node features; the actor (and the critic) read it beside
X_t and the encoder's y_t. Entries that never vary in the data it was fitted
on (buses without load or units) are left out, the rest standardised.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from twin.features import HOUR_QUANTILES, hour_feature_size

__all__ = ["HourNormaliser"]


class HourNormaliser(nn.Module):
    """Z_t (B, N, F_h) -> its kept entries standardised, (B, K_h), clipped to [-clip, clip]."""

    keep: torch.Tensor              # buffers (register_buffer), named for a type checker
    mean: torch.Tensor
    scale: torch.Tensor

    def __init__(self, keep: np.ndarray | torch.Tensor, mean: np.ndarray | torch.Tensor,
                 scale: np.ndarray | torch.Tensor, *, n_bus: int,
                 n_quantiles: int = HOUR_QUANTILES, clip: float = 10.0) -> None:
        super().__init__()
        self.register_buffer("keep", torch.as_tensor(np.asarray(keep), dtype=torch.int64).clone())
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32).clone())
        self.register_buffer("scale", torch.as_tensor(np.asarray(scale), dtype=torch.float32).clone())
        if not (self.keep.ndim == self.mean.ndim == self.scale.ndim == 1
                and self.keep.shape == self.mean.shape == self.scale.shape):
            raise ValueError("keep, mean and scale must be vectors of one length")
        if not bool((self.scale > 0).all()):
            raise ValueError("every scale must be positive")
        self.n_bus, self.n_quantiles = int(n_bus), int(n_quantiles)
        self.n_features = hour_feature_size(self.n_quantiles)
        self.clip = float(clip)

    @classmethod
    def from_data(cls, z: np.ndarray, *, n_quantiles: int = HOUR_QUANTILES,
                  clip: float = 10.0) -> "HourNormaliser":
        """From sampled hours (H, N, F_h): entries that vary are kept and standardised."""
        h = np.asarray(z, dtype=np.float64).reshape(z.shape[0], -1)
        std = h.std(axis=0)
        keep = np.flatnonzero(std > 1e-9 * max(1.0, float(np.abs(h).max(initial=0.0))))
        return cls(keep, h.mean(axis=0)[keep], std[keep], n_bus=z.shape[1],
                   n_quantiles=n_quantiles, clip=clip)

    @classmethod
    def empty(cls, n_kept: int, *, n_bus: int, n_quantiles: int) -> "HourNormaliser":
        """A placeholder of the right sizes, for loading a saved one into."""
        return cls(np.zeros(n_kept, np.int64), np.zeros(n_kept), np.ones(n_kept), n_bus=n_bus,
                   n_quantiles=n_quantiles)

    @property
    def size(self) -> int:
        """K_h, the entries the actor reads."""
        return int(self.keep.numel())

    def pack(self, z: np.ndarray) -> np.ndarray:
        """(B, N, F_h) or (N, F_h) raw Z_t -> its kept entries, raw, float32 ((B, K_h) or (K_h,))."""
        z = np.asarray(z, dtype=np.float32)
        lead = z.shape[:-2]
        return z.reshape(*lead, -1)[..., self.keep.numpy()]

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.packed(z.reshape(z.shape[0], -1)[:, self.keep])

    def packed(self, flat: torch.Tensor) -> torch.Tensor:
        """Kept entries (B, K_h), raw, -> standardised and clipped."""
        out = (flat - self.mean) / self.scale
        return torch.nan_to_num(out, nan=0.0, posinf=self.clip, neginf=-self.clip).clamp(
            -self.clip, self.clip)

    def packed_into(self, flat: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """:meth:`packed` written into ``out`` (B, K_h), the same operations in the same order
        (bit for bit its result), without allocating: the ``ddpg`` controller's hourly path."""
        torch.sub(flat, self.mean, out=out)
        out.div_(self.scale)
        return torch.nan_to_num_(out, nan=0.0, posinf=self.clip, neginf=-self.clip).clamp_(
            -self.clip, self.clip)

    def describe(self) -> dict:
        return {"n_kept": self.size, "n_bus": self.n_bus, "n_quantiles": self.n_quantiles,
                "n_features": self.n_features}
