"""The DDPG controller (controllers/ddpg): replay buffer, agent, checkpoints, training, controller."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("gymnasium")
pytest.importorskip("safetensors")

from twin.controllers.ddpg.agent import DDPGAgent  # noqa: E402
from twin.controllers.ddpg.astgcn import GRAIN_NAMES, EncoderConfig  # noqa: E402
from twin.controllers.ddpg.buffer import ReplayBuffer, estimate_nbytes, feature_mask  # noqa: E402
from twin.controllers.ddpg.config import DDPGConfig  # noqa: E402
from twin.controllers.ddpg.networks import Normaliser, as_windows, soft_update  # noqa: E402
from twin.controllers.ddpg.policyfile import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from twin.build import build  # noqa: E402
from twin.checkpoint import load_state  # noqa: E402
from twin.env import TwinEnv  # noqa: E402
from twin.errors import TwinError  # noqa: E402
from twin.features import hour_features, node_features  # noqa: E402
from twin.grid import load_case  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

SCENARIOS = Path(__file__).parents[1] / "scenarios"
CONTROLLER = "twin.controllers.ddpg.agent:DDPGController"
TINY = dict(n_blocks=1, cheb_filters=4, time_filters=4, node_dim=4, out_dim=16)
"""A small encoder: the tests check the machinery, not the paper's capacity."""


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: on a shared two-core machine a second one mostly waits for a core
    (an order of magnitude slower under load), and the runs compared bit for bit need one count."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def env():
    return TwinEnv(SCENARIOS / "year_33.yaml", episode_hours=6, action_mode="v")


def _agent(env, *, seed=0, **ddpg) -> DDPGAgent:
    env.reset(seed=0)
    norm = Normaliser.from_history(env.history, feature_mask(env.net))
    cfg = EncoderConfig(n_nodes=env.net.n_bus, n_features=env.n_features, **TINY)
    args = dict(batch_size=8, warmup=8, hidden=(32, 32, 32), reward_scale=0.03,
                action_mode=env.action_mode)
    args.update(ddpg)
    return DDPGAgent(env.net, cfg, norm, config=DDPGConfig(**args), seed=seed)


def _play(env, agent, seed, *, explore=True):
    """One episode into the agent's buffer; the observations and actions, in order."""
    obs = env.reset(seed=seed)[0]
    agent.begin_episode(env.history, env.episode_hours)
    seen, actions = [obs], []
    while True:
        a = agent.act(obs, explore=explore, record=True)
        obs, r, terminated, truncated, _ = env.step(a)
        agent.record(a, r, terminated, obs)
        seen.append(obs)
        actions.append(a)
        if terminated or truncated:
            return seen, actions


@pytest.fixture(scope="module")
def trained(env, tmp_path_factory):
    """A tiny agent after two short episodes and a few updates, and its policy checkpoint."""
    agent = _agent(env, encoder_batch=4)
    for seed in (1, 2):
        _play(env, agent, seed)
    for _ in range(3):
        agent.update()
    path = tmp_path_factory.mktemp("ddpg") / "policy.safetensors"
    save_checkpoint(path, agent, {"seed": 0, "episodes": 2, "command": "pytest"})
    return agent, path


# -- replay buffer -----------------------------------------------------------------------------
def test_buffer_assembles_the_windows_the_environment_observed(env):
    obs = env.reset(seed=3)[0]
    n_a = env.action_space.shape[0]
    buf = ReplayBuffer(100, feature_mask(env.net), n_a, seed=0)
    buf.begin_episode(env.history, env.episode_hours)
    seen, actions, rewards = [obs], [], []
    rng = np.random.default_rng(1)
    while True:
        a = (0.2 * rng.uniform(-1, 1, n_a)).astype(np.float32)
        obs, r, terminated, truncated, _ = env.step(a)
        buf.add(a, r, terminated, env.history[-1])
        seen.append(obs)
        actions.append(a)
        rewards.append(r)
        if terminated or truncated:
            break
    n = len(actions)
    ep = buf.episodes[0]
    slot = np.zeros(n, dtype=np.int64)
    now, nxt = buf.windows(slot, ep.t[:n]), buf.windows(slot, ep.next[:n])
    for i in range(n):
        for g in GRAIN_NAMES:
            assert now[g].dtype == np.float32
            np.testing.assert_array_equal(now[g][i], seen[i][g])
            np.testing.assert_array_equal(nxt[g][i], seen[i + 1][g])
    # a drawn batch: the fields of the transitions it names, X_t the last slice of s_t
    b = buf.sample(32)
    step = b.t - ep.first
    np.testing.assert_array_equal(b.next, b.t + 1)
    np.testing.assert_array_equal(b.action, np.array(actions, np.float32)[step])
    np.testing.assert_array_equal(b.reward, np.array(rewards, np.float32)[step])
    x = buf.unpack(buf.node_states(b.slot, b.t))
    np.testing.assert_array_equal(x, np.stack([seen[i]["recent"][..., -1] for i in step]))


def test_buffer_memory_at_1e5_transitions_on_ieee118():
    net = load_case("ieee118")
    keep = feature_mask(net)
    n_a = 2 * net.n_gen
    est = estimate_nbytes(100_000, n_stored=int(keep.sum()), action_dim=n_a)
    assert est <= 2e9, f"{est / 1e9:.2f} GB"
    # storing the zero padding too would not fit: why the buffer keeps K of N F' entries
    assert estimate_nbytes(100_000, n_stored=keep.size, action_dim=n_a) > 2e9
    # the estimate is what a buffer allocates per episode
    buf = ReplayBuffer(128, keep, n_a)
    buf.begin_episode(np.zeros((505, *keep.shape), np.float32), 128)
    assert buf.nbytes == estimate_nbytes(128, n_stored=int(keep.sum()), action_dim=n_a) // 2


def test_buffer_drops_the_oldest_episodes_whole():
    keep = feature_mask(load_case("ieee33"))
    buf = ReplayBuffer(10, keep, 3, grains=(2, 2, 1), n_d=2, seed=5)
    assert buf.lookback == 2
    for e in range(3):
        hist = np.where(keep, np.float32(e + 1), np.float32(0))[None].repeat(3, axis=0)
        buf.begin_episode(hist, 4)
        for _ in range(4):
            buf.add(np.full(3, e, np.float32), float(e), False, hist[0])
    # 12 transitions in a buffer of 10: episode 0 went, features and transitions
    assert buf.episode_ids == [1, 2] and len(buf) == 8
    b = buf.sample(200)
    assert set(b.episode.tolist()) == {1, 2}
    np.testing.assert_array_equal(b.action[:, 0], b.episode)
    for g, w in buf.windows(b.slot, b.t).items():
        marker = (b.episode + 1).astype(np.float32)[:, None, None, None]
        expect = np.where(keep[None, :, :, None], marker, np.float32(0))
        np.testing.assert_array_equal(w, np.broadcast_to(expect, w.shape), err_msg=g)
    with pytest.raises(ValueError, match="does not fit"):
        buf.begin_episode(hist, 11)


# -- the agent ---------------------------------------------------------------------------------
def test_soft_update_moves_targets_one_percent(env):
    online, target = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    with torch.no_grad():
        for p in online.parameters():
            p.fill_(1.0)
        for p in target.parameters():
            p.fill_(0.0)
    soft_update(target, online, 0.01)
    for p in target.parameters():
        torch.testing.assert_close(p, torch.full_like(p, 0.01))

    agent = _agent(env, encoder_batch=None)               # every row encoded afresh
    pairs = [(agent.actor_target, agent.actor), (agent.critic_target, agent.critic),
             (agent.encoder_target, agent.encoder)]
    for tgt, onl in pairs:                                  # targets start as copies
        for p_t, p in zip(tgt.parameters(), onl.parameters()):
            assert torch.equal(p_t, p) and not p_t.requires_grad
    _play(env, agent, 1)
    before = [[p.detach().clone() for p in tgt.parameters()] for tgt, _ in pairs]
    agent.update()
    for (tgt, onl), old in zip(pairs, before):
        moved = 0
        for p_t, p, p_old in zip(tgt.parameters(), onl.parameters(), old):
            torch.testing.assert_close(p_t, 0.99 * p_old + 0.01 * p, rtol=1e-5, atol=1e-7)
            moved += int(not torch.equal(p_t, p_old))
        assert moved > 0


def test_a_normaliser_casts_like_any_module():
    """Its scaling method was once called _apply, the hook nn.Module's .to() and .double()
    call on every submodule: casting a Normaliser, or a Policy holding one, raised."""
    norm = Normaliser(np.zeros((2, 3)), np.full((2, 3), 2.0))
    assert norm.double() is norm and norm.mean.dtype == torch.float64
    x = torch.ones((2, 3), dtype=torch.float64)
    torch.testing.assert_close(norm.nodes(x), torch.full((2, 3), 0.5, dtype=torch.float64))


def test_cached_embeddings_are_what_the_encoders_give_for_the_stored_hours(env):
    agent = _agent(env, encoder_batch=4)
    _play(env, agent, 3)
    ep = agent.buffer.episodes[0]
    n = ep.n_steps
    slot = np.zeros(n, dtype=np.int64)
    with torch.no_grad():
        y = agent._encode(agent.encoder, slot, ep.t[:n]).numpy()
        y_next = agent._encode(agent.encoder_target, slot, ep.next[:n]).numpy()
    np.testing.assert_allclose(agent.buffer.embeddings(slot, ep.t[:n], target=False), y,
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(agent.buffer.embeddings(slot, ep.next[:n], target=True), y_next,
                               rtol=1e-5, atol=1e-6)


def test_exploration_noise_and_seeds(env):
    a1, a2 = _agent(env, seed=7), _agent(env, seed=7)
    obs = env.reset(seed=4)[0]
    det = a1.act(obs)
    assert det.shape == env.action_space.shape and np.all(np.abs(det) <= 1)
    n1, n2 = a1.act(obs, explore=True), a2.act(obs, explore=True)
    np.testing.assert_array_equal(n1, n2)                  # same seed, same draws
    assert np.all(np.abs(n1) <= 1) and not np.array_equal(n1, det)
    assert 0.02 < np.std(n1 - det) < 0.3                   # N(0, 0.1), clipped
    other = _agent(env, seed=8)
    assert not torch.equal(other.actor.net[0].weight, a1.actor.net[0].weight)
    state = torch.random.get_rng_state()
    _agent(env, seed=9)
    assert torch.equal(state, torch.random.get_rng_state())  # the global generator untouched


def test_action_prior_starts_the_actor_at_nominals_mean_action(env):
    agent = _agent(env, actor_l2=10.0)
    env.reset(seed=2)
    nominal = env.nominal_actions
    g = env.net.n_gen
    assert nominal.shape == (env.lookback + 1, 2 * g)
    # nominal takes every available renewable MW; a point window (no sun) is NaN, not a choice
    kind = np.asarray(env.net.gens.kind)
    ren = np.flatnonzero(kind != "thermal")
    finite = np.isfinite(nominal[:, ren])
    assert finite.any() and np.all(nominal[:, ren][finite] == 1.0)
    assert np.isnan(nominal[:, np.flatnonzero(kind == "pv")]).any()
    np.testing.assert_allclose(nominal[:, g:], 0.0, atol=1e-12)     # v = 1.0 in [0.95, 1.05]
    prior = np.nan_to_num(np.nanmean(nominal, axis=0))
    agent.set_action_prior(prior)
    obs = env.reset(seed=5)[0]
    np.testing.assert_allclose(agent.act(obs), np.clip(prior, -0.999, 0.999), atol=0.02)
    # actor_l2 pulls towards the prior: an update leaves a prior-valued actor near it
    for seed in (1, 2):
        _play(env, agent, seed, explore=True)
    for _ in range(5):
        agent.update()
    assert np.abs(agent.act(obs) - np.clip(prior, -0.999, 0.999)).max() < 0.1
    with pytest.raises(ValueError, match="entries"):
        agent.set_action_prior(np.zeros(3))


def test_voltage_noise_and_the_twin_critic_options(env):
    agent = _agent(env, noise_std=0.1, noise_std_v=0.01, twin_critic=True, target_noise=0.2,
                   policy_delay=2)
    g = env.net.n_gen
    obs = env.reset(seed=4)[0]
    det = agent.act(obs)
    draws = np.array([agent.act(obs, explore=True) - det for _ in range(200)])
    assert 0.07 < draws[:, :g].std() < 0.13 and 0.007 < draws[:, g:].std() < 0.013
    for seed in (1, 2):
        _play(env, agent, seed)
    actor0 = [p.detach().clone() for p in agent.actor.parameters()]
    critic2 = [p.detach().clone() for p in agent.critic2.parameters()]
    out = agent.update()                   # update 0: critics and actor
    assert np.isfinite(out["actor_loss"])
    actor1 = [p.detach().clone() for p in agent.actor.parameters()]
    out = agent.update()                   # update 1: critics only (policy_delay = 2)
    assert np.isnan(out["actor_loss"]) and np.isfinite(out["critic_loss"])
    assert any(not torch.equal(a, b) for a, b in zip(actor0, actor1))
    assert all(torch.equal(a, b) for a, b in zip(actor1, agent.actor.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(critic2, agent.critic2.parameters()))
    state = agent.state_dict()
    assert {"critic2", "critic2_target"} <= set(state["modules"])
    with pytest.raises(ValueError, match="policy_delay"):
        DDPGConfig(policy_delay=0)
    with pytest.raises(ValueError, match="action_prior"):
        DDPGConfig(action_prior="zero")


def test_voltage_entries_scaled_for_the_critic_and_its_target_noise(env):
    agent = _agent(env, target_noise=0.2, target_noise_clip=0.5, target_noise_v=0.02,
                   critic_scale_v=10.0, batch_size=64)
    g = env.net.n_gen
    np.testing.assert_array_equal(agent.critic.action_scale.numpy(), [1.0] * g + [10.0] * g)
    n_in = agent.critic.net[0].in_features
    x, y, a = torch.randn(3, n_in - 2 * g - 5), torch.randn(3, 5), torch.rand(3, 2 * g) - 0.5
    scaled = torch.cat([a[:, :g], 10.0 * a[:, g:]], dim=1)
    assert torch.equal(agent.critic(x, y, a), agent.critic.net(torch.cat([x, y, scaled], 1))[:, 0])
    assert "action_scale" not in agent.critic.state_dict()          # a setting, not a weight
    # the target action's noise: N(0, 0.2) on p and N(0, 0.02) on v, each clipped at 2.5 std
    for seed in (1, 2, 3):
        _play(env, agent, seed)
    seen = {}
    actor_fwd, critic_fwd = agent.actor_target.forward, agent.critic_target.forward

    def actor_out(*args):
        seen["clean"] = actor_fwd(*args)
        return seen["clean"]

    def critic_in(x, y, a):
        seen["noisy"] = a
        return critic_fwd(x, y, a)

    agent.actor_target.forward, agent.critic_target.forward = actor_out, critic_in
    eps = []
    for _ in range(6):
        agent.update()
        eps.append((seen["noisy"] - seen["clean"]).numpy())
    eps = np.concatenate(eps)
    assert 0.15 < eps[:, :g].std() < 0.25 and np.abs(eps[:, :g]).max() <= 0.5 + 1e-6
    assert 0.015 < eps[:, g:].std() < 0.025 and np.abs(eps[:, g:]).max() <= 0.05 + 1e-6
    with pytest.raises(ValueError, match="critic_scale_v"):
        DDPGConfig(critic_scale_v=0.0)


# -- checkpoints -------------------------------------------------------------------------------
def test_checkpoint_round_trip_gives_identical_actions(env, trained):
    agent, path = trained
    policy = load_checkpoint(path, net=env.net, encoder_config=agent.encoder_config)
    assert path.stat().st_size < 20e6
    meta = policy.meta
    assert meta["network"] == "ieee33" and meta["n_bus"] == 33 and meta["n_gen"] == 12
    assert meta["encoder"] == agent.encoder_config.to_dict()
    assert meta["seed"] == 0 and meta["episodes"] == 2 and meta["command"] == "pytest"
    assert "normalisation" in meta
    for seed in (11, 12):
        obs = env.reset(seed=seed)[0]
        with torch.no_grad():
            got = policy(*as_windows(obs))[0].numpy()
        np.testing.assert_array_equal(got, agent.act(obs))


def test_bad_checkpoints_raise_one_clear_error(env, trained, tmp_path):
    agent, path = trained
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.safetensors")
    cut = tmp_path / "cut.safetensors"
    data = path.read_bytes()
    for size in (len(data) // 2, 5):
        cut.write_bytes(data[:size])
        with pytest.raises(CheckpointError, match="truncated or corrupt") as err:
            load_checkpoint(cut)
        assert str(cut) in str(err.value)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path, net=load_case("ieee69"))
    msg = str(err.value)
    assert str(path) in msg and "ieee33" in msg and "ieee69" in msg
    other = dataclasses.replace(agent.encoder_config, cheb_filters=5)
    with pytest.raises(CheckpointError, match="cheb_filters 4 .checkpoint. vs 5") as err:
        load_checkpoint(path, encoder_config=other)
    assert str(path) in str(err.value)
    assert isinstance(err.value, TwinError) and isinstance(err.value, ValueError)
    # as a controller parameter the error reaches the scenario check
    with pytest.raises(ValueError, match="absent.safetensors"):
        build(load_scenario(SCENARIOS / "short_33.yaml"), controller=CONTROLLER,
              controller_params={"checkpoint": str(tmp_path / "absent.safetensors")})


# -- the controller ----------------------------------------------------------------------------
def _feature_recorder(net, recorded: list):
    """An observer appending each hour's node features, as TwinEnv._push stores them."""
    def record(t, out):
        g = out["grid"]
        recorded.append(node_features(
            net, vm_pu=g["vm_pu"], va_rad=g["va_rad"], p_load_mw=out["load"]["p_load_mw"],
            q_load_mvar=out["load"]["q_load_mvar"], branch_p_mw=g["branch_p_mw"],
            branch_q_mvar=g["branch_q_mvar"]).astype(np.float32))
    return record


def test_controller_rebuilds_the_node_features_the_environment_records(env, trained):
    _, path = trained
    scenario = load_scenario(SCENARIOS / "short_33.yaml").replace(faults=())
    twin = build(scenario, seeds=[5, 6], start_hours=[4000, 100], controller=CONTROLLER,
                 controller_params={"checkpoint": str(path)})
    twin.setup()
    net = twin.net
    recorded = []
    twin.run(30, [_feature_recorder(net, recorded)])
    ctrl = twin.controller
    assert ctrl._filled == 30 and ctrl.last_action.shape == (2, 2 * net.n_gen)
    assert np.all(np.abs(ctrl.last_action) <= 1)
    keep = ctrl.flat_keep
    norm = ctrl.policy.normaliser
    for h in range(29):                                 # X of hour h, rebuilt at hour h + 1
        expect = norm.nodes(torch.from_numpy(recorded[h])).numpy().reshape(2, -1)[:, keep]
        np.testing.assert_array_equal(ctrl._hist[:, h + 1], expect)   # stored normalised
    clipped = twin.components["controller"]._out["n_clipped"]
    assert np.all(clipped == 0)                         # the mapping stays inside the bounds
    # its state (for twin.run's checkpoints) carries the history: a restored copy acts alike
    from twin.controllers.ddpg.controller import DDPGController

    copy = DDPGController(net, checkpoint=path)
    copy.reset(seeds=[1, 2])
    copy.set_state(ctrl.get_state())
    obs = twin.components["controller"].observe(30.0)
    a, b = ctrl.act(obs), copy.act(obs)
    np.testing.assert_array_equal(a.p_mw, b.p_mw)
    np.testing.assert_array_equal(a.vm_pu, b.vm_pu)


@pytest.mark.parametrize("policy", ["trained", "ieee33"])
def test_controller_windows_and_mapping_are_the_plain_constructions_bit_for_bit(trained, policy):
    """The controller's lean hourly path (windows scattered channels-last into arrays kept
    between hours, X_t's constants gathered once, Z_t standardised in place, the commitment
    alone) decides exactly as the plain construction: zeroed (B, T, N F') windows permuted
    to (B, N, F', T) through Policy.act_normalised, and ExternalController.act. Both a v
    policy trained here and the shipped q policy (Z_t, the correction step). The torch path
    (``engine: torch``; the engine's windows: tests/test_ddpg_frozen.py)."""
    from twin.controllers.ddpg.networks import NormalisedPolicy

    path = str(trained[1]) if policy == "trained" else policy
    scenario = load_scenario(SCENARIOS / "short_33.yaml")
    twin = build(scenario, seeds=[5, 6, 7], controller=CONTROLLER,
                 controller_params={"checkpoint": path, "engine": "torch"})
    twin.setup()
    twin.run(20)
    ctrl, stage = twin.controller, twin.components["controller"]
    obs = stage.observe(20.0)
    act = ctrl.act(obs)
    b, (n, f) = 3, ctrl.policy.keep.shape
    pos = np.maximum(ctrl._filled - 1 - np.concatenate(ctrl.offsets), 0) % ctrl.span
    packed = torch.from_numpy(ctrl._hist[:, pos])
    full = torch.zeros((b, pos.size, n * f)).index_copy_(2, torch.as_tensor(ctrl.flat_keep),
                                                          packed)
    grains = full.view(b, pos.size, n, f).split([o.size for o in ctrl.offsets], dim=1)
    x = packed[:, ctrl.offsets[0].size - 1]
    hour = ctrl.policy.hour
    if hour is not None:
        z = hour_features(twin.net, obs, hour.n_quantiles).astype(np.float32)
        x = torch.cat([x, hour(torch.from_numpy(z))], dim=-1)
    with torch.no_grad():
        want = NormalisedPolicy(ctrl.policy)(x, *(g.permute(0, 2, 3, 1) for g in grains))
    np.testing.assert_array_equal(ctrl.last_action, want.numpy().astype(np.float64))
    plain = ctrl.mapping.act(obs)                  # nominal's whole action for its commitment
    np.testing.assert_array_equal(act.p_mw, plain.p_mw)
    np.testing.assert_array_equal(act.vm_pu, plain.vm_pu)
    np.testing.assert_array_equal(act.commit, plain.commit)


def test_controller_in_the_evaluation_protocol(trained):
    from twin.run import evaluate_protocol

    _, path = trained
    scenario = load_scenario(SCENARIOS / "short_33.yaml")
    res = evaluate_protocol(scenario, controller=CONTROLLER,
                            controller_params={"checkpoint": str(path)})
    assert res["controller"] == CONTROLLER and res["batched"]
    assert np.isfinite(res["score"]) and len(res["hourly_reward"]) == 24


# -- training ----------------------------------------------------------------------------------
def _cli(tmp, *extra):
    from twin.train import main

    return main(_cli_args(tmp, *extra))


def _cli_args(tmp, *extra):
    return [str(SCENARIOS / "year_33.yaml"), "--episode-hours", "8", "--seed", "4",
            "--batch-size", "8", "--encoder-batch", "4", "--encoder-every", "2",
            "--encoder", "n_blocks=1,cheb_filters=4,time_filters=4,node_dim=4,out_dim=16",
            "--ddpg", "warmup=8,hidden=[32,32,32],buffer_capacity=1000",
            "--checkpoint-every", "1", "--eval-every", "1", "--eval-episodes", "2", "--quiet",
            "--threads", "1", "--out", str(tmp), *extra]


def _assert_same(a, b, where=""):
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where


def test_resume_continues_bit_for_bit(tmp_path):
    import shutil

    from safetensors.numpy import load_file

    from twin.train import main

    assert _cli(tmp_path / "straight", "--episodes", "2") == 0
    assert _cli(tmp_path / "split", "--episodes", "1") == 0
    assert _cli(tmp_path / "split", "--episodes", "2", "--resume") == 0
    # another configuration cannot resume that run
    assert _cli(tmp_path / "split", "--episodes", "3", "--resume", "--batch-size", "4") == 2
    a, b = load_state(tmp_path / "straight" / "state"), load_state(tmp_path / "split" / "state")
    assert a["agent"]["n_updates"] > 0
    _assert_same(a["agent"], b["agent"], "agent")
    assert [r["reward"] for r in a["log"]] == [r["reward"] for r in b["log"]]
    pa = load_file(tmp_path / "straight" / "policy.safetensors")
    pb = load_file(tmp_path / "split" / "policy.safetensors")
    _assert_same(pa, pb, "policy")
    for name in ("train_log.csv", "train_reward.png"):
        assert (tmp_path / "split" / name).is_file()
    # sections training does not read (description, comparison, ...) may change
    edited = tmp_path / "edited.yaml"
    edited.write_text((SCENARIOS / "year_33.yaml").read_text().replace(
        "comparison: {controllers: [", "comparison: {controllers: [ip, ").replace(
        "description: ", "description: edited, "))
    shutil.copytree(tmp_path / "split", tmp_path / "resumed")
    argv = [str(edited), *_cli_args(tmp_path / "resumed", "--episodes", "3", "--resume")[1:]]
    assert main(argv) == 0
    lines = (tmp_path / "split" / "train_log.csv").read_text().splitlines()
    assert lines[0] == ("episode,reward,alpha_vol,steps,wall_s,critic_loss,actor_loss,"
                        "eval_reward,eval_alpha_vol,eval_learning")
    assert len(lines) == 3
    # the evaluations resume too, and the best policy is the one of the best evaluation
    evals = [r["eval_reward"] for r in a["log"]]
    assert evals == [r["eval_reward"] for r in b["log"]] and all(np.isfinite(evals))
    best = load_checkpoint(tmp_path / "split" / "best_policy.safetensors").meta
    assert best["eval_reward"] == max(evals) and best["episodes"] == 1 + int(np.argmax(evals))


def test_a_state_saved_before_the_voltage_options_resumes(tmp_path):
    """States written before vol_shaping, target_noise_v and critic_scale_v existed ran with
    their defaults: they resume, and a non-default value is still refused."""
    from twin.checkpoint import save_state

    assert _cli(tmp_path / "old", "--episodes", "1") == 0
    state = load_state(tmp_path / "old" / "state")
    del state["run"]["vol_shaping"]
    for cfg in (state["run"]["ddpg"], state["agent"]["config"]):
        del cfg["target_noise_v"], cfg["critic_scale_v"]
    save_state(tmp_path / "old" / "state", state)
    assert _cli(tmp_path / "old", "--episodes", "2", "--resume") == 0
    assert len(load_state(tmp_path / "old" / "state")["log"]) == 2
    assert _cli(tmp_path / "old", "--episodes", "3", "--resume", "--vol-shaping", "10") == 2


def test_learning_reward_takes_off_the_hours_alpha_vol():
    from twin.train import learning_reward

    r, j = np.array([20.0, -10.0, 25.0]), np.array([3.2e-3, np.nan, 0.0])
    assert learning_reward(r, j, 32, 0.0) is r
    np.testing.assert_allclose(learning_reward(r, j, 32, 300.0),
                               [20.0 - 300.0 * 0.01, -10.0, 25.0], rtol=0, atol=1e-12)


def test_voltage_shaping_changes_what_is_learnt_from_not_what_is_logged(tmp_path):
    """Before any update both runs act alike (the same seed, the same noise), so their
    episodes are the same: the buffers' rewards differ by W per percent of each hour's
    alpha_vol, while the logged rewards, Eq. reward_func, are equal."""
    runs = {}
    for w in ("0", "300"):
        out = tmp_path / w
        assert _cli(out, "--episodes", "1", "--ddpg", "warmup=100,hidden=[32,32,32]",
                    "--vol-shaping", w) == 0
        runs[w] = load_state(out / "state")
    (log0,), (log1,) = runs["0"]["log"], runs["300"]["log"]
    assert log0["reward"] == log1["reward"] and log0["alpha_vol"] == log1["alpha_vol"] > 0
    r0 = np.concatenate([ep["reward"] for ep in runs["0"]["agent"]["buffer"]["episodes"]])
    r1 = np.concatenate([ep["reward"] for ep in runs["300"]["agent"]["buffer"]["episodes"]])
    assert r0.size == r1.size == log0["steps"] == 8
    assert np.all(r1 < r0)
    # the buffer keeps rewards in float32
    np.testing.assert_allclose(r0.sum(dtype=float) - r1.sum(dtype=float),
                               300.0 * 8 * log0["alpha_vol"], rtol=1e-6)
    # the evaluations: the same reward and alpha_vol, the learning reward shaped
    assert log0["eval_reward"] == log1["eval_reward"] == log0["eval_learning"]
    assert log1["eval_learning"] == pytest.approx(
        log1["eval_reward"] - 300.0 * 8 * log1["eval_alpha_vol"], rel=1e-9)
    from twin.train import TrainOptions, train

    with pytest.raises(ValueError, match="vol_shaping"):
        train(SCENARIOS / "year_33.yaml", out=tmp_path / "bad",
              options=TrainOptions(episodes=1, vol_shaping=-1.0), progress=False)


def test_short_training_beats_a_random_policy(tmp_path):
    """Six 24-hour episodes on ieee33: the critic's TD error falls, and on fixed episodes the
    policy scores above uniformly random actions and within 5 % of ``nominal``.

    It trains with the default recipe (nominal prior, small voltage noise, TD3's fixes;
    docs/ddpg.md) but a p anchor of 1 instead of 30, so that the
    actor does move in six episodes. The prior alone beats random actions; what can fail is
    training that wrecks it, as plain DDPG did (voltage collapse within four episodes).
    """
    import csv

    from twin.env import TwinVectorEnv
    from twin.train import TrainOptions, eval_seed, nominal_reference, train

    hours = 24
    options = TrainOptions(episodes=6, seed=0, episode_hours=hours, updates_per_step=2,
                           checkpoint_every=6, eval_every=3, eval_episodes=2, encoder=TINY,
                           ddpg=dict(batch_size=64, warmup=64, encoder_batch=16, actor_l2=1.0))
    summary = train(SCENARIOS / "year_33.yaml", out=tmp_path, options=options, progress=False,
                    log=lambda *a: None)
    with open(tmp_path / "train_log.csv", newline="") as fh:
        losses = [float(r["critic_loss"]) for r in csv.DictReader(fh) if r["critic_loss"] != "nan"]
    assert len(losses) >= 3 and losses[-1] < losses[0] / 3, losses
    policy = load_checkpoint(tmp_path / "policy.safetensors")
    vec = TwinVectorEnv(SCENARIOS / "year_33.yaml", 3, episode_hours=hours)

    def total(act) -> float:
        obs, _ = vec.reset(seed=eval_seed(1000))        # the episodes nominal_reference plays
        out, live = np.zeros(vec.num_envs), np.ones(vec.num_envs, dtype=bool)
        for _ in range(hours):
            obs, r, terminated, truncated, _ = vec.step(act(obs))
            out += np.where(live, r, 0.0)
            live &= ~(terminated | truncated)
        return float(out.mean())

    rng = np.random.default_rng(0)
    random_policy = total(lambda obs: rng.uniform(-1, 1, vec.action_space.shape))
    with torch.no_grad():
        learned = total(lambda obs: policy(*as_windows(obs)).numpy())
    nominal = nominal_reference(vec, 1000)["reward"]
    assert learned > random_policy + 50, (learned, random_policy)
    assert learned > 0.95 * nominal, (learned, nominal)
    assert np.isfinite(summary["best_eval_reward"]) and np.isfinite(summary["nominal_eval_reward"])


def test_traced_policy_decides_exactly_as_the_eager_one(trained):
    _, path = trained
    scenario = load_scenario(SCENARIOS / "short_33.yaml")
    actions = {}
    for trace in (True, False):
        tw = build(scenario, seeds=[1, 2], controller=CONTROLLER,
                   controller_params={"checkpoint": str(path), "trace": trace,
                                      "engine": "torch"})
        tw.setup()
        seen = []
        tw.run(6, [lambda t, out, seen=seen: seen.append(np.array(tw.controller.last_action))])
        actions[trace] = np.stack(seen)
        assert (tw.controller._traced.get(2) is not None) == trace   # traced, not fallen back
    np.testing.assert_array_equal(actions[True], actions[False])
    assert tw.controller._traced == {} and torch.get_num_threads() == 1


def test_a_resumed_run_keeps_the_controllers_history(trained, tmp_path):
    """The controller's feature history round-trips through the twin's checkpoint: a run
    resumed after 5 hours decides as the uninterrupted one (its windows reach back into
    hours the resumed process never saw)."""
    from twin.checkpoint import save_state

    _, path = trained
    scenario = load_scenario(SCENARIOS / "short_33.yaml")
    params = {"checkpoint": str(path)}

    def decisions(tw, hours):
        seen = []
        tw.run(hours, [lambda t, out: seen.append(np.array(tw.controller.last_action))])
        return np.stack(seen)

    full = build(scenario, controller=CONTROLLER, controller_params=params)
    full.setup()
    straight = decisions(full, 9)
    part = build(scenario, controller=CONTROLLER, controller_params=params)
    part.setup()
    part.run(5)
    save_state(tmp_path / "ckpt", part.scheduler.get_state())
    resumed = build(scenario, controller=CONTROLLER, controller_params=params)
    resumed.setup()
    resumed.scheduler.set_state(load_state(tmp_path / "ckpt"))
    np.testing.assert_array_equal(decisions(resumed, 4), straight[5:])
    cold = build(scenario, controller=CONTROLLER, controller_params=params)
    cold.setup()
    cold.scheduler.set_state({**load_state(tmp_path / "ckpt")})
    cold.controller._filled, cold.controller._hist = 0, None     # a lost history shows
    assert not np.array_equal(decisions(cold, 4), straight[5:])


def test_ddpg_without_torch_says_how_to_install_it(monkeypatch):
    import builtins
    import sys

    from twin.control import ControllerUnavailable, resolve_controller

    real = builtins.__import__

    def no_torch(name, *args, **kwargs):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError("No module named 'torch'", name="torch")
        return real(name, *args, **kwargs)

    for mod in [m for m in sys.modules if m.startswith("twin.controllers.ddpg")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setattr(builtins, "__import__", no_torch)
    with pytest.raises(ControllerUnavailable, match=r"needs the package 'torch'.*pip install "
                                                    r"torch==2.13.0"):
        resolve_controller("ddpg")


def test_controller_decides_as_the_policy_on_the_environments_windows(trained):
    """After 530 hours (the weekly window reaches back 504) the controller's action is the
    policy's on the raw windows TwinEnv would observe, built here from the recorded hours."""
    _, path = trained
    scenario = load_scenario(SCENARIOS / "year_33.yaml").replace(hours=530, start_hour=2000)
    twin = build(scenario, seeds=[3], controller=CONTROLLER,
                 controller_params={"checkpoint": str(path)})
    twin.setup()
    recorded = []
    twin.run(530, [_feature_recorder(twin.net, recorded)])
    ctrl = twin.controller
    now = ctrl._filled - 1                                # history slot i holds hour i - 1
    raw = [torch.from_numpy(np.stack([recorded[now - o - 1] for o in off], axis=-1))
           for off in ctrl.offsets]                       # (1, N, F', T), oldest first
    with torch.no_grad():
        want = ctrl.policy(*raw).numpy()
    np.testing.assert_allclose(ctrl.last_action, want, rtol=0, atol=1e-6)


def test_snap_sets_renewable_p_near_a_bound_to_it_and_leaves_the_rest():
    from twin.controllers.ddpg.controller import snap_bounds

    a = np.array([[0.95, 0.79, -0.85, 0.99, 0.95, -0.99],
                  [0.81, 0.80, -0.80, 0.0, 1.0, 0.5]])
    units = np.array([0, 1, 2])                           # renewable units of n_gen = 3
    got = snap_bounds(a.copy(), units[:2], 0.2)
    np.testing.assert_array_equal(got[:, :2], [[1.0, 0.79], [1.0, 1.0]])
    np.testing.assert_array_equal(got[:, 2:], a[:, 2:])   # thermal p and every q entry as given
    got = snap_bounds(a.copy(), units, 0.2)
    assert got[0, 2] == -1.0 and got[1, 2] == -1.0        # the lower bound alike
    np.testing.assert_array_equal(snap_bounds(a.copy(), units, 0.0), a)


def test_snap_is_checked_and_reaches_only_renewable_units(trained):
    from twin.controllers.ddpg.controller import DDPGController

    _, path = trained
    net = load_case("ieee33")
    with pytest.raises(ValueError, match=r"snap must be a number in \[0, 1\), got 1.5"):
        DDPGController(net, checkpoint=path, snap=1.5)
    ctrl = DDPGController(net, checkpoint=path)
    kinds = np.asarray(net.gens.kind)[ctrl._renewable]
    assert ctrl._renewable.size == 10 and set(kinds) == {"wind", "pv"}
