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

import copy
import os
from typing import Any, Mapping

import numpy as np
import torch

from torch import nn

from twin.controllers.ddpg.astgcn import MGASTGCN
from twin.controllers.ddpg.frozen import FrozenPolicy, fill_window, window_runs
from twin.controllers.ddpg.networks import Policy
from twin.controllers.ddpg.policyfile import (CheckpointError, load_checkpoint, resolve_policy,
                                         shipped_policies)
from twin.control import Action, Controller, Observation, nominal_hour
from twin.env import ExternalController, history_lookback, window_offsets
from twin.features import hour_features, node_features
from twin.nominal import commitment, residual_load
from twin.sensitivity import Limits

__all__ = ["DDPGController", "snap_bounds", "SNAP", "ENGINES"]

SNAP = 0.2
"""Default of the ``ddpg`` parameter ``snap``: renewable units' p entries within this of -1
or 1 are set to it (measured, README "The learning controller")."""

ENGINES = ("frozen", "torch")
"""Values of the ``ddpg`` parameter ``engine``: ``"frozen"`` (default) acts with
:class:`~twin.controllers.ddpg.frozen.FrozenPolicy`, the policy's weights in compiled kernels,
scenario by scenario (about 2x faster than torch at B = 1 and at B = 100, actions within
~1e-6 of torch's: docs/ddpg.md, "Cost"; a batch's rows are bit for bit the scenarios alone);
``"torch"`` keeps the traced torch forward on all B scenarios at once, the arithmetic training
sees."""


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
    scenario by scenario in the frozen engine (``engine``, :data:`ENGINES`), or with
    ``engine: torch`` on all B scenarios at once (traced, on one torch thread unless
    ``threads`` says otherwise: ``threads``, ``trace``); and maps the tanh action onto the
    hour's bounds with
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
                 correction: bool | None = None, snap: float = SNAP,
                 engine: str = "frozen") -> None:
        super().__init__(net)
        if engine not in ENGINES:
            raise ValueError(f"ddpg: engine must be one of {ENGINES}, got {engine!r}")
        self.engine = engine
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
        self._acting = _Acting(self.policy).eval()
        norm = self.policy.normaliser
        # the normalisation of X_t's kept entries, gathered once (Normaliser.packed's constants)
        self._x_mean = norm.mean.reshape(-1)[self._flat_keep_t].contiguous()
        self._x_scale = norm.scale.reshape(-1)[self._flat_keep_t].contiguous()
        self._x_clip = norm.clip
        self._offsets_all = np.concatenate(self.offsets)
        self._grain_sizes = [int(o.size) for o in self.offsets]
        self._frozen = FrozenPolicy.of(self.policy) if engine == "frozen" else None
        self._sources = {layout: [torch.from_numpy(_window_sources(self.policy.keep, t, layout))
                                  for t in self._grain_sizes] for layout in _LAYOUTS}
        self._runs = window_runs(self.policy.keep)
        self._work: _HourBuffers | None = None
        self._hour_keep = None if self.policy.hour is None else self.policy.hour.keep.numpy().copy()
        self.last_action: np.ndarray | None = None
        """(B, 2 n_gen) tanh action of the last hour as the policy gave it (before
        :func:`snap_bounds`), for diagnostics."""
        self._hist: np.ndarray | None = None
        """(B, span, K) the last ``span`` hours' kept entries, normalised (a view of
        :attr:`_hist_rows`, see :meth:`_new_history`)."""
        self._hist_rows: torch.Tensor | None = None
        self._filled = 0
        self._load: tuple[np.ndarray, np.ndarray] | None = None

    def bind(self, model) -> None:
        super().bind(model)
        self.mapping.bind(model)                 # q actions are held by the scenario's power flow

    def reset(self, *, seeds) -> None:
        super().reset(seeds=seeds)
        self._hist, self._filled, self._load = None, 0, None

    def prepare_kernels(self) -> None:
        """The kernels of one scenario's hour loaded (or, once per machine, compiled): the
        action's mapping (its power flows) on a copy, at the network's nominal hour, and the
        frozen engine on one scenario's work arrays of zeros, as :meth:`act` hands them over."""
        for task in self.kernel_tasks():
            task()

    def kernel_tasks(self) -> list:
        """The mapping's kernels, and the frozen engine's where it acts (two tasks that
        :func:`twin.kernels.prepare` may share between two processes)."""
        return [self._mapping_kernels] + ([self._engine_kernels] if self._frozen is not None
                                          else [])

    def _mapping_kernels(self) -> None:
        obs = nominal_hour(self.net)
        copy.copy(self.mapping).from_normalised(obs, np.zeros((1, 2 * self.net.n_gen)),
                                                self._commitment(obs))
        if self.policy.hour is not None:                                  # Z_t's pass
            hour_features(self.net, obs, self.policy.hour.n_quantiles)

    def _engine_kernels(self) -> None:
        assert self._frozen is not None
        n, f = self.policy.keep.shape
        k_h = 0 if self.policy.hour is None else self.policy.hour.size
        work = _HourBuffers(1, n, f, self._grain_sizes, self.flat_keep.size, k_h, "time")
        hist = np.zeros((self.span + 1, self.flat_keep.size), dtype=np.float32)
        for size, rows in zip(self._grain_sizes, work.window_rows[0]):
            fill_window(hist, np.zeros(size, dtype=np.int64), self._runs, rows)
        self._set_threads(1)
        self._frozen(work.state, *work.windows)

    def _buffers(self, b: int) -> _HourBuffers:
        """The hour's work arrays for a batch of ``b``, allocated on the first hour."""
        if self._work is None or self._work.batch != b:
            n, f = self.policy.keep.shape
            k_h = 0 if self.policy.hour is None else self.policy.hour.size
            layout = "time" if self._frozen is not None else "bus"
            self._work = _HourBuffers(b, n, f, self._grain_sizes, self.flat_keep.size, k_h,
                                      layout)
        return self._work

    def _windows(self, work: _HourBuffers) -> list[torch.Tensor]:
        """[X_t (B, K), recent, daily, weekly (B, N, T, F') channels-last, or (B, T, N, F')
        time-major for the frozen engine], normalised, in ``work``'s arrays: the history holds
        normalised hours, so each grain costs one gather of its T hours and the history's zero
        row, and one fixed gather of those onto its window (:func:`_window_sources`; the
        entries no feature fills read 0). The engine's single scenario takes one kernel per
        grain instead (:func:`~twin.controllers.ddpg.frozen.fill_window`), copying each hour's
        runs of kept entries straight from the history into place: the same values, without
        the two gathers' Python calls and the unkept entries' copies."""
        now = self._filled - 1
        assert self._hist_rows is not None                                   # act fills it first
        pos = np.maximum(now - self._offsets_all, 0) % self.span            # oldest X pads the start
        start = 0
        if work.layout == "time":
            for hist, grains in zip(self._hist_rows.numpy(), work.window_rows):  # (span + 1, K)
                start = 0
                for size, window in zip(self._grain_sizes, grains):
                    fill_window(hist, pos[start:start + size], self._runs, window)
                    start += size
        else:
            zero = np.array([self.span])                                     # the zero row
            for i, size in enumerate(self._grain_sizes):
                rows = torch.from_numpy(np.concatenate([pos[start:start + size], zero]))
                torch.index_select(self._hist_rows, 1, rows, out=work.packed[i])  # (B, T + 1, K)
                torch.index_select(work.packed[i].view(work.batch, -1), 1,
                                   self._sources[work.layout][i],
                                   out=work.windows[i].view(work.batch, -1))
                start += size
        work.state[:, :self.flat_keep.size] = work.row       # X_t: the latest hour (offset 0)
        return [work.state, *work.windows]

    def _new_history(self, b: int) -> np.ndarray:
        """A zeroed history for ``b`` scenarios, set as :attr:`_hist` (B, span, K) and returned:
        a view of the first ``span`` rows of :attr:`_hist_rows` (B, span + 1, K), whose last
        row stays 0."""
        rows = np.zeros((b, self.span + 1, self.flat_keep.size), dtype=np.float32)
        self._hist_rows = torch.from_numpy(rows)
        self._hist = rows[:, :self.span]
        return self._hist

    def act(self, obs: Observation) -> Action:
        load = (obs.p_load_mw, obs.q_load_mvar) if self._load is None else self._load
        x = node_features(self.net, vm_pu=obs.vm_pu, va_rad=obs.va_rad, p_load_mw=load[0],
                          q_load_mvar=load[1], branch_p_mw=obs.branch_p_mw,
                          branch_q_mvar=obs.branch_q_mvar)
        b = x.shape[0]
        hist = self._new_history(b) if self._hist is None else self._hist
        work = self._buffers(b)
        # the kept entries, rounded to float32 as the history stores them, then normalised
        raw = torch.from_numpy(x.reshape(b, -1)[:, self.flat_keep].astype(np.float32))
        _standardise_into(work.row, raw, self._x_mean, self._x_scale, self._x_clip)
        hist[:, self._filled % self.span] = work.row.numpy()
        self._filled += 1
        self._load = (np.array(obs.p_load_mw, float), np.array(obs.q_load_mvar, float))
        windows = self._windows(work)
        hour = self.policy.hour
        if hour is not None:
            z_t = hour_features(self.net, obs, hour.n_quantiles).reshape(b, -1)[:, self._hour_keep]
            # standardised straight into the state's Z_t part (work.hour views it)
            hour.packed_into(torch.from_numpy(z_t.astype(np.float32)), work.hour)
        if work.layout == "time":
            assert self._frozen is not None
            self._set_threads(1)         # the engine's products (one row each) run in torch
            a = self._frozen(*windows).astype(np.float64)
        else:
            a = self._forward(windows).numpy().astype(np.float64)
        self.last_action = a
        self.mapping.pending = snap_bounds(a.copy(), self._renewable, self.snap)
        return self.mapping.from_normalised(obs, self.mapping.pending, self._commitment(obs))

    def _commitment(self, obs: Observation) -> np.ndarray | None:
        """The thermal commitment the mapping acts with: ``nominal``'s rule
        (:func:`twin.nominal.commitment`), what :meth:`ExternalController.act` takes from
        ``nominal``'s action, without computing the rest of that action."""
        nominal = self.mapping.nominal
        if not nominal.thermal.size:
            return None
        return commitment(obs, nominal.thermal, residual_load(obs, nominal.renewable),
                          nominal.reserve_margin)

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
                    # the eager pass first: it fills the modules' caches of what depends on
                    # the weights alone (kron(W_T, I), V_s and b_s scattered for the dense
                    # path, the time convolution's matrix), which the trace then holds as
                    # constants instead of recomputing them at every call
                    eager = self._acting(*windows)
                    fast = torch.jit.freeze(torch.jit.trace(self._acting, tuple(windows),
                                                            check_trace=False).eval())
                    if not torch.equal(fast(*windows), eager):
                        fast = None
                except Exception:                                    # noqa: BLE001 (eager still works)
                    fast = None
            self._traced[b] = fast
        with torch.inference_mode():
            return (fast or self._acting)(*windows)

    def get_state(self) -> dict:
        state = super().get_state()
        state.update(filled=self._filled,
                     hist=None if self._hist is None else self._hist.copy(),
                     load=None if self._load is None else [self._load[0].copy(), self._load[1].copy()])
        return state

    def set_state(self, state: Mapping) -> None:
        super().set_state(state)
        self._filled = int(state["filled"])
        self._hist = self._hist_rows = None
        if state["hist"] is not None:
            saved = np.asarray(state["hist"], dtype=np.float32)
            self._new_history(saved.shape[0])[...] = saved
        self._load = None if state["load"] is None else (np.array(state["load"][0], float),
                                                          np.array(state["load"][1], float))


def _standardise_into(out: torch.Tensor, x: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor,
                      clip: float) -> torch.Tensor:
    """:class:`~twin.controllers.ddpg.networks.Normaliser`'s standardisation of ``x`` written
    into ``out``: the same operations in the same order, so its result bit for bit
    (tests/test_ddpg.py compares the stored history with ``Normaliser.nodes``)."""
    torch.sub(x, mean, out=out)
    out.div_(scale)
    return torch.nan_to_num_(out, nan=0.0, posinf=clip, neginf=-clip).clamp_(-clip, clip)


_LAYOUTS = ("bus", "time")
"""Window layouts: (N, T, F') channels-last for the torch path, (T, N, F') for the engine."""


def _window_sources(keep: np.ndarray, t: int, layout: str = "bus") -> np.ndarray:
    """Where each entry (n, t', f) of a grain's flattened (N, T, F') window (``layout``
    "bus"; (t', n, f) of (T, N, F') for "time") comes from in its flattened (T + 1, K) hours,
    the last of them zero: a kept feature from hour t' at its place among the kept entries
    (the order of ``flat_keep``), any other from the zero hour."""
    keep = np.asarray(keep, dtype=bool)
    n, f = keep.shape
    k = int(keep.sum())
    place = np.zeros((n, f), dtype=np.int64)
    place[keep] = np.arange(k)                        # row-major, the order of flat_keep
    kept = np.broadcast_to(keep[:, None, :], (n, t, f))
    src = np.where(kept, np.arange(t)[None, :, None] * k + place[:, None, :], t * k)
    return (src if layout == "bus" else src.transpose(1, 0, 2)).ravel()


class _HourBuffers:
    """The arrays one hour of :class:`DDPGController` works in, for a batch of ``batch``,
    allocated once: the normalised new hour (``row``), each grain's hours and a zero one
    (``packed``, (B, T + 1, K)), its window (``windows``, (B, N, T, F') channels-last or for
    ``layout`` "time" (B, T, N, F'), zero where no entry is kept; for one scenario time-major
    also as (T, N F') numpy views, ``window_rows``), the actor's state
    [X_t, Z_t] (``state``) and its Z_t part (``hour``, a view of ``state``)."""

    def __init__(self, batch: int, n: int, f: int, grain_sizes: list[int], k: int, k_h: int,
                 layout: str = "bus") -> None:
        self.batch, self.layout = batch, layout
        self.row = torch.empty((batch, k))
        self.packed = [torch.empty((batch, t + 1, k)) for t in grain_sizes]
        self.windows = [torch.zeros((batch, n, t, f) if layout == "bus" else (batch, t, n, f))
                        for t in grain_sizes]
        self.state = torch.empty((batch, k + k_h))
        self.hour = self.state[:, k:]
        # the time-major windows as (T, N F') numpy views, per scenario, for fill_window
        self.window_rows = ([[w.numpy()[i].reshape(w.shape[1], -1) for w in self.windows]
                             for i in range(batch)] if layout == "time" else [])


class _Acting(nn.Module):
    """The policy's action of the controller's normalised state (B, K [+ K_h]) and channels-last
    windows: :meth:`Policy.act_normalised` without the encoder's transposing copy, traced."""

    def __init__(self, policy: Policy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, x: torch.Tensor, recent: torch.Tensor, daily: torch.Tensor,
                weekly: torch.Tensor) -> torch.Tensor:
        enc = self.policy.encoder
        if isinstance(enc, MGASTGCN):
            y = enc.channels_last(recent, daily, weekly)
        else:              # an encoder variant without the channels-last entry: forward's layout
            y = enc(recent.transpose(2, 3), daily.transpose(2, 3), weekly.transpose(2, 3))
        return self.policy.actor(x, y)
