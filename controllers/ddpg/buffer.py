"""The DDPG replay buffer B of Algorithm algo:ddpg, storing every simulated hour once.

A transition {s_t, a_t, r_t, s_{t+1}} of the DDPG (Eq. state) holds the
multi-grained windows of Eqs. recent_segment-weekly_segment: 52 node feature
matrices X (32 + 16 + 4) for s_t and as many for s_{t+1}. Stored per
transition that is ~29 GB at 1e5 transitions on the 118-bus system; yet
consecutive windows share all but one hour. So the buffer keeps, per
episode, the stream of node features X of every simulated hour (what
``TwinEnv.history`` holds: the 505 warm-up hours, then one hour per step),
once, float32, and a transition is only

    (episode id, hour index t of s_t, action, reward, done, next hour index)

The windows are assembled when a batch is drawn, by fancy indexing the
episode's stream with :func:`twin.env.window_offsets` (hour ``t - o`` for each
offset ``o``, oldest first), exactly as the environment builds its
observations. Memory (:func:`estimate_nbytes`): at 1e5 transitions of
128-hour episodes on ieee118 about 1.9 GB, of which the features are 99 %.

The zero padding of Eq. graph_feature_vec (buses with fewer branches than
the best-connected one) is not stored: each hour is kept as the K entries of
X that can be non-zero (``keep``, from the network's incidence; K = 940 of
N F' = 1416 on ieee118), which is what brings 1e5 transitions under 2 GB; the
windows come back as (N, F', T) with the padding restored as exact zeros.

Capacity is in transitions. When a new transition would exceed it, the
oldest episodes are dropped whole, their features with their transitions
(a transition is useless without the hours its windows reach back to). The
episode being filled is never dropped, so the capacity must hold one
episode. Batches are drawn uniformly over the stored transitions, with
replacement, from the buffer's own seeded :class:`numpy.random.Generator`.

The buffer can also keep, per state hour, a cache of the encoder's outputs
y (the online encoder's for the hour as s_t, the target encoder's for the
hour as s_{t+1}), ``embed_dim`` floats each; the agent uses it for its
historical embeddings (:mod:`.agent`, ``encoder_batch``). NaN means "not
computed yet".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, cast

import numpy as np

from twin.env import window_offsets
from twin.features import incidence

__all__ = ["ReplayBuffer", "Batch", "feature_mask", "estimate_nbytes"]

GRAIN_NAMES = ("recent", "daily", "weekly")


def feature_mask(net) -> np.ndarray:
    """(N, F') bool: the entries of X that can be non-zero (the rest is the padding of
    Eq. graph_feature_vec): the four bus features and the (p, q) of each incident branch."""
    branch, _ = incidence(net)
    n, deg = branch.shape
    keep = np.ones((n, 4 + 2 * deg), dtype=bool)
    keep[:, 4::2] = branch >= 0
    keep[:, 5::2] = branch >= 0
    return keep


def estimate_nbytes(capacity: int, *, n_stored: int, action_dim: int, episode_hours: int = 128,
                    lookback: int = 504, embed_dim: int = 0) -> int:
    """Bytes of a full buffer of ``capacity`` transitions from ``episode_hours``-hour episodes.

    ``n_stored``: the stored entries of one hour, K = ``feature_mask(net).sum()``
    (N F' without the padding). Counts one episode more than ``capacity``
    needs (the one being filled), its lookback + 1 + episode_hours hours of
    features and its transitions (int32 hours, float32 action and reward, bool done).
    """
    episodes = -(-int(capacity) // int(episode_hours)) + 1
    hours = lookback + 1 + episode_hours
    per_episode = (hours * n_stored * 4                               # features, float32
                   + episode_hours * (4 + 4 + 4 * action_dim + 4 + 1)  # t, next, a, r, done
                   + (episode_hours + 1) * 2 * embed_dim * 4)          # embedding cache
    return episodes * per_episode


@dataclass(frozen=True)
class Batch:
    """A batch of transitions: where they are, and their small fields (numpy).

    ``episode`` are the episode ids, ``t`` the hours of s_t and ``next`` those
    of s_{t+1} in the episode's stream; ``slot`` the positions in the buffer's
    episode list, valid until the next :meth:`ReplayBuffer.add`.
    """

    episode: np.ndarray
    slot: np.ndarray
    t: np.ndarray
    next: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    done: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)


class _Episode:
    """The stream of one episode and its transitions (preallocated, filled in order)."""

    def __init__(self, eid: int, packed: np.ndarray, max_steps: int, action_dim: int,
                 embed_dim: int, hour_dim: int = 0) -> None:
        self.id = eid
        h0, k = packed.shape
        self.first = h0 - 1                         # hour of the first state s_0 (X_t of reset)
        self.feats = np.empty((h0 + max_steps, k), dtype=np.float32)
        self.feats[:h0] = packed
        self.n_hours = h0
        self.t = np.empty(max_steps, dtype=np.int32)
        self.next = np.empty(max_steps, dtype=np.int32)
        self.action = np.empty((max_steps, action_dim), dtype=np.float32)
        self.reward = np.empty(max_steps, dtype=np.float32)
        self.done = np.empty(max_steps, dtype=bool)
        self.n_steps = 0
        # one row per state hour (first .. first + max_steps); online y, target y'
        self.y = np.full((max_steps + 1, embed_dim), np.nan, dtype=np.float32)
        self.y_target = np.full((max_steps + 1, embed_dim), np.nan, dtype=np.float32)
        # Z_t of each state hour (kept entries, raw), for policies that read the hour
        self.z = np.zeros((max_steps + 1, hour_dim), dtype=np.float32)

    @property
    def max_steps(self) -> int:
        return self.t.size

    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.feats, self.t, self.next, self.action, self.reward,
                                      self.done, self.y, self.y_target, self.z))

    def state(self) -> dict:
        # views, not copies: a full buffer is ~2 GB, and the state is written at once
        n, h = self.n_steps, self.n_hours
        return {"id": self.id, "first": self.first, "max_steps": self.max_steps,
                "feats": self.feats[:h], "t": self.t[:n], "next": self.next[:n],
                "action": self.action[:n], "reward": self.reward[:n], "done": self.done[:n],
                "y": self.y, "y_target": self.y_target, "z": self.z}

    @classmethod
    def from_state(cls, s: Mapping[str, Any]) -> "_Episode":
        feats = np.asarray(s["feats"], dtype=np.float32)
        first = int(s["first"])
        action = np.asarray(s["action"], dtype=np.float32)
        y = np.asarray(s["y"], dtype=np.float32)
        z = np.asarray(s.get("z", np.zeros((y.shape[0], 0))), dtype=np.float32)
        ep = cls(int(s["id"]), feats[:first + 1], int(s["max_steps"]),
                 action.shape[1] if action.ndim == 2 else 0, y.shape[1], z.shape[1])
        ep.z[:] = z
        ep.feats[:feats.shape[0]] = feats
        ep.n_hours = feats.shape[0]
        n = int(np.asarray(s["t"]).size)
        for name in ("t", "next", "action", "reward", "done"):
            getattr(ep, name)[:n] = s[name]
        ep.n_steps = n
        ep.y[:] = y
        ep.y_target[:] = s["y_target"]
        return ep


class ReplayBuffer:
    """Replay buffer over per-episode node feature streams (see the module docstring).

    Parameters
    ----------
    capacity : int
        Most transitions held; the oldest episodes are dropped beyond it.
    keep : numpy.ndarray
        (N, F') bool, the entries of X stored (:func:`feature_mask`).
    action_dim : int
        Length of an action (2 n_gen).
    grains, n_d : tuple of int, int
        The windows' lengths (T_r, T_d, T_w) and hours per day, as the environment's.
    embed_dim : int
        Size of the cached encoder outputs per state hour; 0 keeps no cache.
    hour_dim : int
        Entries of Z_t stored per state hour (a policy that reads the hour); 0 none.
    seed : int or numpy.random.SeedSequence
        Seed of the sampling generator.
    """

    def __init__(self, capacity: int, keep: np.ndarray, action_dim: int, *,
                 grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24, embed_dim: int = 0,
                 seed: int | np.random.SeedSequence = 0, hour_dim: int = 0) -> None:
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1 transition, got {capacity}")
        self.capacity = int(capacity)
        self.keep = np.asarray(keep, dtype=bool)
        self.keep.setflags(write=False)
        self.flat_keep = np.flatnonzero(self.keep.ravel())
        self.n_bus, self.n_features = self.keep.shape
        self.action_dim = int(action_dim)
        self.embed_dim = int(embed_dim)
        self.hour_dim = int(hour_dim)
        # three lengths, as annotated (int() of each: numpy integers from a file come in)
        self.grains = cast("tuple[int, int, int]", tuple(int(g) for g in grains))
        self.n_d = int(n_d)
        self.offsets = window_offsets(self.grains, self.n_d)
        self.lookback = int(max(int(o[0]) for o in self.offsets))
        self.rng = np.random.default_rng(seed)
        self.episodes: list[_Episode] = []
        self.next_id = 0
        self.size = 0

    # -- filling ------------------------------------------------------------------------------
    def pack(self, x: np.ndarray) -> np.ndarray:
        """(..., N, F') -> (..., K): the stored entries of node feature matrices."""
        x = np.asarray(x)
        return x.reshape(*x.shape[:-2], -1)[..., self.flat_keep].astype(np.float32, copy=False)

    def unpack(self, packed: np.ndarray) -> np.ndarray:
        """(..., K) -> (..., N, F') float32, the padding as zeros."""
        lead = packed.shape[:-1]
        out = np.zeros((*lead, self.n_bus * self.n_features), dtype=np.float32)
        out[..., self.flat_keep] = packed
        return out.reshape(*lead, self.n_bus, self.n_features)

    def begin_episode(self, history: np.ndarray, max_steps: int,
                      hour: np.ndarray | None = None) -> int:
        """Start an episode from the environment's stream after ``reset`` (``env.history``).

        ``history`` (H0, N, F') holds at least the lookback + 1 hours the first
        windows reach; its last hour is X of the first state. Returns the id.
        """
        history = np.asarray(history)
        if history.ndim != 3 or history.shape[1:] != self.keep.shape:
            raise ValueError(f"history has shape {history.shape}; expected (hours, "
                             f"{self.n_bus}, {self.n_features})")
        if history.shape[0] < self.lookback + 1:
            raise ValueError(f"history holds {history.shape[0]} hours; the windows reach "
                             f"{self.lookback} hours back, so at least {self.lookback + 1} are needed")
        if int(max_steps) > self.capacity:
            raise ValueError(f"an episode of {max_steps} steps does not fit a buffer of "
                             f"{self.capacity} transitions")
        ep = _Episode(self.next_id, self.pack(history), int(max_steps), self.action_dim,
                      self.embed_dim, self.hour_dim)
        if self.hour_dim:
            ep.z[0] = self._hour(hour)
        self.next_id += 1
        self.episodes.append(ep)
        return ep.id

    def _hour(self, z) -> np.ndarray:
        if z is None:
            raise ValueError(f"this buffer stores Z_t ({self.hour_dim} entries) of every state "
                             "hour: pass it")
        z = np.asarray(z, dtype=np.float32).reshape(-1)
        if z.size != self.hour_dim:
            raise ValueError(f"Z_t has {z.size} entries; expected {self.hour_dim}")
        return z

    def add(self, action: np.ndarray, reward: float, done: bool, next_x: np.ndarray,
            next_hour: np.ndarray | None = None) -> None:
        """Record a step of the current episode: a_t, r_t, done, and X of the next hour
        (``env.history[-1]`` after ``step``) and, where stored, its Z (``next_hour``, the
        kept entries); s_t is the episode's last hour so far."""
        if not self.episodes:
            raise RuntimeError("begin_episode() before add()")
        ep = self.episodes[-1]
        i = ep.n_steps
        if i >= ep.max_steps:
            raise ValueError(f"episode {ep.id} already holds its {ep.max_steps} steps")
        ep.feats[ep.n_hours] = self.pack(next_x)
        if self.hour_dim:
            ep.z[ep.n_hours - ep.first] = self._hour(next_hour)
        ep.t[i] = ep.n_hours - 1
        ep.next[i] = ep.n_hours
        ep.action[i] = np.asarray(action, dtype=np.float32).reshape(self.action_dim)
        ep.reward[i] = reward
        ep.done[i] = bool(done)
        ep.n_hours += 1
        ep.n_steps += 1
        self.size += 1
        while self.size > self.capacity and len(self.episodes) > 1:
            old = self.episodes.pop(0)             # the oldest episode, features and all
            self.size -= old.n_steps

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored episodes (allocated, including the episode being filled)."""
        return sum(ep.nbytes() for ep in self.episodes)

    @property
    def episode_ids(self) -> list[int]:
        return [ep.id for ep in self.episodes]

    # -- drawing ------------------------------------------------------------------------------
    def sample(self, batch_size: int) -> Batch:
        """``batch_size`` transitions, uniform over those stored, with replacement."""
        if self.size == 0:
            raise ValueError("the replay buffer is empty")
        counts = np.array([ep.n_steps for ep in self.episodes], dtype=np.int64)
        ends = np.cumsum(counts)
        r = self.rng.integers(0, self.size, size=int(batch_size))
        slot = np.searchsorted(ends, r, side="right")
        row = r - (ends[slot] - counts[slot])
        n, a = int(batch_size), self.action_dim
        t, nxt = np.empty(n, np.int64), np.empty(n, np.int64)
        action, reward = np.empty((n, a), np.float32), np.empty(n, np.float32)
        done, eid = np.empty(n, bool), np.empty(n, np.int64)
        for s in np.unique(slot):
            sel = slot == s
            ep, rows = self.episodes[s], row[sel]
            t[sel], nxt[sel] = ep.t[rows], ep.next[rows]
            action[sel], reward[sel], done[sel] = ep.action[rows], ep.reward[rows], ep.done[rows]
            eid[sel] = ep.id
        return Batch(episode=eid, slot=slot, t=t, next=nxt, action=action, reward=reward,
                     done=done)

    def _gather(self, slot: np.ndarray, hours: np.ndarray) -> np.ndarray:
        """Packed features at ``hours`` (B, ...) of the episodes at ``slot`` (B,): (B, ..., K)."""
        slot, hours = np.asarray(slot), np.asarray(hours)
        out = np.empty((*hours.shape, self.flat_keep.size), dtype=np.float32)
        for s in np.unique(slot):
            sel = slot == s
            out[sel] = self.episodes[s].feats[hours[sel]]
        return out

    def node_states(self, slot: np.ndarray, hours: np.ndarray) -> np.ndarray:
        """X at ``hours`` as the K stored entries, (B, K) float32 (the padding is constant)."""
        return self._gather(slot, hours)

    def hour_states(self, slot: np.ndarray, hours: np.ndarray) -> np.ndarray:
        """Z of state ``hours`` as the stored entries, (B, hour_dim) float32."""
        out = np.empty((len(hours), self.hour_dim), dtype=np.float32)
        for i, (ep, r) in enumerate(self._cache_rows(slot, hours)):
            out[i] = ep.z[r]
        return out

    def packed_windows(self, slot: np.ndarray, hours: np.ndarray) -> tuple[np.ndarray, ...]:
        """The three windows ending at ``hours``, packed: each (B, T_grain, K), oldest first."""
        hours = np.asarray(hours, dtype=np.int64)
        return tuple(self._gather(slot, hours[:, None] - off[None, :]) for off in self.offsets)

    def windows(self, slot: np.ndarray, hours: np.ndarray) -> dict[str, np.ndarray]:
        """The observation windows ending at ``hours``: {grain: (B, N, F', T)} float32, as
        ``TwinEnv`` returns them (Eqs. recent_segment-weekly_segment, oldest first)."""
        return {name: np.ascontiguousarray(self.unpack(w).transpose(0, 2, 3, 1))
                for name, w in zip(GRAIN_NAMES, self.packed_windows(slot, hours))}

    # -- embedding cache ----------------------------------------------------------------------
    def _cache_rows(self, slot, hours):
        return [(self.episodes[s], int(h) - self.episodes[s].first) for s, h in zip(slot, hours)]

    def embeddings(self, slot: np.ndarray, hours: np.ndarray, *, target: bool) -> np.ndarray:
        """Cached y (online) or y' (``target``) of state hours, (B, embed_dim); NaN if none."""
        out = np.empty((len(hours), self.embed_dim), dtype=np.float32)
        for i, (ep, r) in enumerate(self._cache_rows(slot, hours)):
            out[i] = (ep.y_target if target else ep.y)[r]
        return out

    def store_embeddings(self, slot: np.ndarray, hours: np.ndarray, values: np.ndarray, *,
                         target: bool) -> None:
        """Write y (or y') of state hours into the cache."""
        values = np.asarray(values, dtype=np.float32)
        for i, (ep, r) in enumerate(self._cache_rows(slot, hours)):
            (ep.y_target if target else ep.y)[r] = values[i]

    def store_current(self, y: np.ndarray | None, y_target: np.ndarray | None) -> None:
        """Cache the embeddings of the current episode's last hour (the state just observed)."""
        ep = self.episodes[-1]
        r = ep.n_hours - 1 - ep.first
        if y is not None:
            ep.y[r] = np.asarray(y, dtype=np.float32).reshape(self.embed_dim)
        if y_target is not None:
            ep.y_target[r] = np.asarray(y_target, dtype=np.float32).reshape(self.embed_dim)

    # -- resume -------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to continue bit for bit: episodes, counters, the generator.

        The arrays are views of the buffer's own: write them out before the next :meth:`add`.
        """
        return {"capacity": self.capacity, "next_id": self.next_id, "size": self.size,
                "embed_dim": self.embed_dim, "keep": self.keep.copy(),
                "rng": self.rng.bit_generator.state,
                "episodes": [ep.state() for ep in self.episodes]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        keep = np.asarray(state["keep"], dtype=bool)
        if keep.shape != self.keep.shape or not np.array_equal(keep, self.keep):
            raise ValueError(f"the saved buffer stores features of another network "
                             f"(mask {keep.shape}, this one {self.keep.shape})")
        if int(state["embed_dim"]) != self.embed_dim:
            raise ValueError(f"the saved buffer caches {state['embed_dim']} embedding values "
                             f"per hour, this one {self.embed_dim}")
        self.capacity, self.next_id = int(state["capacity"]), int(state["next_id"])
        self.episodes = [_Episode.from_state(s) for s in state["episodes"]]
        self.size = sum(ep.n_steps for ep in self.episodes)
        if self.size != int(state["size"]):
            raise ValueError(f"the saved buffer is inconsistent: {self.size} transitions "
                             f"stored, {state['size']} recorded")
        self.rng.bit_generator.state = state["rng"]
