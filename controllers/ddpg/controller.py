"""The ``ddpg`` controller: a trained policy deciding each hour's setpoints in ``twin.run``.

Each hour :class:`DDPGController` builds X_t, the node features of Eq.
node_feature_vec of the hour just solved, keeps the recent, daily and weekly
windows of Eqs. recent_segment, daily_segment, weekly_segment, runs encoder
(Eq. output_ASTGCN) and actor on the state of Eq. state for all B scenarios
at once, and maps the tanh action of Eq. action (q or v mode) onto the
hour's bounds as :class:`twin.env.ExternalController` does; a q policy's
action then goes through the correction step (:func:`twin.sensitivity.correct`).
Its cost per hour: docs/ddpg.md, "Cost"; README "The learning controller".
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import numpy as np
import torch

from twin.controllers.ddpg.networks import NormalisedPolicy
from twin.controllers.ddpg.policyfile import (CheckpointError, load_checkpoint, resolve_policy,
                                         shipped_policies)
from twin.control import Action, Controller, Observation
from twin.env import ExternalController, history_lookback, window_offsets
from twin.features import hour_features, node_features
from twin.sensitivity import Limits

__all__ = ["DDPGController", "snap_bounds", "SNAP"]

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
    on all B scenarios at once (traced, on one torch thread unless ``threads`` says
    otherwise: ``threads``, ``trace``); and maps the tanh action onto the hour's bounds with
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
                 reserve_margin: float = 0.1, threads: int | str | None = 1,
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
        self._normalised = NormalisedPolicy(self.policy).eval()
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
        assert self._hist is not None                                        # act fills it first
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
            z_t = hour_features(self.net, obs, hour.n_quantiles).astype(np.float32)
            windows[0] = torch.cat([windows[0], hour(torch.from_numpy(z_t))], dim=-1)
        a = self._forward(windows).numpy().astype(np.float64)
        self.last_action = a
        self.mapping.pending = snap_bounds(a.copy(), self._renewable, self.snap)
        return self.mapping.act(obs)

    def _set_threads(self, batch: int) -> None:
        """torch's intra-op threads for a batch: ``threads`` (default 1), or with "auto" one
        thread for fewer than 16 scenarios and every core (at most 8) for more. None leaves
        torch's setting alone.

        Why one by default: torch's threads wait for each other at every operation, so a
        second thread pays only while no other process wants the core. On this project's
        2-core machine the evaluation protocol's 100 episodes at once took 0.12 s a decision
        on two threads and 0.21 s on one with the machine otherwise idle, but 4.35 s against
        0.77 s per 100 decisions (118 buses, the same run) with three other jobs beside it:
        5.7x slower. One thread is also the same arithmetic on every machine."""
        if self.threads is None:
            return
        want = (self.threads if isinstance(self.threads, int)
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
