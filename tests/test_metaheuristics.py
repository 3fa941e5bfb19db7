"""HHO and GWO of twin.controllers.metaheuristics: the papers' benchmark quality, reproducibility and the batching contract."""

from __future__ import annotations

import numpy as np
import pytest

from twin.controllers.metaheuristics import OptimizeResult, grey_wolf, harris_hawks

ALGORITHMS = {"hho": harris_hawks, "gwo": grey_wolf}
SEEDS = range(5)
D_BENCH = 30
N_POP, N_ITER = 30, 500                       # both papers: 30 agents, 500 iterations


def sphere(x: np.ndarray) -> np.ndarray:
    """F1 of both papers, minimum 0 at 0."""
    return np.sum(x * x, axis=1)


def rastrigin(x: np.ndarray) -> np.ndarray:
    """F9 of both papers, minimum 0 at 0."""
    return np.sum(x * x - 10.0 * np.cos(2.0 * np.pi * x) + 10.0, axis=1)


BENCH = {"sphere": (sphere, 100.0), "rastrigin": (rastrigin, 5.12)}

# Thresholds of test_paper_benchmark, (bound on every seed, bound on the mean over SEEDS).
THRESHOLDS = {
    ("hho", "sphere"): (1e-85, 1e-91),
    ("hho", "rastrigin"): (1e-8, 1e-8),
    ("gwo", "sphere"): (1e-24, 6.59e-26),
    ("gwo", "rastrigin"): (50.0, 20.0),
}


class Counter:
    """Wraps a fitness; records every batch it is called with."""

    def __init__(self, f):
        self.f = f
        self.batches: list[np.ndarray] = []

    def __call__(self, x):
        assert x.ndim == 2 and x.shape[0] >= 1
        self.batches.append(np.array(x))
        return self.f(x)

    @property
    def calls(self) -> int:
        return len(self.batches)

    @property
    def rows(self) -> int:
        return sum(b.shape[0] for b in self.batches)


def _run(name, f, lo, hi, seed=0, **kw) -> OptimizeResult:
    return ALGORITHMS[name](f, lo, hi, rng=np.random.default_rng(seed), **kw)


def _box(d: int = 8):
    lo = np.linspace(-3.0, 0.0, d)
    hi = lo + np.linspace(0.5, 4.0, d)
    return lo, hi


@pytest.mark.parametrize("func", list(BENCH))
@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_paper_benchmark(name, func):
    """30-D sphere (F1, [-100, 100]^30) and Rastrigin (F9, [-5.12, 5.12]^30), 30 agents x 500 iterations, seeds 0-4.

    What the papers report (30 runs; figures as recalled, not re-checked against the PDFs):

    - HHO (Heidari et al. 2019): F1 average 3.95e-97 (std 1.72e-96) in the 30-D
      comparison table; 1.06e-94 is also quoted as its F1 figure. F9: 0 (std 0).
    - GWO (Mirjalili et al. 2014), Table of unimodal/multimodal results: F1
      6.59e-28 (std 6.34e-05), F9 0.310521 (std 47.35612). Both stds are
      impossible for non-negative values with those means (std <= mean sqrt(30)),
      so only the means are used.

    Allowed: HHO sphere every seed < 1e-85 and mean < 1e-91 (1000 x 1.06e-94);
    HHO Rastrigin every seed < 1e-8 (the paper's 0 up to rounding). GWO sphere
    every seed < 1e-24 and mean < 6.59e-26 (the paper's mean / 100: this
    implementation keeps the true best three as leaders, as the paper's text
    says, and reaches ~1e-31; the authors' MATLAB leader update gives ~1e-27).
    GWO Rastrigin every seed < 50 (about the paper's mean + 1 std) and mean < 20,
    generous against the paper's 0.31 because GWO stalls in a local minimum of
    Rastrigin in some runs (seeds 0-4 give 0 to 16 here).

    These bounds can fail: random search with the same budget (15030 uniform
    points) reaches only ~4e4 on the sphere and ~310-370 on Rastrigin, see
    :func:`test_thresholds_reject_random_search`. Broken variants checked by
    hand: HHO without the decay of E, without the greedy choice of the dives or
    with the rabbit never updated, and GWO with the leaders never updated, fail.
    Some do not (HHO with a scalar X_m or without the Levy step, GWO with a = 2
    throughout or alpha alone): on functions centred at the origin the
    algorithms' bias towards the origin does the work (see the module
    docstring), so these tests check the papers' figures, not every equation.
    """
    f, b = BENCH[func]
    lo, hi = np.full(D_BENCH, -b), np.full(D_BENCH, b)
    best = np.array([_run(name, f, lo, hi, seed=s, n_pop=N_POP, n_iter=N_ITER).f for s in SEEDS])
    each, mean = THRESHOLDS[name, func]
    assert np.all(best >= 0.0)
    assert np.all(best < each), best
    assert best.mean() < mean, best


@pytest.mark.parametrize("func", list(BENCH))
def test_thresholds_reject_random_search(func):
    """Uniform random search with the budget of test_paper_benchmark misses every per-seed bound by a factor > 5."""
    f, b = BENCH[func]
    n = N_POP * (N_ITER + 1)
    loosest = max(THRESHOLDS[name, func][0] for name in ALGORITHMS)
    for s in SEEDS:
        rng = np.random.default_rng(s)
        x = rng.uniform(-b, b, (n, D_BENCH))
        assert f(x).min() > 5.0 * loosest


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_same_seed_same_result_other_seed_other_result(name):
    lo, hi = _box()
    f = lambda x: rastrigin(x - 0.3)  # noqa: E731
    a, b = _run(name, f, lo, hi, seed=7), _run(name, f, lo, hi, seed=7)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.history, b.history)
    assert a.f == b.f and a.n_evals == b.n_evals
    c = _run(name, f, lo, hi, seed=8)
    assert not np.array_equal(a.history, c.history)
    assert not np.array_equal(a.x, c.x)


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_bounds_respected_and_fixed_dims_stay_fixed(name):
    lo, hi = _box(10)
    fixed = np.array([1, 4, 9])
    hi[fixed] = lo[fixed]
    # optimum far outside the box in every dimension: the search pushes against the bounds
    f = Counter(lambda x: sphere(x - 50.0))
    res = _run(name, f, lo, hi, n_pop=20, n_iter=40)
    every = np.concatenate(f.batches)
    assert np.all(every >= lo) and np.all(every <= hi)
    assert np.all(every[:, fixed] == lo[fixed])
    assert np.all(res.x >= lo) and np.all(res.x <= hi)
    assert np.array_equal(res.x[fixed], lo[fixed])
    np.testing.assert_allclose(res.x, hi, atol=1e-6)   # the corner nearest the optimum


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_all_dims_fixed(name):
    lo = np.array([0.5, -1.0, 2.0])
    res = _run(name, sphere, lo, lo.copy(), n_pop=5, n_iter=3)
    assert np.array_equal(res.x, lo)
    assert res.f == sphere(lo[None])[0]


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_init_at_the_optimum_is_returned(name):
    lo, hi = np.full(6, -5.0), np.full(6, 5.0)
    res = _run(name, sphere, lo, hi, n_pop=10, n_iter=20, init=np.zeros((1, 6)))
    assert res.history[0] == 0.0
    assert res.f == 0.0
    assert np.array_equal(res.x, np.zeros(6))


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_init_rows_replace_the_first_members_clipped(name):
    lo, hi = _box(4)
    init = np.array([lo - 10.0, hi + 10.0, (lo + hi) / 2])
    f = Counter(sphere)
    _run(name, f, lo, hi, n_pop=6, n_iter=2, init=init)
    first = f.batches[0]
    assert first.shape == (6, 4)
    assert np.array_equal(first[:3], np.clip(init, lo, hi))
    # the random members are those of a run without init: the random stream does not depend on it
    g = Counter(sphere)
    _run(name, g, lo, hi, n_pop=6, n_iter=2)
    assert np.array_equal(first[3:], g.batches[0][3:])
    with pytest.raises(ValueError):
        _run(name, sphere, lo, hi, n_pop=2, n_iter=2, init=init)
    with pytest.raises(ValueError):
        _run(name, sphere, lo, hi, n_pop=6, n_iter=2, init=np.zeros((1, 5)))


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_history_evals_and_calls(name):
    lo, hi = _box()
    n_pop, n_iter = 12, 25
    f = Counter(lambda x: rastrigin(x - 0.3))
    res = _run(name, f, lo, hi, n_pop=n_pop, n_iter=n_iter)
    assert res.history.shape == (n_iter + 1,)
    assert np.all(np.diff(res.history) <= 0.0)
    assert res.history[-1] == res.f
    assert res.f == f.f(res.x[None])[0]
    assert res.history[0] == f.f(f.batches[0]).min()
    assert res.n_evals == f.rows
    assert f.batches[0].shape[0] == n_pop
    if name == "gwo":
        assert f.calls == 1 + n_iter
        assert res.n_evals == n_pop * (1 + n_iter)
    else:
        # one call with every hawk's move and every Y, one with the Zs of the failed dives
        assert 1 + n_iter <= f.calls <= 1 + 2 * n_iter
        assert n_pop * (1 + n_iter) <= res.n_evals <= n_pop * (1 + 2 * n_iter)
        assert all(b.shape[0] == n_pop for b in f.batches[:2])


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_zero_iterations_returns_the_initial_best(name):
    lo, hi = _box()
    f = Counter(sphere)
    res = _run(name, f, lo, hi, n_pop=7, n_iter=0)
    assert f.calls == 1 and res.n_evals == 7
    assert res.history.shape == (1,)
    assert res.f == sphere(f.batches[0]).min()


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_nan_fitness_counts_as_worst(name):
    lo, hi = np.full(4, -1.0), np.full(4, 1.0)
    f = lambda x: np.where(x[:, 0] > 0.0, np.nan, sphere(x))  # noqa: E731
    res = _run(name, f, lo, hi, n_pop=10, n_iter=20)
    assert np.isfinite(res.f) and res.x[0] <= 0.0
    assert np.all(np.isfinite(res.history))


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_fitness_that_writes_into_its_argument_does_not_corrupt_the_search(name):
    lo, hi = _box()

    def f(x):
        v = sphere(x)
        x[:] = 1e9
        return v

    res = _run(name, f, lo, hi, n_pop=10, n_iter=10)
    assert np.all(res.x >= lo) and np.all(res.x <= hi)
    assert res.f == sphere(res.x[None])[0]


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_bad_arguments(name):
    lo, hi = _box(3)
    with pytest.raises(ValueError):
        _run(name, sphere, hi, lo)                                  # lower > upper
    with pytest.raises(ValueError):
        _run(name, sphere, lo, hi[:2])
    with pytest.raises(ValueError):
        _run(name, lambda x: sphere(x)[:-1], lo, hi)                # wrong fitness shape
    with pytest.raises(TypeError):
        ALGORITHMS[name](sphere, lo, hi, rng=0)
    with pytest.raises(ValueError):
        _run(name, sphere, lo, hi, n_pop=0)
    with pytest.raises(ValueError):
        _run(name, sphere, lo, hi, n_iter=-1)


def test_the_pack_move_is_numpys_arithmetic_bit_for_bit():
    """GWO's compiled move gives what numpy's whole-array expressions of Eqs. (3.3)-(3.7)
    give, bit for bit, on boxes with fixed dimensions and on points of many magnitudes."""
    from twin.controllers.metaheuristics import _gwo_move
    rng = np.random.default_rng(17)
    for n_pop, dim in ((30, 34), (5, 1), (7, 12)):
        scale = 10.0 ** rng.integers(-300, 300, dim)
        lo, hi = -scale, scale * rng.uniform(0.5, 2.0, dim)
        lo[::3] = hi[::3] = rng.uniform(-1, 1, lo[::3].size)           # fixed dimensions
        x = np.clip(rng.uniform(-2, 2, (n_pop, dim)) * scale, lo, hi)
        leaders = np.clip(rng.uniform(-2, 2, (3, dim)) * scale, lo, hi)
        for a in (2.0, 1.3, 2.0 * (1 - 49 / 50), 0.0):
            r = rng.random((2, 3, n_pop, dim))
            big_a = 2.0 * a * r[0] - a
            d = np.abs(2.0 * r[1] * leaders[:, None, :] - x) * big_a
            xk = leaders[:, None, :] - d
            want = np.clip((xk[0] + xk[1] + xk[2]) / 3.0, lo, hi)
            got = _gwo_move(r, a, leaders, x, lo, hi, np.empty((n_pop, dim)))
            assert got.tobytes() == want.tobytes()


def test_the_new_leaders_are_those_of_a_stable_sort_of_the_pool():
    """GWO's compiled choice of leaders picks the rows ``np.argsort(kind="stable")[:3]`` of
    the pool (old leaders first) picks: ties to the earlier row, +inf and NaN last."""
    from twin.controllers.metaheuristics import _gwo_lead
    rng = np.random.default_rng(5)
    for trial in range(200):
        n_pop, dim = int(rng.integers(3, 12)), int(rng.integers(1, 5))
        leaders, x = rng.normal(size=(3, dim)), rng.normal(size=(n_pop, dim))
        # few distinct values: many ties, between old and new and among the new
        pool_f = rng.choice([-1.0, 0.0, 0.5, 2.0, np.inf, np.nan], 3 + n_pop,
                            p=[0.2, 0.25, 0.2, 0.15, 0.1, 0.1])
        if trial % 4 == 0:
            pool_f = rng.normal(size=3 + n_pop)
        top = np.argsort(pool_f, kind="stable")[:3]
        got, got_f = _gwo_lead(leaders, pool_f[:3].copy(), x, pool_f[3:].copy())
        assert got.tobytes() == np.concatenate((leaders, x))[top].tobytes()
        assert got_f.tobytes() == pool_f[top].tobytes()


def test_the_hawks_move_is_numpys_arithmetic_bit_for_bit():
    """HHO's compiled move gives what numpy's whole-array expressions of Eqs. (1), (4)-(7)
    and (12) give, clipped, bit for bit: every strategy, fixed dimensions (a box of -0.0 to
    0.0, as the controllers' box coordinates make them) and points of many magnitudes."""
    from twin.controllers.metaheuristics import _clip, _hho_move
    rng = np.random.default_rng(23)
    for n_pop, dim in ((30, 68), (4, 1), (9, 7)):
        scale = 10.0 ** rng.integers(-200, 200, dim)
        lo, hi = -scale, scale * rng.uniform(0.5, 2.0, dim)
        lo[::3], hi[::3] = -0.0, 0.0                                   # fixed dimensions
        span = hi - lo
        for t in (0, 10, 30, 49):
            x = np.clip(rng.uniform(-2, 2, (n_pop, dim)) * scale, lo, hi)
            rabbit = x[int(rng.integers(n_pop))].copy()
            u = rng.random((9, n_pop))
            e = 2.0 * (2.0 * u[0] - 1.0) * (1.0 - t / 50)
            jump = 2.0 * (1.0 - u[1])
            q, r, r1, r2, r3, r4 = u[2:8]
            pick = np.minimum((u[8] * n_pop).astype(np.intp), n_pop - 1)
            x_m = x.sum(axis=0) / n_pop
            abs_e = np.abs(e)
            explore, soft = abs_e >= 1.0, abs_e >= 0.5
            dive = ~explore & (r < 0.5)
            besiege = ~explore & ~dive
            base = rabbit - np.where((besiege & soft)[:, None], x, 0.0)
            jj = np.where(besiege & ~soft, 1.0, jump)[:, None]
            ref = np.where((dive & ~soft)[:, None], x_m, x)
            want = base - e[:, None] * np.abs(jj * rabbit - ref)
            xr = x[pick]
            perch = xr - r1[:, None] * np.abs(xr - 2.0 * r2[:, None] * x)
            tree = (rabbit - x_m) - r3[:, None] * (lo + r4[:, None] * span)
            want = _clip(np.where(explore[:, None], np.where((q >= 0.5)[:, None], perch, tree),
                                  want), lo, hi)
            got = _hho_move(e, jump, q, r1, r2, r3, r4, pick, explore, soft, dive, besiege, x,
                            x_m, rabbit, lo, hi, span, np.empty((n_pop, dim)))
            assert got.tobytes() == want.tobytes()
