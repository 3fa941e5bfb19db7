"""The encoder variants of the DRL study (controllers/ddpg/encoders.py): one key selects them,
each trains and round-trips through the policy file, ``sta`` is the MG-ASTGCN unchanged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from twin.controllers.ddpg.agent import DDPGAgent  # noqa: E402
from twin.controllers.ddpg.astgcn import MGASTGCN, EncoderConfig  # noqa: E402
from twin.controllers.ddpg.buffer import feature_mask  # noqa: E402
from twin.controllers.ddpg.config import DDPGConfig  # noqa: E402
from twin.controllers.ddpg.encoders import (ENCODERS, MLPEncoder, SimilarityEncoder,  # noqa: E402
                                            similarity)
from twin.controllers.ddpg.networks import Normaliser, as_windows, chebyshev_of  # noqa: E402
from twin.controllers.ddpg.policyfile import (CheckpointError, load_checkpoint,  # noqa: E402
                                              read_checkpoint_meta, save_checkpoint)
from twin.env import TwinEnv  # noqa: E402

SCENARIOS = Path(__file__).parents[1] / "scenarios"
TINY = dict(n_blocks=1, cheb_filters=4, time_filters=4, node_dim=4, out_dim=16)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def env():
    e = TwinEnv(SCENARIOS / "year_33.yaml", episode_hours=5, action_mode="q")
    e.reset(seed=0)
    return e


def _agent(env, kind: str, seed: int = 0) -> DDPGAgent:
    norm = Normaliser.from_history(env.history, feature_mask(env.net))
    cfg = EncoderConfig(n_nodes=env.net.n_bus, n_features=env.n_features, **TINY)
    ddpg = DDPGConfig(batch_size=4, warmup=4, hidden=(16, 16), reward_scale=0.03,
                      encoder_batch=2, encoder=kind)
    return DDPGAgent(env.net, cfg, norm, config=ddpg, seed=seed)


def test_the_default_sta_is_the_mg_astgcn_with_the_weights_it_had():
    """``sta`` builds exactly MGASTGCN(config, cheb) from the generator state the agent seeds,
    so a default agent's weights are those of before the variants (the shipped policies and
    the policy-file tests pin the rest)."""
    from twin.grid import load_case
    from twin.features import node_feature_size

    net = load_case("ieee33")
    f = node_feature_size(net)
    cfg = EncoderConfig(n_nodes=net.n_bus, n_features=f, **TINY)
    agent = DDPGAgent(net, cfg, Normaliser(np.zeros((net.n_bus, f)), np.ones((net.n_bus, f))),
                      config=DDPGConfig(hidden=(16,), batch_size=4), seed=5)
    assert DDPGConfig().encoder == "sta" and type(agent.encoder) is MGASTGCN
    init_ss = np.random.SeedSequence(5).spawn(3)[0]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(init_ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))
        plain = MGASTGCN(cfg, chebyshev_of(net, cfg.k))
    mine, theirs = agent.encoder.state_dict(), plain.state_dict()
    assert list(mine) == list(theirs)
    for k in mine:
        assert torch.equal(mine[k], theirs[k]), k


def test_similarities_are_one_on_the_diagonal_and_within_zero_and_one():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(2, 5, 7, generator=g)
    a[0, 3] = -a[0, 1]                                   # opposed series
    for kind in ("cs", "js"):
        s = similarity(a, kind)
        assert torch.allclose(s.diagonal(dim1=1, dim2=2), torch.ones(2, 5), atol=1e-6)
        assert bool((s >= 0).all() and (s <= 1 + 1e-6).all())
        assert torch.allclose(s, s.transpose(1, 2), atol=1e-6)
        assert float(s[0, 1, 3]) == pytest.approx(0.0, abs=1e-6)     # opposite: nothing shared
    x, y = torch.tensor([[1.0, 2.0, 0.0]]), torch.tensor([[2.0, 1.0, 1.0]])
    pair = torch.stack([torch.cat([x, y])])
    # Tanimoto: x.y / (|x|^2 + |y|^2 - x.y) = 4 / (5 + 6 - 4); cosine: 4 / sqrt(30)
    assert float(similarity(pair, "js")[0, 0, 1]) == pytest.approx(4 / 7, rel=1e-6)
    assert float(similarity(pair, "cs")[0, 0, 1]) == pytest.approx(0.5 * (1 + 4 / 30 ** 0.5), rel=1e-6)


def test_similarity_maps_are_row_and_column_normalised_on_the_balls(env):
    agent = _agent(env, "cs")
    enc = agent.encoder
    assert isinstance(enc, SimilarityEncoder)
    obs = env.reset(seed=1)[0]
    recent = agent.normaliser.windows(as_windows(obs)[0]).transpose(2, 3).contiguous()
    e, _, s = enc.maps(recent)
    assert e is not None
    torch.testing.assert_close(e.sum(dim=-2), torch.ones(1, e.shape[-1]))
    torch.testing.assert_close(s.sum(dim=-1), torch.ones(1, env.net.n_bus))
    assert float(s[0][~enc.graph.ball].abs().max()) == 0.0             # only where T_k acts


@pytest.mark.parametrize("kind", ENCODERS)
def test_each_variant_trains_a_step_and_round_trips_through_the_policy_file(env, kind, tmp_path):
    agent = _agent(env, kind)
    expected = {"sta": MGASTGCN, "conv": MGASTGCN, "cs": SimilarityEncoder,
                "js": SimilarityEncoder, "mlp": MLPEncoder}[kind]
    assert type(agent.encoder) is expected
    assert agent.encoder_config.attention == (kind != "conv")
    obs = env.reset(seed=2)[0]
    agent.begin_episode(env.history, env.episode_hours)
    while True:
        a = agent.act(obs, explore=True, record=True)
        obs, r, term, trunc, _ = env.step(a)
        agent.record(a, r, term, obs)
        if term or trunc:
            break
    before = {k: v.clone() for k, v in agent.encoder.state_dict().items()}
    losses = agent.update()
    assert np.isfinite(losses["critic_loss"])
    moved = [k for k, v in agent.encoder.state_dict().items() if not torch.equal(v, before[k])]
    assert moved, f"{kind}: the encoder did not learn from the critic's loss"
    path = save_checkpoint(tmp_path / "p.safetensors", agent, {"episodes": 1})
    assert read_checkpoint_meta(path)["encoder_kind"] == kind
    policy = load_checkpoint(path, net=env.net)
    assert type(policy.encoder) is expected
    with torch.no_grad():
        want = agent.policy(*as_windows(obs))
        got = policy(*as_windows(obs))
    assert torch.equal(want, got)
    # the ddpg controller runs the variant's policy file in a twin (its lean, traced hour)
    from twin.build import build
    from twin.scenario import load_scenario
    tw = build(load_scenario(SCENARIOS / "year_33.yaml", hours=2), controller="ddpg",
               controller_params={"checkpoint": str(path)})
    tw.setup()
    tw.run(2)
    assert tw.scheduler.now_h == 2.0


def test_a_file_naming_an_unknown_variant_is_refused_naming_it(env, tmp_path):
    import json

    from safetensors.torch import load_file, save_file

    agent = _agent(env, "mlp")
    path = save_checkpoint(tmp_path / "p.safetensors", agent)
    meta = read_checkpoint_meta(path)
    meta["encoder_kind"] = "gat"
    save_file(load_file(str(path)), str(path), metadata={"twin": json.dumps(meta)})
    with pytest.raises(CheckpointError, match="encoder_kind.*'gat'"):
        load_checkpoint(path)


def test_one_key_selects_the_variant_on_the_command_line_and_in_the_config(tmp_path):
    from twin.train import _encoder_option

    assert _encoder_option("mlp") == ("mlp", {})
    assert _encoder_option("cs,cheb_filters=8") == ("cs", {"cheb_filters": 8})
    assert _encoder_option("n_blocks=3") == (None, {"n_blocks": 3})
    with pytest.raises(ValueError, match="encoder must be one of sta, conv, cs, js, mlp"):
        DDPGConfig(encoder="gcn")
    assert DDPGConfig.added_since_v1()["encoder"] == "sta"      # old states resume as sta
