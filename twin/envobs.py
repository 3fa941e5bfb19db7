"""What the learning environment's agent observes: the full windows, or the compact vector.

:class:`twin.env.TwinEnv` keeps every hour's node features X (N, F') in a history
and the hour's Z_t (N, F_h) (:mod:`twin.features`); a *view* turns them into the
observation and declares its space:

- :class:`WindowsView` (``observation="windows"``, the default): the paper's
  multi-grained windows ``recent``, ``daily``, ``weekly`` (N, F', T) and ``hour``
  Z_t, a Dict of 17,688 floats on 33 buses, 75,520 on 118.
- :class:`CompactView` (``observation="compact"``): one float32 vector of the last
  ``recent_hours`` X (X_t last) and Z_t, less the entries that are zero or repeated
  by construction: the padding of X, each branch's flow at its to end (the from end's,
  negated), Z's unit columns at buses without a unit, and the hour of day repeated at
  every bus (kept once). 408 floats on 33 buses at ``recent_hours=1`` (SB3's SAC keeps
  two per transition: its default buffer of 1e6 takes 3.4 GB, 3.1 GiB), 1,352 on 118.
  :meth:`CompactView.unpack` gives X and Z back, bit for bit.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from twin.features import HOUR_QUANTILES, hour_feature_size, incidence
from twin.grid import Network

__all__ = ["OBSERVATIONS", "GRAINS", "HOUR", "WindowsView", "CompactView", "COMPACT_BOUND",
           "window_offsets", "history_lookback"]

OBSERVATIONS = ("windows", "compact")
GRAINS = ("recent", "daily", "weekly")
HOUR = "hour"
"""The windows observation's entry for Z_t, the hour the action is for."""

COMPACT_BOUND = 1e3
"""The compact vector's box is [-1e3, 1e3]: per-unit powers, |V| and angles in radians stay far
inside it; only a diverged power flow's last iterate (an hour that ends the episode) can leave
it, and is clipped to it."""


def window_offsets(grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hours before t of each grain's points, oldest first, each ending in 0 (X_t itself)."""
    t_r, t_d, t_w = grains
    return (np.arange(t_r - 1, -1, -1), n_d * np.arange(t_d - 1, -1, -1),
            7 * n_d * np.arange(t_w - 1, -1, -1))


def history_lookback(grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24) -> int:
    """Hours of history the windows reach back: 504 for the paper's grains."""
    return int(max(int(o[0]) for o in window_offsets(grains, n_d)))


class WindowsView:
    """The multi-grained windows at ``offsets`` (hours before t, oldest first, each ending in 0)."""

    def __init__(self, net: Network, n_features: int, offsets) -> None:
        self.offsets = offsets
        self.lookback = int(max(int(o[0]) for o in offsets))
        n = net.n_bus
        boxes: dict[str, spaces.Space] = {
            name: spaces.Box(-np.inf, np.inf, (n, n_features, len(o)), dtype=np.float32)
            for name, o in zip(GRAINS, offsets)}
        boxes[HOUR] = spaces.Box(-np.inf, np.inf, (n, hour_feature_size()), dtype=np.float32)
        self.space = spaces.Dict(boxes)

    def observe(self, hist: np.ndarray, now: int, hour: np.ndarray) -> dict[str, np.ndarray]:
        """``hist`` (hours, N, F') of one row, X_t at ``now``; ``hour`` its Z_t (N, F_h)."""
        obs = {name: np.ascontiguousarray(hist[now - o].transpose(1, 2, 0))
               for name, o in zip(GRAINS, self.offsets)}
        obs[HOUR] = hour.copy()
        return obs


class CompactView:
    """The last ``recent_hours`` X and Z_t as one vector (module docstring).

    Its blocks, in order: each of the ``recent_hours`` hours' X (oldest first), the
    entries of :attr:`x_keep`; then Z_t's entries of :attr:`z_keep`.
    """

    def __init__(self, net: Network, n_features: int, recent_hours: int = 1) -> None:
        if int(recent_hours) < 1:
            raise ValueError(f"recent_hours must be >= 1, got {recent_hours}")
        self.recent_hours = int(recent_hours)
        self.lookback = self.recent_hours - 1
        n, f_h = net.n_bus, hour_feature_size()
        branch, sign = incidence(net)
        # a to end's flow is its from end's, negated: where each to end's from end sits
        slots = {int(b): j for j, (b, s) in enumerate(zip(branch.ravel(), sign.ravel())) if s > 0}
        self._to_ends = np.flatnonzero(sign.ravel() < 0)
        self._their_from = np.array([slots[int(branch.ravel()[e])] for e in self._to_ends], dtype=int)
        self.x_keep = np.zeros((n, n_features), dtype=bool)
        """Entries of X kept: |V|, angle and load of every bus, each branch's flow at its from end."""
        self.x_keep[:, :4] = True
        self.x_keep[:, 4::2] = self.x_keep[:, 5::2] = sign > 0
        has_unit = np.zeros(n, dtype=bool)
        has_unit[np.asarray(net.gens.bus, int)] = True
        units = slice(2, 9 + HOUR_QUANTILES)               # p_avail .. last q's place
        clock = slice(9 + HOUR_QUANTILES, 11 + HOUR_QUANTILES)
        self.z_keep = np.zeros((n, f_h), dtype=bool)
        """Entries of Z_t kept: every bus's load, the unit columns at buses with units, the hour
        of day at bus 0."""
        self.z_keep[:, :2] = True
        self.z_keep[has_unit, units] = True
        self.z_keep[0, clock] = True
        self._clock = clock
        self.n_x, self.n_z = int(self.x_keep.sum()), int(self.z_keep.sum())
        self.size = self.recent_hours * self.n_x + self.n_z
        self.space = spaces.Box(-COMPACT_BOUND, COMPACT_BOUND, (self.size,), dtype=np.float32)

    def observe(self, hist: np.ndarray, now: int, hour: np.ndarray) -> np.ndarray:
        xs = hist[now - self.recent_hours + 1:now + 1]                   # (k, N, F'), X_t last
        out = np.concatenate([xs[:, self.x_keep].ravel(), hour[self.z_keep]])
        return np.clip(out, -COMPACT_BOUND, COMPACT_BOUND).astype(np.float32, copy=False)

    def unpack(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """``{"recent": (N, F', recent_hours), "hour": (N, F_h)}`` of a compact observation:
        the dropped entries restored (zeros, the negated from-end flows, the hour of day)."""
        v = np.asarray(obs, dtype=np.float32)
        if v.shape != (self.size,):
            raise ValueError(f"a compact observation has {self.size} entries, got shape {v.shape}")
        k, (n, f) = self.recent_hours, self.x_keep.shape
        xs = np.zeros((k, n, f), dtype=np.float32)
        xs[:, self.x_keep] = v[:k * self.n_x].reshape(k, self.n_x)
        for col in (0, 1):                                              # p, then q
            flows = xs[:, :, 4 + col::2].reshape(k, -1)
            flows[:, self._to_ends] = -flows[:, self._their_from]
            xs[:, :, 4 + col::2] = flows.reshape(k, n, -1)
        z = np.zeros(self.z_keep.shape, dtype=np.float32)
        z[self.z_keep] = v[k * self.n_x:]
        z[:, self._clock] = z[0, self._clock]
        return {"recent": np.ascontiguousarray(xs.transpose(1, 2, 0)), HOUR: z}
