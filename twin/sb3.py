"""The batched twin as a Stable-Baselines3 ``VecEnv``: :class:`TwinSB3VecEnv`.

SB3 steps its vectorised environments with its own API, not Gymnasium's:
``reset()`` returns the observations alone (the seeds and options of
``seed()``/``set_options()`` apply to it), ``step_async``/``step_wait`` return
``(obs, rewards, dones, infos)`` with ``infos`` a list of one dict per
sub-environment, and a sub-environment that ends restarts in the same step:
its observation is the new episode's first, its info holds the ended one's
last in ``terminal_observation`` and ``TimeLimit.truncated`` (the end of the
hours, not a diverged power flow). :class:`TwinSB3VecEnv` runs a
:class:`twin.env.TwinVectorEnv` in ``SAME_STEP`` autoreset mode and speaks that
API, so SB3's algorithms use the batched twin (one power flow per hour for all
sub-environments)::

    from stable_baselines3 import PPO
    from twin.sb3 import TwinSB3VecEnv

    venv = TwinSB3VecEnv("year_33", num_envs=4, observation="compact")
    PPO("MlpPolicy", venv, seed=0).learn(10_000)

The sub-environments share one configuration: :meth:`get_attr` reads it (and
the per-row ``start_hour`` and ``weather_seed``), :meth:`set_attr` sets it for
all rows at once, and :meth:`env_method` calls the row methods of
:data:`ROW_METHODS`. This module imports Stable-Baselines3; nothing else of twin does.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import (VecEnv, VecEnvIndices, VecEnvObs,
                                                           VecEnvStepReturn)

from twin.env import TwinVectorEnv
from twin.scenario import Scenario

__all__ = ["TwinSB3VecEnv", "ROW_METHODS"]

ROW_METHODS = ("history", "render")
"""What :meth:`TwinSB3VecEnv.env_method` calls, per row: the row's node features so far
(:meth:`TwinVectorEnv.history`) and its picture of the last solved hour."""

_ROW_ATTRS = {"start_hour": "start_hours", "weather_seed": "weather_seeds"}


class TwinSB3VecEnv(VecEnv):
    """``num_envs`` episodes of the twin through one :class:`TwinVectorEnv`, as SB3's ``VecEnv``.

    ``scenario`` and the keyword arguments are :class:`TwinVectorEnv`'s (``observation="compact"``
    is the one SB3's default MLP policies take); or pass a TwinVectorEnv built in
    ``SAME_STEP`` autoreset mode as ``scenario``.
    """

    def __init__(self, scenario: str | Path | Scenario | TwinVectorEnv = "year_33",
                 num_envs: int = 4, **env_kwargs: Any) -> None:
        same_step = gym.vector.AutoresetMode.SAME_STEP
        if isinstance(scenario, TwinVectorEnv):
            if env_kwargs or scenario.autoreset_mode is not same_step:
                raise ValueError("a TwinVectorEnv handed to TwinSB3VecEnv must be built with "
                                 "autoreset_mode='SameStep' and comes without other arguments")
            self.vec = scenario
        else:
            self.vec = TwinVectorEnv(scenario, num_envs, autoreset_mode=same_step, **env_kwargs)
        self._actions: np.ndarray | None = None
        super().__init__(self.vec.num_envs, self.vec.single_observation_space,
                         self.vec.single_action_space)

    def reset(self) -> VecEnvObs:
        seed = self._seeds[0]              # SB3's seed(s) gives row i s + i: TwinVectorEnv's rule
        options = self._options[0]
        if any(o != options for o in self._options):
            raise ValueError("the sub-environments share one start: set_options() takes one "
                             f"dict for all of them, got {self._options}")
        obs, info = self.vec.reset(seed=seed, options=options or None)
        self.reset_infos = [self._row_info(info, i) for i in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        obs, rewards, terminated, truncated, info = self.vec.step(self._actions)
        self._actions = None
        infos = [self._row_info(info, i) for i in range(self.num_envs)]
        ended = info.get("_final_obs", np.zeros(self.num_envs, dtype=bool))
        for i in np.flatnonzero(ended):
            infos[i]["terminal_observation"] = info["final_obs"][i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            for key in ("start_hour", "weather_seed"):          # the ended episode's
                infos[i][key] = int(info["final_info"][key][i])
        return obs, rewards.astype(np.float32), terminated | truncated, infos

    def close(self) -> None:
        self.vec.close()

    # -- the sub-environments ------------------------------------------------------------
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        rows = list(self._get_indices(indices))
        if attr_name in _ROW_ATTRS:
            values = getattr(self.vec, _ROW_ATTRS[attr_name])
            return [int(values[i]) for i in rows]
        value = getattr(self.vec.single, attr_name)       # the shared configuration
        return [value for _ in rows]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if sorted(self._get_indices(indices)) != list(range(self.num_envs)):
            raise ValueError(f"the sub-environments share one configuration: set {attr_name!r} "
                             "for all of them (indices=None)")
        setattr(self.vec.single, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        rows = list(self._get_indices(indices))
        if method_name == "history":
            return [self.vec.history(i, *method_args, **method_kwargs) for i in rows]
        if method_name == "render":
            frames = self.vec.render()
            return [None if frames is None else frames[i] for i in rows]
        raise AttributeError(f"TwinSB3VecEnv calls {', '.join(ROW_METHODS)} per row, "
                             f"not {method_name!r}")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            warnings.warn(f"the render_mode is {self.render_mode!r}, not 'rgb_array': no images")
            return [None for _ in range(self.num_envs)]
        return list(self.vec.render() or ())

    def _row_info(self, info: dict[str, Any], i: int) -> dict[str, Any]:
        """Row ``i``'s entries of the vector info (its metrics, start hour and weather seed)."""
        return {k: (v[i].item() if isinstance(v[i], np.generic) else v[i])
                for k, v in info.items()
                if isinstance(v, np.ndarray) and not k.startswith("_") and k != "final_obs"}
