"""The Gymnasium environment over the twin, and the node features it observes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from twin.env import ENV_ID, TwinEnv, history_lookback, window_offsets  # noqa: E402
from twin.features import incidence, node_feature_size, node_features  # noqa: E402
from twin.grid import load_case, solve  # noqa: E402
from twin.scenario import ModelSpec, load_scenario  # noqa: E402

SCENARIOS = Path(__file__).parents[1] / "scenarios"


@pytest.fixture(scope="module")
def env():
    return TwinEnv(SCENARIOS / "year_33.yaml", episode_hours=24)


def test_feature_size_and_branch_flows_leave_the_bus():
    for case, size in (("ieee33", 10), ("ieee69", 12), ("ieee118", 12)):
        assert node_feature_size(load_case(case)) == size
    net = load_case("ieee33")
    res = solve(net)
    x = node_features(net, vm_pu=res.vm_pu[None], va_rad=res.va_rad[None],
                      p_load_mw=net.p_load_mw[None], q_load_mvar=net.q_load_mvar[None],
                      branch_p_mw=res.p_from_mw[None], branch_q_mvar=res.q_from_mvar[None])[0]
    branch, sign = incidence(net)
    np.testing.assert_allclose(x[:, 0], res.vm_pu)
    np.testing.assert_allclose(x[:, 2], net.p_load_mw / net.base_mva)
    # the substation exports into the feeder: its single branch's flow leaves it (+)
    assert x[net.slack, 4] > 0 and sign[net.slack, 0] == 1
    # a leaf bus (one branch, its to end) receives: the flow seen from it is negative and
    # covers its load; its padding is zero
    leaf = int(np.flatnonzero((branch >= 0).sum(axis=1) == 1)[-1])
    assert sign[leaf, 0] == -1 and x[leaf, 4] < 0
    assert -x[leaf, 4] == pytest.approx(net.p_load_mw[leaf] / net.base_mva, rel=0.05)
    assert np.all(x[leaf, 6:] == 0)


def test_env_passes_gymnasiums_checker_and_is_registered(env):
    from gymnasium.utils.env_checker import check_env
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # unbounded feature boxes: on purpose
        check_env(env, skip_render_check=True)
    assert ENV_ID in gym.registry
    made = gym.make(ENV_ID, scenario=str(SCENARIOS / "short_33.yaml"), episode_hours=4)
    obs, _ = made.reset(seed=0)
    assert obs["recent"].shape == (33, 10, 32)
    made.close()


def test_same_seed_same_episode(env):
    def episode(seed):
        obs, info = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        out = [obs["recent"].copy()]
        rewards = []
        for _ in range(6):
            obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
            out.append(obs["weekly"].copy())
            rewards.append(r)
        return info, out, rewards
    a, b, c = episode(3), episode(3), episode(4)
    assert a[0] == b[0] and a[0] != c[0]
    for x, y in zip(a[1], b[1]):
        np.testing.assert_array_equal(x, y)
    assert a[2] == b[2]


def test_windows_are_the_history_at_the_papers_offsets(env):
    assert history_lookback() == 504
    rec, day, week = window_offsets()
    assert list(rec[-3:]) == [2, 1, 0] and list(day[:2]) == [360, 336] and list(week) == [504, 336,
                                                                                          168, 0]
    obs, _ = env.reset(seed=1)
    for _ in range(3):
        obs, *_ = env.step(np.zeros(env.action_space.shape))
    h = env.history
    now = len(h) - 1
    assert now == 505 + 3 - 1
    for name, off in zip(("recent", "daily", "weekly"), (rec, day, week)):
        np.testing.assert_array_equal(obs[name], h[now - off].transpose(1, 2, 0))
    # X_t is the grid just solved: its voltages are what the twin recorded
    np.testing.assert_allclose(obs["recent"][:, 0, -1],
                               env.twin.components["grid"].outputs()["vm_pu"][0], rtol=1e-6)


def test_actions_map_onto_the_hours_bounds():
    env = TwinEnv(SCENARIOS / "year_33.yaml", episode_hours=24, action_mode="v")
    env.reset(seed=2)
    g = env.net.n_gen
    stage = env.twin.components["controller"]
    for a_p, a_v in ((-1.0, -1.0), (1.0, 1.0), (0.0, 0.0)):
        env.step(np.concatenate([np.full(g, a_p), np.full(g, a_v)]))
        obs = stage.last_observation
        out = stage.outputs()
        assert out["n_clipped"][0] == 0
        u_p, u_v = (a_p + 1) / 2, (a_v + 1) / 2
        np.testing.assert_allclose(out["gen_p_mw"][0], obs.p_lo_mw[0] + u_p * (obs.p_hi_mw[0]
                                                                              - obs.p_lo_mw[0]))
        gens = env.net.gens
        np.testing.assert_allclose(out["gen_vm_pu"][0], gens.vm_min_pu
                                   + u_v * (gens.vm_max_pu - gens.vm_min_pu))
    with pytest.raises(ValueError, match="expected"):
        env.step(np.zeros(3))


def test_q_actions_map_onto_each_units_capability(env):
    """The default action mode: the second half sets each unit's q inside its window at the
    output it has, and the grid's power flow puts out exactly that q."""
    assert env.action_mode == "q"
    env.reset(seed=2)
    g = env.net.n_gen
    rng = np.random.default_rng(0)
    for a_q in (np.full(g, -0.5), np.zeros(g), rng.uniform(-0.6, 0.6, g)):
        env.step(np.concatenate([np.ones(g), a_q]))
        grid = env.twin.components["grid"].outputs()
        p, on = grid["gen_p_mw"][0], grid["gen_in_service"][0]
        lo, hi = env.net.gens.q_limits_mvar(p)
        want = lo + (a_q + 1) / 2 * (hi - lo)
        np.testing.assert_allclose(grid["gen_q_mvar"][0][on], want[on], atol=1e-6)
        assert not grid["gen_q_violation"][0].any()


def test_the_reward_is_the_twins_and_a_diverged_hour_ends_the_episode():
    sc = load_scenario(SCENARIOS / "year_33.yaml").replace(load=ModelSpec("rts79",
                                                                          {"peak_scale": 6.0}))
    env = TwinEnv(sc, episode_hours=48, action_mode="v")
    env.reset(seed=0)
    ended = False
    for _ in range(48):
        _, r, term, trunc, info = env.step(np.ones(env.action_space.shape))
        assert r == info["reward"]
        if term:
            ended = True
            assert info["power_balance"] == 1.0 and r <= -10 + 1e-9 + info["r_rer"] + \
                info["r_gen"]
            break
        assert not trunc or _ == 47
    assert ended, "six times the peak load should collapse the feeder's voltage"


# -- the vectorized form -------------------------------------------------------------------------
def test_vector_env_rows_are_the_single_envs_episodes():
    from twin.env import TwinVectorEnv

    vec = TwinVectorEnv(SCENARIOS / "year_33.yaml", 3, episode_hours=5)
    single = TwinEnv(SCENARIOS / "year_33.yaml", episode_hours=5)
    obs, info = vec.reset(seed=11)
    assert vec.observation_space.contains(obs)
    acts = np.random.default_rng(3).uniform(-1, 1, (5, 3, single.action_space.shape[0]))
    for i in range(3):                       # row i is TwinEnv.reset(seed=11 + i), bit for bit
        o, first = single.reset(seed=11 + i)
        assert first["start_hour"] == info["start_hour"][i]
        np.testing.assert_array_equal(o["weekly"], obs["weekly"][i])
    vec_steps = [vec.step(a) for a in acts]
    for i in range(3):
        single.reset(seed=11 + i)
        for k in range(5):
            o, r, term, trunc, inf = single.step(acts[k, i])
            vo, vr, vterm, vtrunc, vinf = vec_steps[k]
            assert r == vr[i] and term == vterm[i] and trunc == vtrunc[i]
            assert inf["j_vol"] == vinf["j_vol"][i]
            np.testing.assert_array_equal(o["recent"], vo["recent"][i])
    assert vec_steps[-1][3].all()            # every row truncated at its fifth hour
    # next-step autoreset: the following step starts new episodes, reward 0, not ended
    o, r, term, trunc, inf = vec.step(acts[0])
    assert (r == 0).all() and not term.any() and not trunc.any()
    assert (inf["start_hour"] != info["start_hour"]).all()
    np.testing.assert_array_equal(vec.history(0)[-1], o["recent"][0][..., -1])


def test_vector_env_restarts_a_diverged_row_while_the_others_go_on():
    from twin.env import TwinVectorEnv

    sc = load_scenario(SCENARIOS / "year_33.yaml").replace(load=ModelSpec("rts79",
                                                                          {"peak_scale": 6.0}))
    vec = TwinVectorEnv(sc, 2, episode_hours=48)
    vec.reset(seed=0)
    g = vec.single_action_space.shape[0]
    acts = np.ones((2, g))
    acts[0, g // 2:], acts[1, :] = -1.0, 0.0       # two different ways to run the feeder
    acts[1, g // 2:] = 1.0
    alone = None
    for k in range(47):
        o, r, term, trunc, inf = vec.step(acts)
        if alone is not None:                        # the row that ended restarted, the other went on
            assert r[alone] == 0 and not term[alone] and vec._t[alone] == 0
            assert vec._t[1 - alone] == k + 1
            assert vec._where[0][0] is not vec._where[1][0]
            np.testing.assert_array_equal(o["recent"][alone][..., -1], vec.history(alone)[-1])
            break
        if term.sum() == 1:
            alone = int(np.flatnonzero(term)[0])
            assert inf["power_balance"][alone] == 1.0
        assert not term.all(), "both rows ended in the same hour; pick other actions"
    assert alone is not None, "six times the peak load should collapse the feeder's voltage"


def test_make_vec_builds_the_twins_vector_env():
    vec = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point",
                       episode_hours=3)
    obs, _ = vec.reset(seed=1)
    assert obs["recent"].shape[0] == 2 and vec.metadata["autoreset_mode"].name == "NEXT_STEP"


def test_the_observation_holds_the_hour_the_action_is_for(env):
    """Z_t in the observation is what the controller stage then acts on: the hour's own load,
    not last hour's."""
    from twin.features import hour_features

    obs, _ = env.reset(seed=4)
    assert env.observation_space.contains(obs)
    for _ in range(3):
        before = obs["hour"]
        obs, *_ = env.step(np.zeros(env.action_space.shape))
        acted_on = env.twin.components["controller"].last_observation
        np.testing.assert_array_equal(before, hour_features(env.net, acted_on)[0].astype(np.float32))
        np.testing.assert_allclose(before[:, 0].sum() * env.net.base_mva,
                                   acted_on.p_load_mw[0].sum(), rtol=1e-6)
    assert not np.array_equal(before, obs["hour"])
