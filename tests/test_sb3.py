"""Stable-Baselines3 on the twin: its checker, PPO and SAC with their defaults on the compact
observation, through one environment and through the batched twin's VecEnv adapter."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.buffers import ReplayBuffer  # noqa: E402
from stable_baselines3.common.env_checker import check_env  # noqa: E402

from twin.env import TwinEnv, TwinVectorEnv  # noqa: E402
from twin.sb3 import TwinSB3VecEnv  # noqa: E402

COMPACT = dict(observation="compact", episode_hours=48)


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                     # tiny networks: threads only contend
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def env():
    return TwinEnv("year_33", **COMPACT)


def test_sb3s_checker_passes_without_warnings_on_the_compact_mode(env):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)


def test_sacs_default_buffer_fits_in_a_few_gib(env):
    """SAC's default buffer, 1e6 transitions of two observations each (numpy allocates lazily:
    nothing is touched here)."""
    buf = ReplayBuffer(1_000_000, env.observation_space, env.action_space, device="cpu")
    nbytes = sum(a.nbytes for a in (buf.observations, buf.next_observations, buf.actions,
                                    buf.rewards, buf.dones, buf.timeouts))
    assert env.observation_space.shape == (408,)
    assert 3.0e9 < nbytes < 3.5e9                 # 3.4 GB: 2 x 408 floats + 24 actions + 3


def _parameters(model) -> np.ndarray:
    return torch.cat([p.detach().flatten() for p in model.policy.parameters()]).numpy().copy()


@pytest.mark.parametrize("algo, through", [("PPO", "env"), ("PPO", "vec"), ("SAC", "env"),
                                           ("SAC", "vec")])
def test_ppo_and_sac_with_their_defaults_train_on_the_compact_mode(env, algo, through):
    """Default arguments but PPO's n_steps (2048 would be 2048 steps per rollout): a rollout of
    256 steps in all. SAC's defaults as they are: 100 steps before learning, then one gradient
    step per step (per step of all the sub-environments): 100 gradient steps in 200 steps alone,
    in 300 through two sub-environments."""
    venv = env if through == "env" else TwinSB3VecEnv("year_33", 2, **COMPACT)
    if algo == "PPO":
        model = PPO("MlpPolicy", venv, n_steps=256 if through == "env" else 128, seed=0)
    else:
        model = SAC("MlpPolicy", venv, seed=0)
    before = _parameters(model)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.learn(256 if algo == "PPO" else 200 if through == "env" else 300)
    assert model.num_timesteps >= 200 and model._n_updates > 0
    assert not np.array_equal(before, _parameters(model))
    if through == "vec":
        assert model.get_env() is venv                # SB3 took the adapter as it is


def test_the_adapter_keeps_sb3s_conventions():
    venv = TwinSB3VecEnv("year_33", 3, observation="compact", episode_hours=2)
    vec = TwinVectorEnv("year_33", 3, observation="compact", episode_hours=2)
    assert venv.seed(7) == [7, 8, 9]
    obs = venv.reset()
    first, info = vec.reset(seed=7)                   # SB3's seed + i is TwinVectorEnv's
    np.testing.assert_array_equal(obs, first)
    assert [i["start_hour"] for i in venv.reset_infos] == list(info["start_hour"])
    assert venv.get_attr("start_hour") == list(info["start_hour"])
    assert venv.get_attr("episode_hours", indices=[1]) == [2]
    a = np.zeros((3, venv.action_space.shape[0]), dtype=np.float32)
    obs, rewards, dones, infos = venv.step(a)
    assert not dones.any() and rewards.dtype == np.float32 and "terminal_observation" not in infos[0]
    last, *_ = vec.step(a)
    after, *_ = vec.step(a)
    obs, rewards, dones, infos = venv.step(a)
    assert dones.all()
    for i in range(3):                                # ended and restarted in the same step
        np.testing.assert_array_equal(infos[i]["terminal_observation"], after[i])
        assert infos[i]["TimeLimit.truncated"] is True
        assert infos[i]["start_hour"] == info["start_hour"][i]
        assert isinstance(infos[i]["reward"], float) and infos[i]["reward"] == rewards[i]
    assert venv.get_attr("start_hour") != list(info["start_hour"])
    np.testing.assert_array_equal(obs[0], venv.vec._where[0][0].observation(venv.vec._where[0][1]))
    assert [h.shape[0] for h in venv.env_method("history", indices=[0, 2])] == [1, 1]
    assert venv.env_is_wrapped(object) == [False] * 3
    with pytest.raises(ValueError, match="share one configuration"):
        venv.set_attr("episode_hours", 4, indices=[0])
    with pytest.raises(AttributeError, match="history, render per row, not 'step'"):
        venv.env_method("step")
    venv.set_options({"start_hour": 3000})
    venv.reset()
    assert venv.get_attr("start_hour") == [3000] * 3
    with pytest.raises(ValueError, match="SameStep"):
        TwinSB3VecEnv(vec)


def test_ppo_through_the_adapter_trains_the_same_twice():
    """SB3's seed reaches the twin: the same seed, the same episodes and the same policy."""
    def trained() -> np.ndarray:
        venv = TwinSB3VecEnv("year_33", 2, **COMPACT)
        model = PPO("MlpPolicy", venv, n_steps=64, seed=3)
        model.learn(128)
        return _parameters(model)

    np.testing.assert_array_equal(trained(), trained())
