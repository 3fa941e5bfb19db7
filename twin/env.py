"""The twin as a Gymnasium environment: the same components, power flow and reward as ``twin.run``.

``TwinEnv(scenario)`` (registered as ``twin/Grid-v0``) builds the scenario's
twin with a controller whose action comes from outside, and steps it one hour
per :meth:`TwinEnv.step`:

- **Action** ``a`` in [-1, 1]^(2 n_gen): the first n_gen entries are each
  unit's active power, mapped linearly onto the hour's bounds (paper
  Sec. III-B-1, the bounds as the action space): p onto the unit's reachable
  window [p_lo, p_hi] of the observation (renewables [0, available], a
  committed thermal unit its ramp window, an off unit 0). The other n_gen
  entries, by ``action_mode``:

  - ``"q"`` (the default): each unit's reactive output, mapped onto its
    capability at the output it then has (:func:`twin.reactive.q_window`: the
    thermal unit's box, the inverter's circle) and held as the v setpoint that
    gives it (:func:`twin.reactive.v_setpoints`). On these stiff feeders the v
    setpoints that keep q inside its limits span 1e-4 to 5e-3 p.u. and move
    from hour to hour; the q range is fixed and wide.
  - ``"v"``: the paper's Eq. action, each unit's voltage setpoint mapped onto
    [v_min, v_max].

  Every action is thus feasible for the units; the grid decides the rest.
  Thermal commitment follows the rule every built-in controller uses
  (:func:`twin.nominal.commitment`).
- **Observation**: the node feature matrix X_t of Eq. (node_feature_vec)
  (:mod:`twin.features`: |V|, angle, load P and Q, the P and Q of connected
  branches, padded to F') and its multi-grained history, Eqs.
  (recent_segment)-(weekly_segment): ``recent`` the last T_r = 32 hours,
  ``daily`` T_d = 16 days at the same hour, ``weekly`` T_w = 4 weeks at the same
  hour (N_d = 24), each (N, F', T) float32, oldest first, X_t last. X_t is the
  state the controller sees at the start of hour t: the grid solved in hour
  t - 1 with that hour's load. And ``hour``, Z_t (N, F_h) float32
  (:func:`twin.features.hour_features`): the hour t itself as the controller
  stage observes it, its loads, available power and quantiles, each unit's p
  window and last hour's q against its limits. The twin is held inside hour t
  between the components that make it (weather, load) and the controller
  (:meth:`twin.scheduler.Scheduler.run`'s ``pause_before``), so the agent sees
  the hour it acts for, as every controller in ``twin.run`` does.
- **Reward**: the metrics component's, Eq. (reward_func) with the -10
  penalties. ``info`` holds the hour's metrics (``j_vol``, ``j_rer``,
  ``n_violated``, ...), the largest branch loading (``branch_loading_max_percent``)
  and the largest load-bus deviation from 1 p.u. (``vm_dev_max_pu``).
- **Episodes**: ``episode_hours`` (128) hours from a start hour drawn by
  ``reset(seed=...)`` with room for the weekly history: the twin runs the
  505 hours before it under ``nominal`` to fill the history, in the same
  weather and load (the weather seed is drawn with the start hour). A power
  flow that does not converge ends the episode (``terminated``); the end of
  the hours truncates it. The same seed gives the same episode bit for bit.

``TwinVectorEnv(scenario, num_envs)`` (Gymnasium's vector API; also
``gymnasium.make_vec("twin/Grid-v0", num_envs, vectorization_mode="vector_entry_point")``)
steps ``num_envs`` such episodes through one batched twin: episodes that start
together share its warm-up and each hour's batched power flow. Its row i is,
bit for bit, ``TwinEnv.reset(seed=s + i)``'s episode; rows autoreset on the
step after they end.
"""

from __future__ import annotations

from pathlib import Path
from typing import cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from twin.build import Twin, build
from twin.components.base import HOURS_PER_YEAR
from twin.components.reward import HourlyMetrics
from twin.control import Action, Controller, ControllerStage, Observation
from twin.features import hour_feature_size, hour_features, node_feature_size, node_features
from twin.nominal import NominalController
from twin.reactive import q_window, v_setpoints
from twin.sensitivity import correct
from twin.scenario import Scenario, load_scenario

__all__ = ["TwinEnv", "TwinVectorEnv", "ExternalController", "ACTION_MODES", "history_lookback",
           "window_offsets"]

ENV_ID = "twin/Grid-v0"


def window_offsets(grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hours before t of each grain's points, oldest first, each ending in 0 (X_t itself)."""
    t_r, t_d, t_w = grains
    return (np.arange(t_r - 1, -1, -1), n_d * np.arange(t_d - 1, -1, -1),
            7 * n_d * np.arange(t_w - 1, -1, -1))


def history_lookback(grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24) -> int:
    """Hours of history the windows reach back: 504 for the paper's grains."""
    return int(max(int(o[0]) for o in window_offsets(grains, n_d)))


ACTION_MODES = ("q", "v")
"""What the second n_gen action entries set: each unit's reactive output, or its voltage."""


def check_action_mode(mode: str) -> str:
    if mode not in ACTION_MODES:
        raise ValueError(f"action_mode must be one of {', '.join(map(repr, ACTION_MODES))}, "
                         f"got {mode!r}")
    return mode


class ExternalController(Controller):
    """The environment's controller: acts with the normalised action it was given.

    ``pending`` is the (B, 2 n_gen) action in [-1, 1] for the coming hour; with
    none pending it acts as ``nominal`` (the history before an episode).
    ``action_mode`` says what the second half of the entries sets (module docstring).
    """

    alias = "external"

    def __init__(self, net, *, reserve_margin: float = 0.1, action_mode: str = "q",
                 correction=None) -> None:
        super().__init__(net)
        self.nominal = NominalController(net, reserve_margin=reserve_margin)
        self.action_mode = check_action_mode(action_mode)
        if correction is not None and self.action_mode != "q":
            raise ValueError("the correction step works on q actions (action_mode 'q')")
        self.correction = correction
        """:class:`twin.sensitivity.Limits` of the correction step every q action goes
        through (:func:`twin.sensitivity.correct`), or None: the action as it is."""
        self.pending: np.ndarray | None = None
        self.nominal_log: list[np.ndarray] = []
        """The normalised actions (B, 2 n_gen) ``nominal`` took in the hours without one pending
        (in q mode its q entries are NaN: ``nominal`` sets voltages, its q is the grid's)."""
        self.last_q_mvar: np.ndarray | None = None
        """(B, n_gen) in q mode, the reactive output the last action asked of each unit."""

    def normalise(self, obs: Observation, action: Action, q_mvar: np.ndarray | None = None
                  ) -> np.ndarray:
        """The inverse map: ``action``'s p and, by mode, v or q (``q_mvar``, the units' reactive
        output, held against each unit's window at ``action.p_mw``; NaN if not given) as entries
        in [-1, 1]. NaN where a window is a point, as a renewable unit's with nothing
        available: any action gives that output."""
        gens = self.net.gens
        p = np.asarray(action.p_mw, float)
        width_p = obs.p_hi_mw - obs.p_lo_mw
        with np.errstate(invalid="ignore", divide="ignore"):
            a_p = np.where(width_p > 1e-9, 2.0 * (p - obs.p_lo_mw) / width_p - 1.0, np.nan)
            if self.action_mode == "v":
                width = np.broadcast_to(gens.vm_max_pu - gens.vm_min_pu, width_p.shape)
                a_2 = np.where(width > 1e-9, 2.0 * (action.vm_pu - gens.vm_min_pu) / width - 1.0,
                               np.nan)
            elif q_mvar is None:
                a_2 = np.full_like(a_p, np.nan)
            else:
                lo, hi = q_window(self.net, p)
                a_2 = np.where(hi - lo > 1e-9, 2.0 * (np.asarray(q_mvar, float) - lo)
                               / (hi - lo) - 1.0, np.nan)
        return np.clip(np.concatenate([a_p, a_2], axis=-1), -1.0, 1.0)

    def act(self, obs: Observation) -> Action:
        base = self.nominal.act(obs)
        if self.pending is None:
            self.nominal_log.append(self.normalise(obs, base))
            return base
        return self.from_normalised(obs, self.pending, base.commit)

    def from_normalised(self, obs: Observation, a: np.ndarray, commit: np.ndarray | None
                        ) -> Action:
        """The setpoints of the normalised action ``a`` (B, 2 n_gen) for this hour."""
        a = np.clip(np.asarray(a, dtype=float), -1.0, 1.0)
        g = self.net.n_gen
        gens = self.net.gens
        u_p, u_2 = (a[:, :g] + 1.0) / 2.0, (a[:, g:] + 1.0) / 2.0
        p = obs.p_lo_mw + u_p * (obs.p_hi_mw - obs.p_lo_mw)
        if self.action_mode == "v":
            v = gens.vm_min_pu + u_2 * (gens.vm_max_pu - gens.vm_min_pu)
            return Action(p_mw=p, vm_pu=v, commit=commit)
        p_out, on = self.model.unit_output(obs, p, commit)
        lo, hi = q_window(self.net, p_out)
        q = lo + u_2 * (hi - lo)
        if self.correction is not None:
            fixed = correct(self.model, obs, p, q, commit, limits=self.correction)
            self.last_q_mvar = fixed.q_mvar
            return Action(p_mw=fixed.p_mw, vm_pu=fixed.vm_pu, commit=commit)
        held = v_setpoints(self.model, obs, p, q, commit, units=(p_out, on))
        self.last_q_mvar = held.q_mvar
        return Action(p_mw=p, vm_pu=held.vm_pu, commit=commit)


class _Cohort:
    """Episodes that start together: one batched twin of B rows, its warm-up run under
    ``nominal``, then an hour per :meth:`step`. ``hist`` (B, hours, N, F') holds every row's
    node features, the history then the episode."""

    def __init__(self, env: "TwinEnv", starts, weathers) -> None:
        warmup = env.lookback + 1
        self.twin = build(env.scenario, seeds=[int(w) for w in weathers],
                          start_hours=[int(s) - warmup for s in starts],
                          controller="twin.env:ExternalController",
                          controller_params={"action_mode": env.action_mode}, net=env.net)
        self.twin.setup()
        self.controller = cast(ExternalController, self.twin.controller)   # built by name above
        self.controller.pending = None
        self.net, self.offsets = env.net, env.offsets
        b, n, f = len(starts), env.net.n_bus, env.n_features
        self.hist = np.zeros((b, warmup + env.episode_hours, n, f), dtype=np.float32)
        self.filled = 0
        self.last: dict[str, np.ndarray] = {}
        self.stage = cast(ControllerStage, self.twin.components["controller"])
        # the warm-up, then the first episode hour up to the controller's step: the agent sees
        # the hour it acts for (Z_t) before it acts
        self.twin.run(warmup, [lambda t, out: self._push(out)], pause_before="controller")
        self._hour_now()
        self.nominal_actions = np.concatenate(self.controller.nominal_log, axis=0).reshape(
            warmup, b, -1).transpose(1, 0, 2)
        """(B, warm-up hours, 2 n_gen): ``nominal``'s normalised actions in the warm-up."""

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """One hour with ``actions`` (B, 2 n_gen); the metrics of that hour, (B,) each."""
        self.controller.pending = actions
        self.twin.run(1, [lambda t, out: self._push(out)], pause_before="controller")
        self._hour_now()
        return self.last

    def _hour_now(self) -> None:
        """Z_t of the hour the twin is paused in, for every row (:func:`hour_features`)."""
        obs = self.stage.observe(self.twin.scheduler.now_h)
        self.hour = hour_features(self.net, obs).astype(np.float32)

    def _push(self, out: dict) -> None:
        grid = out["grid"]
        self.hist[:, self.filled] = node_features(
            self.net, vm_pu=grid["vm_pu"], va_rad=grid["va_rad"],
            p_load_mw=out["load"]["p_load_mw"], q_load_mvar=out["load"]["q_load_mvar"],
            branch_p_mw=grid["branch_p_mw"], branch_q_mvar=grid["branch_q_mvar"])
        self.filled += 1
        load_bus = cast(HourlyMetrics, self.twin.components["metrics"]).load_bus
        self.last = {**out["metrics"], "converged": grid["converged"],
                     "branch_loading_max_percent": np.max(grid["branch_loading_percent"], axis=1),
                     "vm_dev_max_pu": np.max(np.abs(grid["vm_pu"][:, load_bus] - 1.0), axis=1)}

    def observation(self, row: int) -> dict[str, np.ndarray]:
        now = self.filled - 1
        obs = {name: np.ascontiguousarray(self.hist[row, now - o].transpose(1, 2, 0))
               for name, o in zip(GRAINS, self.offsets)}
        obs[HOUR] = self.hour[row].copy()
        return obs


GRAINS = ("recent", "daily", "weekly")
HOUR = "hour"
"""The observation's entry for Z_t, the hour the action is for (:func:`hour_features`)."""


class TwinEnv(gym.Env):
    """One scenario of the twin, an hour per step (see the module docstring)."""

    metadata = {"render_modes": []}
    action_space: spaces.Box                 # gymnasium declares a Space; this one is a Box

    def __init__(self, scenario: str | Path | Scenario = "scenarios/year_33.yaml", *,
                 episode_hours: int = 128, grains: tuple[int, int, int] = (32, 16, 4),
                 n_d: int = 24, action_mode: str = "q") -> None:
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.action_mode = check_action_mode(action_mode)
        if episode_hours < 1:
            raise ValueError(f"episode_hours must be >= 1, got {episode_hours}")
        self.episode_hours = int(episode_hours)
        lengths = tuple(int(g) for g in grains)
        if len(lengths) != 3 or min(lengths) < 1:
            raise ValueError(f"grains must be three lengths >= 1 (T_r, T_d, T_w), got {grains}")
        self.grains = lengths          # three, after the check (a type checker sees it too)
        self.n_d = int(n_d)
        self.offsets = window_offsets(self.grains, n_d)
        self.lookback = history_lookback(self.grains, n_d)
        if self.lookback + 1 + self.episode_hours > HOURS_PER_YEAR:
            raise ValueError(f"{self.lookback} h of history and {self.episode_hours} h of "
                             f"episode do not fit in a year")
        probe = build(self.scenario, seeds=[0], controller="twin.env:ExternalController",
                      controller_params={})
        self.net = probe.net
        n, f, g = self.net.n_bus, node_feature_size(self.net), self.net.n_gen
        self.n_features = f
        self.action_space = spaces.Box(-1.0, 1.0, (2 * g,), dtype=np.float32)
        spaces_: dict[str, spaces.Space] = {
            name: spaces.Box(-np.inf, np.inf, (n, f, len(o)), dtype=np.float32)
            for name, o in zip(GRAINS, self.offsets)}
        spaces_[HOUR] = spaces.Box(-np.inf, np.inf, (n, hour_feature_size()), dtype=np.float32)
        self.observation_space = spaces.Dict(spaces_)
        self._cohort: _Cohort | None = None

    def draw_episode(self, rng: np.random.Generator) -> tuple[int, int]:
        """An episode's start hour (room for the weekly history before it) and weather seed."""
        start = int(rng.integers(self.lookback + 1, HOURS_PER_YEAR - self.episode_hours + 1))
        return start, int(rng.integers(0, 2 ** 31))

    # -- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start, weather = self.draw_episode(self.np_random)
        self.start_hour, self.weather_seed = start, weather
        self._cohort = _Cohort(self, [start], [weather])
        self.t = 0
        return self._cohort.observation(0), {"start_hour": start, "weather_seed": weather}

    def step(self, action):
        if self._cohort is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=float).reshape(1, -1)
        if a.shape[1] != self.action_space.shape[0]:
            raise ValueError(f"action has {a.shape[1]} entries; expected "
                             f"{self.action_space.shape[0]} (p and {self.action_mode} of each unit)")
        m = self._cohort.step(a)
        self.t += 1
        reward = float(m["reward"][0])
        terminated = not bool(m["converged"][0])
        truncated = self.t >= self.episode_hours and not terminated
        info = {k: float(v[0]) for k, v in m.items() if k != "converged"}
        return self._cohort.observation(0), reward, terminated, truncated, info

    # -- pieces ---------------------------------------------------------------------------
    @property
    def twin(self) -> Twin | None:
        """The twin of the current episode (None before the first reset)."""
        return self._cohort.twin if self._cohort is not None else None

    @property
    def controller(self) -> ExternalController | None:
        return self._cohort.controller if self._cohort is not None else None

    @property
    def nominal_actions(self) -> np.ndarray:
        """The normalised actions ``nominal`` took in this episode's warm-up hours, (hours, 2 n_gen);
        NaN where the hour's window was a point (:meth:`ExternalController.normalise`)."""
        if self._cohort is None:
            return np.zeros((0, self.action_space.shape[0]))
        return self._cohort.nominal_actions[0]

    @property
    def history(self) -> np.ndarray:
        """The node features of every hour so far, (hours, N, F'): the history, then the episode."""
        if self._cohort is None:
            return np.zeros((0, self.net.n_bus, self.n_features), dtype=np.float32)
        return self._cohort.hist[0, :self._cohort.filled]


class TwinVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` episodes of :class:`TwinEnv` stepped through the twin's batched run at once.

    Episodes that start at the same step share one batched twin (a *cohort*:
    one warm-up, one batched power flow per hour for all its rows), so a batch
    whose episodes all run their ``episode_hours`` costs one twin of
    ``num_envs`` rows. Sub-environments autoreset on the step after they end
    (Gymnasium's next-step mode: that step ignores their action and returns
    the new episode's first observation with reward 0); those that end
    together restart together in a new cohort, and a cohort whose rows have
    all ended is dropped. ``reset(seed=s)`` seeds sub-environment i with
    ``s + i``, so its episodes are those of ``TwinEnv.reset(seed=s + i)`` and
    the ones that follow from that generator. ``info`` holds each hour's
    metrics, ``start_hour`` and ``weather_seed`` as (num_envs,) arrays.
    """

    metadata = {"render_modes": [], "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}
    single_action_space: spaces.Box          # gymnasium declares a Space; this one is a Box

    def __init__(self, scenario: str | Path | Scenario = "scenarios/year_33.yaml",
                 num_envs: int = 8, *, episode_hours: int = 128,
                 grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24,
                 action_mode: str = "q") -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.single = TwinEnv(scenario, episode_hours=episode_hours, grains=grains, n_d=n_d,
                              action_mode=action_mode)
        self.num_envs = int(num_envs)
        self.single_observation_space = self.single.observation_space
        self.single_action_space = self.single.action_space
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space,
                                                              self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.net, self.episode_hours = self.single.net, self.single.episode_hours
        self._rngs: list[np.random.Generator] = []
        self._where: list[tuple[_Cohort, int]] = []
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._start = np.zeros(self.num_envs, dtype=np.int64)
        self._weather = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seeds = [int(x) for x in self.np_random.integers(0, 2 ** 31, self.num_envs)]
        else:
            seeds = [int(seed) + i for i in range(self.num_envs)]
        self._rngs = [gym.utils.seeding.np_random(s)[0] for s in seeds]
        self._where = [None] * self.num_envs            # type: ignore[list-item]
        self._start_episodes(np.arange(self.num_envs))
        return self._observations(), self._info({})

    def step(self, actions):
        if not self._rngs:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=float).reshape(self.num_envs, -1)
        if a.shape[1] != self.single_action_space.shape[0]:
            raise ValueError(f"actions have {a.shape[1]} entries per environment; expected "
                             f"{self.single_action_space.shape[0]} (p and "
                             f"{self.single.action_mode} of each unit)")
        restart = np.flatnonzero(self._ended)
        live = np.flatnonzero(~self._ended)
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        metrics: dict[str, np.ndarray] = {}
        for cohort in {id(c): c for c, _ in (self._where[i] for i in live)}.values():
            rows = [i for i in live if self._where[i][0] is cohort]
            pending = np.zeros((cohort.hist.shape[0], a.shape[1]))
            for i in rows:
                pending[self._where[i][1]] = a[i]          # rows that ended take a = 0, unread
            m = cohort.step(pending)
            for i in rows:
                r = self._where[i][1]
                rewards[i] = m["reward"][r]
                terminated[i] = not bool(m["converged"][r])
                for k, v in m.items():
                    if k != "converged":
                        metrics.setdefault(k, np.full(self.num_envs, np.nan))[i] = v[r]
        self._t[live] += 1
        truncated = np.zeros(self.num_envs, dtype=bool)
        truncated[live] = (self._t[live] >= self.episode_hours) & ~terminated[live]
        if restart.size:
            self._start_episodes(restart)
        self._ended[:] = terminated | truncated
        return (self._observations(), rewards, terminated, truncated, self._info(metrics))

    # -- pieces ---------------------------------------------------------------------------
    def _start_episodes(self, rows: np.ndarray) -> None:
        draws = [self.single.draw_episode(self._rngs[i]) for i in rows]
        cohort = _Cohort(self.single, [d[0] for d in draws], [d[1] for d in draws])
        for j, (i, (start, weather)) in enumerate(zip(rows, draws)):
            self._where[i] = (cohort, j)
            self._start[i], self._weather[i] = start, weather
        self._t[rows] = 0
        self._ended[rows] = False

    def _observations(self) -> dict[str, np.ndarray]:
        obs = [c.observation(j) for c, j in self._where]
        return {name: np.stack([o[name] for o in obs]) for name in (*GRAINS, HOUR)}

    def _info(self, metrics: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {**metrics, "start_hour": self._start.copy(), "weather_seed": self._weather.copy()}

    def history(self, i: int) -> np.ndarray:
        """Sub-environment ``i``'s node features so far, (hours, N, F'): its history, then its episode."""
        cohort, j = self._where[i]
        return cohort.hist[j, :cohort.filled]


def _register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="twin.env:TwinEnv",
                     vector_entry_point="twin.env:TwinVectorEnv")


_register()
