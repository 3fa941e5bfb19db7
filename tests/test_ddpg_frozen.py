"""The frozen policy's inference engine (controllers/ddpg/frozen.py) against the torch path.

The engine is the same model in another summation order, so its actions are compared within
a tolerance: TOL, about 10x the largest difference measured over 2000 hours of year_118
(docs/ddpg.md, "Cost"). Where it does not apply, the controller falls back to torch, bit for
bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from twin.build import build  # noqa: E402
from twin.controllers.ddpg.astgcn import MGASTGCN, EncoderConfig  # noqa: E402
from twin.controllers.ddpg.controller import DDPGController  # noqa: E402
from twin.controllers.ddpg.frozen import FrozenPolicy  # noqa: E402
from twin.controllers.ddpg.networks import Actor, Normaliser, Policy, chebyshev_of  # noqa: E402
from twin.grid import load_case  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402

SCENARIOS = Path(__file__).parents[1] / "scenarios"
TOL = 2e-5
"""Largest |action difference| allowed between the engine and the torch path (tanh units)."""


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _policy(net, seed: int, **overrides) -> Policy:
    """A policy of random weights (every parameter drawn, biases and attention included)."""
    torch.manual_seed(seed)
    cfg = EncoderConfig(n_nodes=net.n_bus, n_features=12 if net.n_bus == 118 else 8,
                        **{"cheb_filters": 4, "time_filters": 8, "node_dim": 4, "out_dim": 16,
                           **overrides})
    enc = MGASTGCN(cfg, chebyshev_of(net, cfg.k))
    with torch.no_grad():
        for p in enc.parameters():
            p.copy_(torch.randn(p.shape) * 0.5)
    n, f = cfg.n_nodes, cfg.n_features
    keep = np.ones((n, f), bool)
    actor = Actor(n * f + cfg.out_dim, (32, 32), 2 * net.n_gen)
    with torch.no_grad():
        for p in actor.parameters():                    # O(1) pre-activations, tanh unsaturated
            p.copy_(torch.randn(p.shape) / np.sqrt(p.shape[-1]))
    return Policy(enc, actor, Normaliser(np.zeros((n, f)), np.ones((n, f))), keep).eval()


def _windows(policy: Policy, seed: int):
    """x (1, K) and channels-last windows (1, N, T, F') from a seeded numpy Generator."""
    rng = np.random.default_rng(seed)
    cfg = policy.encoder.config
    x = torch.from_numpy(rng.standard_normal((1, int(policy.flat_keep.numel()))).astype(np.float32))
    wins = [torch.from_numpy(rng.standard_normal((1, cfg.n_nodes, t, cfg.n_features))
                             .astype(np.float32)) for t in cfg.grains]
    return x, wins


def _time_major(wins):
    return [w.transpose(1, 2).contiguous() for w in wins]


def _torch_action(policy: Policy, x, wins) -> np.ndarray:
    with torch.no_grad():
        return policy.actor(x, policy.encoder.channels_last(*wins)).numpy()


@pytest.mark.parametrize("case,overrides", [
    ("ieee33", {}),
    ("ieee33", {"n_blocks": 2}),                      # blocks of stride 1 after a strided one
    ("ieee33", {"attention": False}),                 # the Conv-DRL ablation: E = I, S uniform
    ("ieee33", {"time_strides": (2, 1, 3), "grains": (8, 6, 5)}),   # kernel-3 and padded patch
    ("ieee118", {}),
])
def test_engine_is_the_torch_forward_within_rounding(case, overrides):
    net = load_case(case)
    policy = _policy(net, seed=3, **overrides)
    engine = FrozenPolicy.of(policy)
    assert engine is not None
    for seed in range(3):
        x, wins = _windows(policy, seed)
        want = _torch_action(policy, x, wins)
        got = engine(x, *_time_major(wins))
        assert got.shape == want.shape and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
        np.testing.assert_array_equal(engine(x, *_time_major(wins)), got)   # no state kept
        assert np.abs(want).max() > 0.1 and np.median(np.abs(want)) < 0.99   # not 0, not +-1


def test_engine_declines_what_it_does_not_cover():
    net = load_case("ieee33")
    assert FrozenPolicy.of(_policy(net, seed=0, attention_scope="all")) is None
    policy = _policy(net, seed=0)
    policy.actor.net = torch.nn.Sequential(*policy.actor.net[:-1], torch.nn.Tanh())
    assert FrozenPolicy.of(policy) is None


def test_engine_reads_the_weights_once():
    """The engine keeps the weights it was built with (the traced path freezes them too)."""
    net = load_case("ieee33")
    policy = _policy(net, seed=1)
    engine = FrozenPolicy.of(policy)
    assert engine is not None
    x, wins = _windows(policy, 0)
    before = engine(x, *_time_major(wins))
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(2.0)
    np.testing.assert_array_equal(engine(x, *_time_major(wins)), before)


def test_engine_reads_its_inputs_in_place_and_returns_a_new_action():
    """Called again with the same tensors (the controller's work arrays), the engine reads
    their new values through the views it made on the first call; other tensors are taken up
    as they come; each call returns an array of its own."""
    net = load_case("ieee33")
    policy = _policy(net, seed=2)
    engine = FrozenPolicy.of(policy)
    assert engine is not None
    xa, wins_a = _windows(policy, 0)
    xb, wins_b = _windows(policy, 1)
    a, b = _time_major(wins_a), _time_major(wins_b)
    want_a = engine(xa.clone(), *(w.clone() for w in a))
    want_b = engine(xb.clone(), *(w.clone() for w in b))
    assert not np.array_equal(want_a, want_b)
    x, work = xa.clone(), [w.clone() for w in a]
    got_a = engine(x, *work)
    x.copy_(xb)
    for w, new in zip(work, b):
        w.copy_(new)
    got_b = engine(x, *work)                                  # the same tensors, new values
    np.testing.assert_array_equal(got_a, want_a)              # not overwritten by the next call
    np.testing.assert_array_equal(got_b, want_b)
    np.testing.assert_array_equal(engine(xa, *a), want_a)     # and other tensors again


def test_engine_refuses_a_strided_window_naming_its_shape():
    net = load_case("ieee33")
    policy = _policy(net, seed=0)
    engine = FrozenPolicy.of(policy)
    assert engine is not None
    x, wins = _windows(policy, 0)
    recent, daily, weekly = _time_major(wins)
    t, n, f = recent.shape[1:]
    with pytest.raises(ValueError, match=rf"contiguous float32 tensor of \(B, {t}, {n}, {f}\), "
                                         r"got torch.float32 .*\(strided\)"):
        engine(x, wins[0].transpose(1, 2), daily, weekly)
    with pytest.raises(ValueError, match=r"the state must be a contiguous float32 tensor"):
        engine(x.double(), recent, daily, weekly)


def _structure(t):
    """A numba argument type with what would make a second compile of the same structure
    taken out: an array's layout and read-only flag, a literal's value."""
    from numba.core import types

    t = types.unliteral(t)
    if isinstance(t, types.Array):
        return ("array", str(t.dtype), t.ndim)
    if isinstance(t, types.BaseTuple):
        return tuple(_structure(e) for e in t.types)
    return str(t)


def test_each_kernel_compiles_once():
    """Every kernel of the engine has one compiled signature per structure of its arguments
    after engines of two networks and the block variants have run (a second one would be a
    second compile on a machine's first run: a literal constant argument, a read-only or
    strided array). Other tests in this process may have compiled other structures (an actor
    of another depth is another tuple type); those are one signature each too."""
    from numba.core.dispatcher import Dispatcher

    from twin.controllers.ddpg import frozen

    for case, overrides in [("ieee33", {"attention": False}), ("ieee33", {"n_blocks": 2}),
                            ("ieee118", {})]:
        policy = _policy(load_case(case), seed=4, **overrides)
        engine = FrozenPolicy.of(policy)
        assert engine is not None
        x, wins = _windows(policy, 0)
        engine(x, *_time_major(wins))
    kernels = {name: obj.signatures for name, obj in vars(frozen).items()
               if isinstance(obj, Dispatcher) and name != "fill_window"}
    assert set(kernels) == {"_temporal", "_graph", "_finish", "_head"}
    for name, sigs in kernels.items():
        shapes = [tuple(_structure(t) for t in sig) for sig in sigs]
        assert sigs and len(set(shapes)) == len(shapes), f"{name}: {sigs}"


def _run(hours: int, seeds, **params):
    scenario = load_scenario(SCENARIOS / "year_118.yaml", hours=hours)
    tw = build(scenario, seeds=seeds, controller="ddpg", controller_params=params)
    tw.setup()
    seen: list[np.ndarray] = []
    tw.run(hours, [lambda t, out: seen.append(np.array(tw.controller.last_action))])
    return tw.controller, np.stack(seen)


def test_shipped_policy_on_year_118_hours_within_rounding():
    """The controller's own windows (time-major for the engine) give the torch path's action
    within TOL, hour by hour, on the shipped ieee118 policy, and the engine is what acted."""
    hours = 24
    tw = build(load_scenario(SCENARIOS / "year_118.yaml", hours=hours), controller="ddpg")
    tw.setup()
    ctrl = tw.controller
    frozen, worst, calls = ctrl._frozen, [0.0], [0]
    assert frozen is not None

    def both(x, recent, daily, weekly):
        got = frozen(x, recent, daily, weekly)
        want = ctrl._forward([x, *(w.transpose(1, 2).contiguous() for w in (recent, daily, weekly))])
        worst[0] = max(worst[0], float(np.abs(got - want.numpy()).max()))
        calls[0] += 1
        return got

    ctrl._frozen = both                                             # type: ignore[assignment]
    tw.run(hours)
    assert calls[0] == hours and ctrl._work.layout == "time"
    assert worst[0] <= TOL


def test_a_batch_acts_on_each_scenario_as_alone_bit_for_bit():
    """With the engine on, a batch of two scenarios decides for each as that scenario alone
    does, bit for bit (the twin's batched-equals-lone rule: the engine runs row by row);
    ``engine: torch`` never builds the engine and keeps the channels-last torch path."""
    ctrl_f, a_f = _run(3, [118, 119])
    alone = [_run(3, [seed])[1] for seed in (118, 119)]
    assert ctrl_f._frozen is not None and ctrl_f._work is not None
    assert ctrl_f._work.layout == "time" and a_f.shape[1] == 2
    np.testing.assert_array_equal(a_f, np.concatenate(alone, axis=1))
    ctrl_t, a_t = _run(3, [118, 119], engine="torch")
    assert ctrl_t._frozen is None and ctrl_t._work is not None and ctrl_t._work.layout == "bus"
    assert not np.array_equal(a_t, a_f)                   # another summation order


def test_bad_engine_is_refused_naming_the_choices():
    net = load_case("ieee118")
    with pytest.raises(ValueError, match=r"engine must be one of \('frozen', 'torch'\), got 'numba'"):
        DDPGController(net, engine="numba")


def test_window_runs_cover_the_kept_entries_in_order():
    """Each run is a stretch of consecutive kept entries: together they are flat_keep, each
    run's source the entry's place among the kept ones."""
    from twin.controllers.ddpg.frozen import window_runs

    keep = np.array([[1, 1, 0, 1], [1, 0, 0, 0], [0, 0, 1, 1]], dtype=bool)
    np.testing.assert_array_equal(window_runs(keep), [[0, 0, 2], [2, 3, 2], [4, 10, 2]])
    assert window_runs(np.zeros((2, 3), dtype=bool)).shape == (0, 3)


@pytest.mark.parametrize("hours", [3, 530])
def test_engine_windows_are_the_plain_gather_bit_for_bit(hours):
    """The engine's time-major windows (fill_window, run by run from the history) are the plain
    construction: each window hour's kept entries put at flat_keep in a zero (T, N F') row,
    before a full history (the oldest hour padding) and after it wraps."""
    tw = build(load_scenario(SCENARIOS / "short_33.yaml", hours=hours), controller="ddpg")
    tw.setup()
    tw.run(hours)
    ctrl = tw.controller
    work = ctrl._work
    assert work is not None and work.layout == "time"
    got = [w.clone() for w in ctrl._windows(work)[1:]]
    n, f = ctrl.policy.keep.shape
    pos = np.maximum(ctrl._filled - 1 - np.concatenate(ctrl.offsets), 0) % ctrl.span
    packed = torch.from_numpy(ctrl._hist[:, pos])
    full = torch.zeros((1, pos.size, n * f)).index_copy_(2, torch.as_tensor(ctrl.flat_keep),
                                                          packed)
    want = full.view(1, pos.size, n, f).split([o.size for o in ctrl.offsets], dim=1)
    for g, w in zip(got, want):
        assert torch.equal(g, w)
