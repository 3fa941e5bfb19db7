"""The twin as a Gymnasium environment: the same components, power flow and reward as ``twin.run``.

``TwinEnv(scenario)`` (registered as ``twin/Grid-v0`` on ``import twin``, its
spec's ``max_episode_steps`` the default 128 hours) builds the scenario's twin
with a controller whose action comes from outside (:mod:`twin.envaction`), and
steps it one hour per :meth:`TwinEnv.step`. ``scenario`` defaults to the
shipped ``year_33``, found from any directory; a network's name (``"ieee33"``)
stands for its shipped year scenario (:data:`NETWORK_SCENARIOS`).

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
  ``observation="compact"`` gives instead one vector of X_t (or the last
  ``recent_hours`` X) and Z_t, 408 floats on 33 buses (:mod:`twin.envobs`).
- **Reward**: the metrics component's, Eq. (reward_func) with the -10
  penalties. ``info`` holds the hour's metrics (``j_vol``, ``j_rer``,
  ``n_violated``, ...), the largest branch loading (``branch_loading_max_percent``)
  and the largest load-bus deviation from 1 p.u. (``vm_dev_max_pu``).
- **Episodes**: ``episode_hours`` (128) hours from a start hour drawn by
  ``reset(seed=...)`` with room for the history, or ``reset(options={"start_hour": h})``:
  the twin runs the 505 hours before it (compact: ``recent_hours``) under
  ``nominal`` to fill the history, in the same weather and load (the weather
  seed is drawn with the start hour). A power flow that does not converge ends
  the episode (``terminated``); the end of the hours truncates it. The same seed gives the same episode bit for bit.
- **Rendering** (``render_mode``): ``"rgb_array"``, the voltage profile of the
  last solved hour as an image; ``"ansi"``, that hour as text (:mod:`twin.render`).

``TwinVectorEnv(scenario, num_envs)`` (Gymnasium's vector API; also
``gymnasium.make_vec("twin/Grid-v0", num_envs, vectorization_mode="vector_entry_point")``)
steps ``num_envs`` such episodes through one batched twin: episodes that start
together share its warm-up and each hour's batched power flow. Its row i is,
bit for bit, ``TwinEnv.reset(seed=s + i)``'s episode; rows autoreset on the
step after they end (or in the same step: ``autoreset_mode``).
:class:`twin.sb3.TwinSB3VecEnv` is it as a Stable-Baselines3 ``VecEnv``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from twin import ENV_ID
from twin.build import Twin, build
from twin.components.base import HOURS_PER_YEAR
from twin.components.reward import HourlyMetrics
from twin.control import ControllerStage
from twin.envaction import ACTION_MODES, ExternalController, check_action_mode
from twin.envobs import (GRAINS, HOUR, OBSERVATIONS, CompactView, WindowsView, history_lookback,
                         window_offsets)
from twin.features import hour_features, node_feature_size, node_features
from twin.render import RENDER_MODES, hour_text, voltage_profile_rgb
from twin.scenario import Scenario, ScenarioError, find_scenario, load_scenario

__all__ = ["TwinEnv", "TwinVectorEnv", "ExternalController", "ACTION_MODES", "check_action_mode",
           "history_lookback", "window_offsets", "ENV_ID", "NETWORK_SCENARIOS", "OBSERVATIONS",
           "GRAINS", "HOUR", "resolve_scenario"]

NETWORK_SCENARIOS = {"ieee33": "year_33", "ieee69": "year_69", "ieee118": "year_118"}
"""A network's name stands for its shipped year scenario: ``TwinEnv("ieee33")`` is ``TwinEnv("year_33")``."""

RESET_OPTIONS = ("start_hour",)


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
        self.net, self.view = env.net, env.view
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

    def observation(self, row: int):
        return self.view.observe(self.hist[row], self.filled - 1, self.hour[row])

    def render(self, row: int, mode: str, hour: int):
        """Row ``row``'s last solved hour (``hour`` of the year) as ``mode`` renders it."""
        vm = self.hist[row, self.filled - 1, :, 0]                     # |V| of X_t
        if mode == "rgb_array":
            return voltage_profile_rgb(self.net, vm, hour)
        return hour_text(self.net, vm, {k: float(v[row]) for k, v in self.last.items()}, hour)


def resolve_scenario(scenario: str | Path | Scenario) -> Scenario:
    """A Scenario, a scenario file, a shipped scenario's name (``year_33``) or a network's
    (``ieee33``: :data:`NETWORK_SCENARIOS`), as a Scenario."""
    if isinstance(scenario, Scenario):
        return scenario
    name = str(scenario)
    if name in NETWORK_SCENARIOS and not Path(name).is_file():
        name = NETWORK_SCENARIOS[name]
    try:
        path = find_scenario(name)
    except ScenarioError as exc:
        raise ScenarioError([f"{p}; or a network: {', '.join(NETWORK_SCENARIOS)}"
                             for p in exc.problems]) from None
    return load_scenario(path)


class TwinEnv(gym.Env):
    """One scenario of the twin, an hour per step (see the module docstring).

    ``scenario``: a scenario, its file, a shipped scenario's name or a network's
    (:func:`resolve_scenario`). ``observation``: ``"windows"`` (the full windows)
    or ``"compact"`` (X of the last ``recent_hours`` hours and Z_t as one vector,
    :class:`twin.envobs.CompactView`; its warm-up is those hours only).
    ``render_mode``: ``"rgb_array"`` (the voltage profile of the last solved hour)
    or ``"ansi"`` (that hour as text), :mod:`twin.render`.
    ``reset(options={"start_hour": h})`` starts the episode at hour ``h`` of the
    year (the weather seed is drawn as without it).
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4}
    action_space: spaces.Box                 # gymnasium declares a Space; this one is a Box

    def __init__(self, scenario: str | Path | Scenario = "year_33", *,
                 episode_hours: int = 128, grains: tuple[int, int, int] = (32, 16, 4),
                 n_d: int = 24, action_mode: str = "q", observation: str = "windows",
                 recent_hours: int = 1, render_mode: str | None = None) -> None:
        self.scenario = resolve_scenario(scenario)
        self.action_mode = check_action_mode(action_mode)
        if episode_hours < 1:
            raise ValueError(f"episode_hours must be >= 1, got {episode_hours}")
        self.episode_hours = int(episode_hours)
        lengths = tuple(int(g) for g in grains)
        if len(lengths) != 3 or min(lengths) < 1:
            raise ValueError(f"grains must be three lengths >= 1 (T_r, T_d, T_w), got {grains}")
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {', '.join(map(repr, OBSERVATIONS))}, "
                             f"got {observation!r}")
        if observation == "windows" and recent_hours != 1:
            raise ValueError("recent_hours sets the compact observation (observation='compact'); "
                             "the windows' recent length is grains[0]")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be None or one of {', '.join(map(repr, RENDER_MODES))}"
                             f", got {render_mode!r}")
        self.render_mode = render_mode
        self.observation = observation
        self.grains = lengths          # three, after the check (a type checker sees it too)
        self.n_d = int(n_d)
        self.offsets = window_offsets(self.grains, n_d)
        probe = build(self.scenario, seeds=[0], controller="twin.env:ExternalController",
                      controller_params={})
        self.net = probe.net
        f, g = node_feature_size(self.net), self.net.n_gen
        self.n_features = f
        self.view: WindowsView | CompactView = (
            WindowsView(self.net, f, self.offsets) if observation == "windows"
            else CompactView(self.net, f, recent_hours))
        self.lookback = self.view.lookback
        """Hours of history the observation reaches back (504 for the windows)."""
        if self.lookback + 1 + self.episode_hours > HOURS_PER_YEAR:
            raise ValueError(f"{self.lookback} h of history and {self.episode_hours} h of "
                             f"episode do not fit in a year")
        self.action_space = spaces.Box(-1.0, 1.0, (2 * g,), dtype=np.float32)
        self.observation_space = self.view.space
        self._cohort: _Cohort | None = None

    @property
    def start_hours(self) -> tuple[int, int]:
        """The first and last hour an episode can start at (room for the history and the episode)."""
        return self.lookback + 1, HOURS_PER_YEAR - self.episode_hours

    def draw_episode(self, rng: np.random.Generator) -> tuple[int, int]:
        """An episode's start hour (room for the weekly history before it) and weather seed."""
        lo, hi = self.start_hours
        start = int(rng.integers(lo, hi + 1))
        return start, int(rng.integers(0, 2 ** 31))

    def start_option(self, options: dict[str, Any] | None) -> int | None:
        """The start hour ``reset``'s ``options`` ask for, checked; None if they ask for none."""
        if not options:
            return None
        unknown = [k for k in options if k not in RESET_OPTIONS]
        if unknown:
            raise ValueError(f"unknown reset option(s) {', '.join(map(repr, unknown))}; "
                             f"the options are: {', '.join(RESET_OPTIONS)}")
        h = options.get("start_hour")
        if h is None:
            return None
        lo, hi = self.start_hours
        if isinstance(h, bool) or not isinstance(h, (int, np.integer)) or not lo <= h <= hi:
            raise ValueError(f"options['start_hour'] must be a whole hour in [{lo}, {hi}] (the "
                             f"{self.lookback} h of history before it and the {self.episode_hours} h "
                             f"of the episode must fit in the year), got {h!r}")
        return int(h)

    # -- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        asked = self.start_option(options)
        start, weather = self.draw_episode(self.np_random)
        start = start if asked is None else asked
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

    def render(self):
        """The last solved hour as ``render_mode`` asks: an (H, W, 3) uint8 image or a str."""
        if self.render_mode is None:
            gym.logger.warn("render() without a render_mode: make the environment with "
                            f"render_mode one of {', '.join(RENDER_MODES)}")
            return None
        if self._cohort is None:
            raise RuntimeError("call reset() before render()")
        return self._cohort.render(0, self.render_mode, self.start_hour + self.t - 1)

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
    ``num_envs`` rows. ``reset(seed=s)`` seeds sub-environment i with ``s + i``,
    so its episodes are those of ``TwinEnv.reset(seed=s + i)`` and the ones that
    follow from that generator. ``info`` holds each hour's metrics,
    ``start_hour`` and ``weather_seed`` as (num_envs,) arrays.

    ``autoreset_mode`` (Gymnasium's): ``NEXT_STEP`` (the default) restarts the
    sub-environments that ended on the step after: that step ignores their
    action and returns the new episode's first observation with reward 0.
    ``SAME_STEP`` restarts them at once: the step returns the new episode's
    first observation, the last one of the ended episode in ``info["final_obs"]``
    (an object array, None in the rows that go on; ``info["_final_obs"]`` marks
    the rows), that episode's ``start_hour`` and ``weather_seed`` in
    ``info["final_info"]``; the step's metrics are in ``info`` for every row
    (SB3's convention, :mod:`twin.sb3`). Sub-environments that end together
    restart together in a new cohort, and a cohort whose rows have all ended is
    dropped. ``max_episode_steps`` truncates episodes sooner than
    ``episode_hours``. The other arguments are :class:`TwinEnv`'s; ``render()``
    gives a tuple of every row's picture.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 4,
                "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}
    single_action_space: spaces.Box          # gymnasium declares a Space; this one is a Box

    def __init__(self, scenario: str | Path | Scenario = "year_33",
                 num_envs: int = 8, *, episode_hours: int = 128,
                 grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24,
                 action_mode: str = "q", observation: str = "windows", recent_hours: int = 1,
                 render_mode: str | None = None,
                 autoreset_mode: gym.vector.AutoresetMode | str = gym.vector.AutoresetMode.NEXT_STEP,
                 max_episode_steps: int | None = None) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        modes = (gym.vector.AutoresetMode.NEXT_STEP, gym.vector.AutoresetMode.SAME_STEP)
        mode = next((m for m in modes if autoreset_mode in (m, m.value)), None)
        if mode is None:
            raise ValueError(f"autoreset_mode must be one of {', '.join(m.value for m in modes)}, "
                             f"got {autoreset_mode!r}")
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.single = TwinEnv(scenario, episode_hours=episode_hours, grains=grains, n_d=n_d,
                              action_mode=action_mode, observation=observation,
                              recent_hours=recent_hours, render_mode=render_mode)
        self.render_mode = render_mode
        self.num_envs = int(num_envs)
        self.single_observation_space = self.single.observation_space
        self.single_action_space = self.single.action_space
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space,
                                                              self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.net, self.episode_hours = self.single.net, self.single.episode_hours
        self.max_episode_steps = self.episode_hours if max_episode_steps is None else min(
            self.episode_hours, int(max_episode_steps))
        """Where episodes are truncated: ``episode_hours``, or Gymnasium's time limit if sooner
        (``make_vec`` hands over the spec's)."""
        self._rngs: list[np.random.Generator] = []
        self._where: list[tuple[_Cohort, int]] = []
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._start = np.zeros(self.num_envs, dtype=np.int64)
        self._weather = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """``options={"start_hour": h}`` starts every sub-environment's first episode at ``h``."""
        super().reset(seed=seed)
        asked = self.single.start_option(options)
        if seed is None:
            seeds = [int(x) for x in self.np_random.integers(0, 2 ** 31, self.num_envs)]
        else:
            seeds = [int(seed) + i for i in range(self.num_envs)]
        self._rngs = [gym.utils.seeding.np_random(s)[0] for s in seeds]
        self._where = [None] * self.num_envs            # type: ignore[list-item]
        self._start_episodes(np.arange(self.num_envs), asked)
        return self._observations(), self._info({})

    def step(self, actions):
        if not self._rngs:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=float).reshape(self.num_envs, -1)
        if a.shape[1] != self.single_action_space.shape[0]:
            raise ValueError(f"actions have {a.shape[1]} entries per environment; expected "
                             f"{self.single_action_space.shape[0]} (p and "
                             f"{self.single.action_mode} of each unit)")
        restart = np.flatnonzero(self._ended)             # none in SAME_STEP mode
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
        truncated[live] = (self._t[live] >= self.max_episode_steps) & ~terminated[live]
        if restart.size:
            self._start_episodes(restart)
        self._ended[:] = terminated | truncated
        if self.autoreset_mode is gym.vector.AutoresetMode.NEXT_STEP or not self._ended.any():
            return self._observations(), rewards, terminated, truncated, self._info(metrics)
        mask = self._ended.copy()
        ended = np.flatnonzero(mask)
        final_obs = np.full(self.num_envs, None, dtype=object)
        for i in ended:
            final_obs[i] = self._where[i][0].observation(self._where[i][1])
        final_info = self._info({})
        self._start_episodes(ended)
        info = {**self._info(metrics), "final_obs": final_obs, "_final_obs": mask,
                "final_info": final_info}
        return self._observations(), rewards, terminated, truncated, info

    def render(self):
        """Every row's last solved hour as ``render_mode`` asks, a tuple (None without a mode)."""
        if self.render_mode is None:
            gym.logger.warn("render() without a render_mode: make the environment with "
                            f"render_mode one of {', '.join(RENDER_MODES)}")
            return None
        if not self._rngs:
            raise RuntimeError("call reset() before render()")
        return tuple(c.render(j, self.render_mode, int(self._start[i] + self._t[i] - 1))
                     for i, (c, j) in enumerate(self._where))

    # -- pieces ---------------------------------------------------------------------------
    @property
    def start_hours(self) -> np.ndarray:
        """(num_envs,) the start hour of each sub-environment's episode."""
        return self._start.copy()

    @property
    def weather_seeds(self) -> np.ndarray:
        """(num_envs,) the weather seed of each sub-environment's episode."""
        return self._weather.copy()

    def _start_episodes(self, rows: np.ndarray, start_hour: int | None = None) -> None:
        draws = [self.single.draw_episode(self._rngs[i]) for i in rows]
        if start_hour is not None:
            draws = [(start_hour, w) for _, w in draws]
        cohort = _Cohort(self.single, [d[0] for d in draws], [d[1] for d in draws])
        for j, (i, (start, weather)) in enumerate(zip(rows, draws)):
            self._where[i] = (cohort, j)
            self._start[i], self._weather[i] = start, weather
        self._t[rows] = 0
        self._ended[rows] = False

    def _observations(self):
        space = self.single_observation_space
        out = gym.vector.utils.create_empty_array(space, self.num_envs)
        assert out is not None                         # a Box or a Dict of Boxes
        return gym.vector.utils.concatenate(space, [c.observation(j) for c, j in self._where], out)

    def _info(self, metrics: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {**metrics, "start_hour": self._start.copy(), "weather_seed": self._weather.copy()}

    def history(self, i: int) -> np.ndarray:
        """Sub-environment ``i``'s node features so far, (hours, N, F'): its history, then its episode."""
        cohort, j = self._where[i]
        return cohort.hist[j, :cohort.filled]
