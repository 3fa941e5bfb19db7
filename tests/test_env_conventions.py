"""The environment keeps Gymnasium's conventions: registration, spec, render modes, reset options,
the compact observation and same-step autoreset."""

from __future__ import annotations

import inspect
import subprocess
import sys
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from twin.env import ENV_ID, NETWORK_SCENARIOS, TwinEnv, TwinVectorEnv, resolve_scenario  # noqa: E402
from twin.features import hour_features  # noqa: E402
from twin.scenario import ScenarioError, shipped_scenarios  # noqa: E402


@pytest.fixture(scope="module")
def compact():
    return TwinEnv("year_33", episode_hours=8, observation="compact", render_mode="ansi")


def _python(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_import_twin_registers_the_env_and_imports_no_gymnasium():
    # twin first: gymnasium is not imported with it, and registers twin's env when it is
    out = _python("import sys, twin\n"
                  "print(sorted(m for m in ('gymnasium', 'numpy', 'torch') if m in sys.modules))\n"
                  "import gymnasium\n"
                  "print(gymnasium.spec('twin/Grid-v0').entry_point)")
    heavy, entry = out.splitlines()
    assert heavy == "[]" and entry == "twin.env:TwinEnv"
    # gymnasium first
    assert _python("import gymnasium, twin\nprint('twin/Grid-v0' in gymnasium.registry)").strip() \
        == "True"


def test_the_registered_env_is_made_from_another_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    spec = gym.spec(ENV_ID)
    assert spec.max_episode_steps == inspect.signature(TwinEnv).parameters["episode_hours"].default
    for scenario in ({}, {"scenario": "ieee33"}):        # the default, year_33; a network's name
        env = gym.make(ENV_ID, observation="compact", episode_hours=4, **scenario)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (408,) and env.observation_space.contains(obs)
        assert env.unwrapped.scenario.name == "year_33"
        env.close()
    assert not list(tmp_path.iterdir())


def test_a_network_name_stands_for_its_shipped_year_scenario():
    from twin.safeyaml import load_yaml

    shipped = shipped_scenarios()
    for network, name in NETWORK_SCENARIOS.items():
        assert load_yaml(shipped[name])["network"] == network
    assert resolve_scenario("ieee33").name == "year_33"
    with pytest.raises(ScenarioError, match="or a network: ieee33, ieee69, ieee118"):
        resolve_scenario("ieee34")


def test_reset_starts_at_the_hour_asked_and_refuses_what_it_cannot(compact):
    _, drawn = compact.reset(seed=3)
    obs, info = compact.reset(seed=3, options={"start_hour": 1000})
    assert info == {"start_hour": 1000, "weather_seed": drawn["weather_seed"]}
    hour = compact.view.unpack(obs)["hour"]
    np.testing.assert_allclose(hour[0, -2:], [np.sin(2 * np.pi * 16 / 24), np.cos(2 * np.pi * 16 / 24)],
                               atol=1e-6)                       # hour 1000 is 16:00
    assert compact.twin.components["controller"].observe(compact.twin.scheduler.now_h) \
        .hour_of_year[0] == 1000
    with pytest.raises(ValueError, match=r"whole hour in \[1, 8752\].*got 0"):
        compact.reset(options={"start_hour": 0})
    with pytest.raises(ValueError, match=r"\[1, 8752\].*got 8753"):
        compact.reset(options={"start_hour": 8753})
    with pytest.raises(ValueError, match="got 12.5"):
        compact.reset(options={"start_hour": 12.5})
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) 'hour'; the options are: start_hour"):
        compact.reset(options={"hour": 12})


def test_the_windows_leave_room_for_their_history():
    env = TwinEnv("year_33", episode_hours=8)
    with pytest.raises(ValueError, match=r"\[505, 8752\] \(the 504 h of history"):
        env.reset(options={"start_hour": 504})


def test_the_compact_observation_is_x_t_and_z_t_bit_for_bit(compact):
    obs, _ = compact.reset(seed=1)
    for _ in range(3):
        before = compact.view.unpack(obs)
        obs, *_ = compact.step(np.zeros(compact.action_space.shape))
        acted_on = compact.twin.components["controller"].last_observation
        np.testing.assert_array_equal(before["hour"],
                                      hour_features(compact.net, acted_on)[0].astype(np.float32))
    np.testing.assert_array_equal(compact.view.unpack(obs)["recent"][..., -1], compact.history[-1])
    assert compact.lookback == 0 and len(compact.history) == 1 + 3       # one warm-up hour
    deeper = TwinEnv("year_33", episode_hours=8, observation="compact", recent_hours=3)
    obs, _ = deeper.reset(seed=1)
    assert obs.shape == (3 * 196 + 212,)
    np.testing.assert_array_equal(deeper.view.unpack(obs)["recent"],
                                  deeper.history[-3:].transpose(1, 2, 0))
    with pytest.raises(ValueError, match="recent_hours sets the compact observation"):
        TwinEnv("year_33", recent_hours=3)
    with pytest.raises(ValueError, match="observation must be one of 'windows', 'compact'"):
        TwinEnv("year_33", observation="flat")


def test_render_modes(compact):
    assert set(TwinEnv.metadata["render_modes"]) == {"rgb_array", "ansi"}
    assert TwinEnv.metadata["render_fps"] > 0
    _, info = compact.reset(seed=2)
    text = compact.render()
    vm = compact.history[-1][:, 0]
    low = 1 + int(np.argmin(vm[1:]))                       # a load bus, numbered from 1
    assert text.startswith(f"hour {info['start_hour'] - 1} ")
    assert f"{vm[low]:.4f} p.u. at bus {compact.net.bus_id[low]} .." in text
    assert "penalties: " in text
    env = TwinEnv("year_33", episode_hours=8, observation="compact", render_mode="rgb_array")
    env.reset(seed=2)
    image = env.render()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 10            # drawn, not blank
    quiet = TwinEnv("year_33", episode_hours=8, observation="compact")
    quiet.reset(seed=2)
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert quiet.render() is None
    with pytest.raises(ValueError, match="render_mode must be None or one of 'rgb_array', 'ansi'"):
        TwinEnv("year_33", render_mode="human")


def test_gymnasiums_checker_passes_without_warnings_on_the_compact_mode():
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID, observation="compact", episode_hours=8, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)


def test_same_step_autoreset_is_next_step_without_the_extra_step():
    kw = dict(episode_hours=3, observation="compact")
    nxt = TwinVectorEnv("year_33", 2, **kw)
    same = TwinVectorEnv("year_33", 2, autoreset_mode="SameStep", **kw)
    assert same.metadata["autoreset_mode"] is gym.vector.AutoresetMode.SAME_STEP
    assert nxt.metadata["autoreset_mode"] is gym.vector.AutoresetMode.NEXT_STEP
    nxt.reset(seed=5)
    same.reset(seed=5)
    acts = np.random.default_rng(0).uniform(-1, 1, (3, 2, nxt.single_action_space.shape[0]))
    for a in acts:
        o_n, r_n, te_n, tr_n, i_n = nxt.step(a)
        o_s, r_s, te_s, tr_s, i_s = same.step(a)
        np.testing.assert_array_equal(r_n, r_s)
    assert tr_s.all() and i_s["_final_obs"].all()
    for i in range(2):
        np.testing.assert_array_equal(i_s["final_obs"][i], o_n[i])
    np.testing.assert_array_equal(i_s["final_info"]["start_hour"], i_n["start_hour"])
    o_n, r_n, *_ , i_n = nxt.step(acts[0])                     # next-step mode: its reset step
    np.testing.assert_array_equal(o_s, o_n)
    np.testing.assert_array_equal(i_s["start_hour"], i_n["start_hour"])
    with pytest.raises(ValueError, match="autoreset_mode must be one of NextStep, SameStep"):
        TwinVectorEnv("year_33", 2, autoreset_mode="Disabled", **kw)


def test_vector_reset_starts_every_row_at_the_hour_asked():
    vec = TwinVectorEnv("year_33", 2, episode_hours=3, observation="compact", render_mode="ansi")
    _, info = vec.reset(seed=0, options={"start_hour": 2000})
    assert list(info["start_hour"]) == [2000, 2000] and info["weather_seed"][0] != info["weather_seed"][1]
    frames = vec.render()
    assert len(frames) == 2 and all(f.startswith("hour 1999 ") for f in frames)
