"""Tests of the MG-ASTGCN encoder (controllers/ddpg/astgcn.py, stblock.py; paper Sec. III-A)."""

from __future__ import annotations

import copy
import json
from collections import deque

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import twin.grid  # noqa: E402
from twin.controllers.ddpg import stblock  # noqa: E402
from twin.controllers.ddpg.astgcn import (  # noqa: E402
    EncoderConfig, MGASTGCN, encoder_for, node_feature_size,
)
from twin.controllers.ddpg.stblock import Graph  # noqa: E402
from twin.grid.graph import adjacency, chebyshev_polynomials, scaled_laplacian  # noqa: E402


@pytest.fixture(scope="module")
def net33():
    return twin.grid.load_case("ieee33")


@pytest.fixture(scope="module")
def net118():
    return twin.grid.load_case("ieee118")


@pytest.fixture(autouse=True)
def _threads():
    # the suite shares two cores; one thread also keeps the timing of each test steady
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(params=["dense", "sparse"])
def path(request, monkeypatch):
    """Both implementations of the graph convolution: dense N x N (small batches) and edges."""
    monkeypatch.setattr(stblock, "DENSE_LIMIT", 1 << 40 if request.param == "dense" else 0)
    return request.param


def _inputs(config: EncoderConfig, batch: int, *, seed: int = 0, dtype=torch.float32):
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, config.n_nodes, config.n_features, t, generator=gen, dtype=dtype)
            for t in config.grains]


def _hops(net, source: int) -> np.ndarray:
    a = adjacency(net)
    dist = np.full(net.n_bus, -1)
    dist[source] = 0
    queue = deque([source])
    while queue:
        i = queue.popleft()
        for j in np.flatnonzero(a[i]):
            if dist[j] < 0:
                dist[j] = dist[i] + 1
                queue.append(j)
    return dist


# --- node features -----------------------------------------------------------------------

@pytest.mark.parametrize("case, expected", [("ieee33", 10), ("ieee69", 12), ("ieee118", 12)])
def test_node_feature_size_counts_in_service_branches(case, expected):
    net = twin.grid.load_case(case)
    assert node_feature_size(net) == expected
    # these feeders have no parallel branches: the degree in the graph is the branch count
    assert node_feature_size(net) == 4 + 2 * int(adjacency(net).sum(axis=1).max())


# --- shapes, gradients, attention --------------------------------------------------------

@pytest.mark.parametrize("case", ["ieee33", "ieee118"])
def test_output_shape_and_finite(case, path):
    net = twin.grid.load_case(case)
    torch.manual_seed(0)
    enc = encoder_for(net)
    assert enc.config.n_nodes == net.n_bus and enc.config.steps_out == (4, 4, 4)
    y = enc(*_inputs(enc.config, 2))
    assert y.shape == (2, enc.config.out_dim) and y.dtype == torch.float32
    assert torch.isfinite(y).all()


@pytest.mark.parametrize("overrides", [{}, {"attention_scope": "all"}, {"attention": False},
                                       {"time_strides": (1, 2, 4), "cheb_filters": 16}])
def test_gradients_reach_every_parameter(net33, path, overrides):
    torch.manual_seed(0)
    enc = encoder_for(net33, **overrides)
    y = enc(*_inputs(enc.config, 4))
    (y * torch.randn_like(y)).sum().backward()
    dead = [name for name, p in enc.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert dead == []


@pytest.mark.parametrize("scope", ["ball", "all"])
def test_attention_matrices_are_distributions(net33, path, scope):
    enc = encoder_for(net33, attention_scope=scope)
    enc.keep_attention = True
    enc(*_inputs(enc.config, 3))
    ball = enc.graph.ball
    steps = {"recent": [32, 4, 4], "daily": [16, 4, 4], "weekly": [4, 4, 4]}
    for grain, blocks in enc.last_attention.items():
        assert len(blocks) == enc.config.n_blocks
        for (s, e), t in zip(blocks, steps[grain]):
            assert s.shape == (3, 33, 33) and e.shape == (3, t, t)
            assert not s.requires_grad and not e.requires_grad
            # Eq. spatial_att_softmax: row i weighs the buses bus i draws on
            assert (s >= 0).all() and torch.allclose(s.sum(-1), torch.ones(3, 33))
            if scope == "ball":
                assert (s[:, ~ball] == 0).all() and (s[:, ball] > 0).all()
            # Eq. temporal_att_softmax, applied as X~ = X E: column j mixes the steps into step j
            assert (e >= 0).all() and torch.allclose(e.sum(-2), torch.ones(3, t))
    enc.keep_attention = False
    enc(*_inputs(enc.config, 1))
    assert enc.last_attention is None


# --- the graph ---------------------------------------------------------------------------

def test_chebyshev_buffer_is_the_networks_and_not_a_parameter(net33):
    enc = encoder_for(net33)
    want = chebyshev_polynomials(scaled_laplacian(net33), 3)
    assert torch.equal(enc.cheb, torch.as_tensor(want, dtype=torch.float32))
    assert "cheb" in dict(enc.named_buffers())
    assert all(p is not enc.cheb and p.shape != enc.cheb.shape for p in enc.parameters())
    state = enc.state_dict()
    assert "cheb" in state and not any(key.startswith("graph.") for key in state)


def test_wrong_cheb_raises_naming_both(net33):
    config = EncoderConfig(n_nodes=33, n_features=10)
    with pytest.raises(ValueError, match=r"\(3, 32, 32\).*n_nodes=33"):
        MGASTGCN(config, np.zeros((3, 32, 32)))
    cheb = chebyshev_polynomials(scaled_laplacian(net33), 3)
    with pytest.raises(ValueError, match=r"\(3, 33, 33\).*k=2"):
        MGASTGCN(EncoderConfig(n_nodes=33, n_features=10, k=2), cheb)


def test_graph_convolution_is_the_dense_equation(net33):
    """Eq. spatial_graph_conv_rewrite, sum_k theta_k [T_k * S] X, written densely, both scopes."""
    torch.manual_seed(0)
    enc = encoder_for(net33).double()
    graph, cheb = enc.graph, enc.cheb
    conv = stblock._ChebConv(3, 6, 5).double()                  # C <= F: theta first
    conv_wide = stblock._ChebConv(3, 6, 9).double()             # C > F: product first
    x = torch.randn(2, 33, 4, 6, dtype=torch.float64)
    logits = torch.randn(2, 33, graph.d, dtype=torch.float64).masked_fill(~graph.valid, -np.inf)
    s = torch.softmax(logits, -1)
    for c in (conv, conv_wide):
        for scope, scale in (("ball", graph.ball_size.double()), ("all", 33.0)):
            got = c(x, s, graph, scale, scope=scope)
            row_scale = scale[None, :, None] if torch.is_tensor(scale) else scale
            dense = graph.to_dense(s) * row_scale
            want = sum(torch.einsum("bij,bjtf,fc->bitc", cheb[k] * dense, x, c.theta[k])
                       for k in range(3)).relu()
            assert torch.allclose(got, want, atol=1e-6)
            got_dense = c(x, dense / row_scale, graph, scale, dense=True, scope=scope)
            assert torch.allclose(got_dense, want, atol=1e-6)
        plain = sum(torch.einsum("ij,bjtf,fc->bitc", cheb[k], x, c.theta[k]) for k in range(3)).relu()
        assert torch.allclose(c(x, None, graph), plain, atol=1e-6)


def test_messages_are_a_sparse_product():
    gen = torch.Generator().manual_seed(0)
    rows, cols = torch.tensor([0, 1, 1, 3, 2, 0]), torch.tensor([1, 0, 2, 2, 3, 3])
    coef = torch.rand(2, 6, generator=gen)
    y = torch.randn(2, 4, 3, generator=gen)
    dense = torch.zeros(2, 4, 4)
    dense[:, rows, cols] = coef
    assert torch.allclose(stblock._messages(coef, y, rows, cols), dense @ y, atol=1e-6)


def test_graph_convolution_is_local(net33):
    """Without attention (S uniform), a change at bus j reaches exactly the buses within K-1 hops."""
    torch.manual_seed(0)
    enc = encoder_for(net33, attention=False, n_blocks=3)
    block = enc.blocks["daily"][1]
    x = torch.randn(2, 33, 4, enc.config.time_filters)
    j = 5
    bumped = x.clone()
    bumped[:, j] += 1.0
    for out, out_bumped in ((block.graph_conv(x, None, enc.graph), block.graph_conv(bumped, None, enc.graph)),
                            (block(x, enc.graph)[0], block(bumped, enc.graph)[0])):
        changed = (out - out_bumped).abs().amax(dim=(0, 2, 3)) > 1e-6
        hops = _hops(net33, j)
        assert changed[j] and changed[torch.as_tensor(hops == 1)].any()
        assert not changed[torch.as_tensor(hops > enc.config.k - 1)].any()


@pytest.mark.parametrize("scope", ["ball", "all"])
def test_block_is_permutation_equivariant(net33, path, scope):
    """Renumbering the buses in the input, the polynomials and the bus-indexed weights renumbers
    the block's per-bus output: the graph enters through the polynomials only."""
    torch.manual_seed(0)
    enc = encoder_for(net33, attention_scope=scope, n_blocks=3).double()
    perm = torch.randperm(33, generator=torch.Generator().manual_seed(3))
    graph = enc.graph
    graph_p = Graph(enc.cheb[:, perm][:, :, perm]).double()
    for grain, i in (("recent", 0), ("daily", 1)):
        block = enc.blocks[grain][i]
        block_p = copy.deepcopy(block)
        with torch.no_grad():
            block_p.t_att.u_n.copy_(block.t_att.u_n[perm])
            block_p.t_att.u_fn.copy_(block.t_att.u_fn[:, perm])
            for name in ("v_s", "b_s"):
                w = getattr(block.s_att, name)
                dense = w if scope == "all" else graph.to_dense(w)
                dense = dense[perm][:, perm]
                getattr(block_p.s_att, name).copy_(dense if scope == "all" else graph_p.to_ball(dense))
        f = block.graph_conv.in_features
        t = enc.config.grains[0] if i == 0 else 4
        x = torch.randn(3, 33, t, f, dtype=torch.float64)
        h, s, _ = block(x, graph, attention=True)
        h_p, s_p, _ = block_p(x[:, perm], graph_p, attention=True)
        assert torch.allclose(h_p, h[:, perm], atol=1e-9)
        assert torch.allclose(s_p, s[:, perm][:, :, perm], atol=1e-9)
        # and the graph matters: the same input on the unpermuted polynomials differs
        assert not torch.allclose(block_p(x[:, perm], graph)[0], h_p, atol=1e-3)


def test_sparse_and_dense_paths_agree(net118, monkeypatch):
    torch.manual_seed(0)
    enc = encoder_for(net118)
    xs = _inputs(enc.config, 2)
    monkeypatch.setattr(stblock, "DENSE_LIMIT", 0)
    sparse = enc(*xs)
    monkeypatch.setattr(stblock, "DENSE_LIMIT", 1 << 40)
    assert torch.allclose(enc(*xs), sparse, atol=1e-5)


def test_channels_last_entry_is_forward_bit_for_bit(net33, path):
    """The ddpg controller hands the encoder its windows channels-last (MGASTGCN.channels_last):
    the same numbers as forward, to the last bit, with and without autograd (the cached
    weights-only tensors of inference: kron(W_T, I), V_s and b_s, the time-conv matrix)."""
    torch.manual_seed(3)
    enc = encoder_for(net33)
    xs = _inputs(enc.config, 3, seed=4)
    last = [x.transpose(2, 3).contiguous() for x in xs]
    want = enc(*xs)
    assert torch.equal(enc.channels_last(*last), want)
    with torch.no_grad():
        assert torch.equal(enc(*xs), want)
        assert torch.equal(enc.channels_last(*last), want)      # from the caches, twice
        assert torch.equal(enc.channels_last(*last), want)
    with torch.no_grad():
        for p in enc.parameters():                               # new weights: caches renewed
            p.mul_(0.5)
        moved = enc.channels_last(*last)
    assert not torch.equal(moved, want) and torch.equal(enc(*xs).detach(), moved)


# --- temporal convolution ----------------------------------------------------------------

@pytest.mark.parametrize("n_steps, stride", [(8, 1), (16, 2), (15, 2), (32, 8), (16, 4), (10, 4)])
def test_time_conv_is_a_convolution(n_steps, stride):
    torch.manual_seed(0)
    conv = stblock._TimeConv(n_steps, 3, 5, stride=stride)
    x = torch.randn(2, 4, n_steps, 3)
    weight = conv.weight.permute(2, 1, 0)                             # (C_out, C_in, kernel)
    flat = x.permute(0, 1, 3, 2).reshape(8, 3, n_steps)
    if stride < 3:                                                   # kernel 3, padding 1
        want = torch.nn.functional.conv1d(flat, weight, conv.bias, stride=stride, padding=1)
    else:                                                            # patches ending on the last step
        padded = torch.nn.functional.pad(flat, (conv.front, 0))
        want = torch.nn.functional.conv1d(padded, weight, conv.bias, stride=stride)
    want = want.view(2, 4, 5, -1).permute(0, 1, 3, 2)
    assert torch.allclose(conv(x), want, atol=1e-5)
    assert conv(x).shape[2] == -(-n_steps // stride)
    with torch.no_grad():                                            # the cached matrix ...
        assert torch.allclose(conv(x), want, atol=1e-5)
        conv.weight.mul_(2.0)                                        # ... follows the weights
        conv.bias.mul_(2.0)
        assert torch.allclose(conv(x), 2 * want, atol=1e-5)


# --- configuration, checkpoints, determinism ---------------------------------------------

def test_config_round_trip_and_rejects_unknown_keys():
    config = EncoderConfig(n_nodes=118, n_features=12, time_strides=(4, 2, 1), attention_scope="all")
    d = config.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert EncoderConfig.from_dict(d) == config
    assert EncoderConfig.from_dict(json.loads(json.dumps(d))) == config
    with pytest.raises(ValueError, match="unknown keys.*'width'"):
        EncoderConfig.from_dict({**d, "width": 3})
    with pytest.raises(ValueError, match="missing keys.*'time_strides'"):
        EncoderConfig.from_dict({key: value for key, value in d.items() if key != "time_strides"})
    with pytest.raises(ValueError, match="grains.*time_strides"):
        EncoderConfig(n_nodes=33, n_features=10, grains=(32, 16), time_strides=(0, 1, 1))
    with pytest.raises(ValueError, match="attention_scope"):
        EncoderConfig(n_nodes=33, n_features=10, attention_scope="near")


def test_same_seed_same_output(net33):
    outputs = []
    for _ in range(2):
        torch.manual_seed(7)
        enc = encoder_for(net33)
        outputs.append(enc(*_inputs(enc.config, 3)))
    assert torch.equal(outputs[0], outputs[1])
    torch.manual_seed(8)
    assert not torch.equal(encoder_for(net33)(*_inputs(enc.config, 3)), outputs[0])


def test_state_dict_round_trip(net33):
    torch.manual_seed(0)
    enc = encoder_for(net33)
    torch.manual_seed(1)
    other = encoder_for(net33)
    xs = _inputs(enc.config, 2)
    other.load_state_dict(enc.state_dict())
    assert torch.equal(other(*xs), enc(*xs))
    rebuilt = MGASTGCN(EncoderConfig.from_dict(enc.config.to_dict()), enc.cheb)
    rebuilt.load_state_dict(enc.state_dict())
    assert torch.equal(rebuilt(*xs), enc(*xs))


def test_wrong_input_shape_names_the_grain(net33):
    enc = encoder_for(net33)
    xs = _inputs(enc.config, 2)
    with pytest.raises(ValueError, match="x_daily"):
        enc(xs[0], xs[1][..., :8], xs[2])


# --- learning ----------------------------------------------------------------------------

def test_encoder_learns_from_its_input(net33):
    """Encoder + linear head learn a network-wide voltage level carried by the latest recent
    step, on fresh samples; with that input replaced by noise the prediction is lost."""
    torch.manual_seed(0)
    enc = encoder_for(net33)
    head = torch.nn.Linear(enc.config.out_dim, 1)
    gen = torch.Generator().manual_seed(1)

    def batch(n):
        xs = _inputs(enc.config, n, seed=int(torch.randint(0, 2**31, (1,), generator=gen)))
        level = torch.randn(n, generator=gen)
        xs[0][:, :, 0, -1] = level[:, None] + 0.3 * xs[0][:, :, 0, -1]
        return xs, level[:, None]

    opt = torch.optim.Adam(list(enc.parameters()) + list(head.parameters()), lr=3e-3)
    for _ in range(150):
        xs, target = batch(16)
        loss = torch.nn.functional.mse_loss(head(enc(*xs)), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        xs, target = batch(256)
        held_out = torch.nn.functional.mse_loss(head(enc(*xs)), target) / target.var()
        xs[0][:, :, 0, -1] = torch.randn(256, 33, generator=gen)
        blind = torch.nn.functional.mse_loss(head(enc(*xs)), target) / target.var()
    assert held_out < 0.3 < 0.6 < blind
