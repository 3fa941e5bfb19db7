"""Harris hawks optimisation and the grey wolf optimizer, batched, in numpy (each pack's move in
one compiled pass, :func:`_hho_move` and :func:`_gwo_move`, numpy's arithmetic in its order;
GWO's new leaders by :func:`_gwo_lead`, a stable sort's first three).

Both minimise a ``fitness`` over a box ``lower <= x <= upper``. ``fitness``
takes a whole population, an array (P, D), and returns (P,) values: in twin one
call is one batched AC power flow of every candidate, so each optimizer calls it
as few times per iteration as its equations allow, never row by row. Every
candidate is clipped into the box before it is evaluated; a dimension with
``lower == upper`` is a fixed variable and stays at its value. A NaN fitness
(a failed power flow) counts as ``+inf``. Every random number is drawn from the
``rng`` passed in, so a seed gives the same result bit for bit. The defaults,
30 agents and 50 iterations, are the controllers' budget per hour; the papers'
benchmarks use 30 agents and 500 iterations.

What each algorithm computes
----------------------------
:func:`harris_hawks`, HHO (Heidari et al., 2019, "Harris hawks optimization:
Algorithm and applications", FGCS 97). The rabbit ``X_rabbit`` is the best
point found so far. Each iteration t = 0..T-1 and hawk i draw
``E0 ~ U(-1, 1)`` and the escaping energy ``E = 2 E0 (1 - t/T)``, Eq. (3), and
the jump strength ``J = 2 (1 - r5)``:

- ``|E| >= 1``, exploration, Eq. (1): with q >= 0.5 perch on a random hawk,
  ``X_rand - r1 |X_rand - 2 r2 X|``; with q < 0.5
  ``(X_rabbit - X_m) - r3 (LB + r4 (UB - LB))``, where ``X_m`` is the mean
  position of the hawks, Eq. (2), taken per dimension: a (D,) vector.
- ``|E| < 1``, exploitation, by the chance r of escaping and by |E|:

  - r >= 0.5, |E| >= 0.5, soft besiege, Eqs. (4)-(5):
    ``(X_rabbit - X) - E |J X_rabbit - X|``;
  - r >= 0.5, |E| < 0.5, hard besiege, Eq. (6): ``X_rabbit - E |X_rabbit - X|``;
  - r < 0.5, |E| >= 0.5, soft besiege with progressive rapid dives, Eqs.
    (7)-(10): ``Y = X_rabbit - E |J X_rabbit - X|``, ``Z = Y + S * LF(D)``
    with ``S ~ U(0, 1)^D`` and the Levy flight of Eq. (9),
    ``LF = 0.01 u sigma / |v|^(1/beta)``, ``u, v ~ N(0, 1)`` (Mantegna's
    method, as the authors' code draws them; the text of Eq. (9) says "random
    values inside (0,1)"), beta = 1.5;
  - r < 0.5, |E| < 0.5, hard besiege with progressive rapid dives, Eqs.
    (11)-(13): the same with ``Y = X_rabbit - E |J X_rabbit - X_m|``.

  A diving hawk moves to Y if F(Y) < F(X), else to Z if F(Z) < F(X), else stays
  (Eqs. (10), (11)); every other hawk moves unconditionally, as in the paper.

Per iteration HHO calls ``fitness`` at most twice: once on the moved hawks and
all Y candidates together, once on the Z candidates of the dives whose Y failed
(skipped when there are none). All hawks move from the population X(t) of the
iteration's start (X_rand and X_m included), as the equations are written; the
authors' MATLAB code updates hawks in place one after the other.

mealpy's and NiaPy's HHO compute X_m as ``np.mean`` over the whole population
array, one scalar averaged over hawks *and* dimensions, against Eq. (2), which
averages the hawks' positions dimension by dimension (and the authors' MATLAB
``mean(X)``, column-wise). On a box that is not symmetric per dimension, as a
power system's setpoints are not, the scalar mean pulls every variable towards
the same value.

:func:`grey_wolf`, GWO (Mirjalili, Mirjalili & Lewis, 2014, "Grey Wolf
Optimizer", Adv. Eng. Softw. 69). alpha, beta and delta are the three best
points found so far. Each iteration ``a = 2 (1 - t/T)`` decreases linearly from
2 towards 0, and every wolf and dimension draw ``A = 2 a r1 - a``, Eq. (3.3),
and ``C = 2 r2``, Eq. (3.4), once per leader; ``D_k = |C_k X_k - X|``, Eq. (3.5),
``X_k' = X_k - A_k D_k``, Eq. (3.6), for k = alpha, beta, delta (Eqs. (3.1)-(3.2)
applied to each leader), and ``X(t+1) = (X_alpha' + X_beta' + X_delta') / 3``,
Eq. (3.7). The new pack is evaluated in one call and the leaders are the best
three of the old leaders and the new pack: "the first three best solutions
obtained so far", as the paper's text says. (The authors' MATLAB code replaces
alpha without demoting the old alpha to beta; on the 30-D benchmarks that
reproduces the paper's sphere figure, ~1e-27, where the best three reach
~1e-31, and does better on Rastrigin, mean ~3 against ~8 over 20 seeds.)
GWO calls ``fitness`` exactly ``1 + n_iter`` times.

Both papers benchmark on functions whose optimum is the origin, and both
algorithms are biased towards the origin: Eq. (4) sends a hawk close to the
rabbit to about ``-E |J X_rabbit - X|``, near 0, and ``J X_rabbit`` and GWO's
``C X_k`` scale positions about the origin. Measured here with 30 agents x 500
iterations on the 30-D sphere: ~1e-100 (HHO) and ~1e-31 (GWO) with the optimum
at 0, but ~1e4 (HHO; random search gets ~4e4) and ~3e2-4e3 (GWO) with the
optimum moved to a random point of [-50, 50]^30. The authors' code behaves
the same. Where the box does not hold the optimum near 0 (voltages near 1 p.u.),
expect much less than the benchmark figures; centring the variables (searching
in box coordinates [-1, 1]) moves the bias to the box centre.

Both return an :class:`OptimizeResult`; ``history`` holds the best fitness after
the initial population and after each iteration (non-increasing). ``init``
warm-starts: its rows (clipped into the box) replace the first rows of the
random initial population, which is drawn in full either way, so the random
stream does not depend on ``init``.

Each algorithm is also a *search*, :func:`hho_search` and :func:`gwo_search`: a generator
that yields every population it needs scored and is sent back its fitness (NaN already
+inf), the same draws in the same order. :func:`harris_hawks` and :func:`grey_wolf` drive
one with a ``fitness``; :func:`search_together` drives several side by side (one hour's
scenarios, each with its own ``rng``), all the populations of a round in one ``fitness``
call, so that B scenarios cost one batched power flow per round instead of B. Each search
gets the fitness of its own rows, so its result is the one it finds alone, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["OptimizeResult", "Search", "harris_hawks", "grey_wolf", "hho_search", "gwo_search",
           "run_search", "search_together"]

Fitness = Callable[[np.ndarray], np.ndarray]
Search = Generator[np.ndarray, np.ndarray, "OptimizeResult"]
"""A running optimizer: yields (P, D) populations, is sent their (P,) fitness, returns the
result."""


@dataclass(frozen=True)
class OptimizeResult:
    """What an optimizer found.

    Attributes
    ----------
    x : np.ndarray
        (D,) best point found.
    f : float
        Its fitness.
    n_evals : int
        Fitness evaluations, counted in rows (candidates) evaluated.
    history : np.ndarray
        (n_iter + 1,) best fitness after the initial population and after each
        iteration.
    """

    x: np.ndarray
    f: float
    n_evals: int
    history: np.ndarray


def _box(lower, upper) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    if lo.ndim != 1 or lo.shape != hi.shape or lo.size == 0:
        raise ValueError(f"lower and upper must be (D,) arrays of one shape, got "
                         f"{lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("lower and upper must be finite")
    if np.any(lo > hi):
        raise ValueError(f"lower > upper in dimensions {np.flatnonzero(lo > hi).tolist()}")
    return lo, hi


def _check(rng, n_pop: int, n_iter: int, min_pop: int, name: str) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"{name}: rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if int(n_pop) != n_pop or n_pop < min_pop:
        raise ValueError(f"{name}: n_pop must be an integer >= {min_pop}, got {n_pop}")
    if int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"{name}: n_iter must be an integer >= 0, got {n_iter}")


def _initial(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, n_pop: int,
             init) -> np.ndarray:
    """Uniform random population in the box, its first rows replaced by ``init``."""
    pop = _clip(lo + rng.random((n_pop, lo.size)) * (hi - lo), lo, hi)
    if init is not None:
        x0 = np.atleast_2d(np.asarray(init, dtype=float))
        if x0.ndim != 2 or x0.shape[1] != lo.size or x0.shape[0] > n_pop:
            raise ValueError(f"init must be (k, {lo.size}) with k <= n_pop = {n_pop}, "
                             f"got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError("init must be finite")
        pop[:x0.shape[0]] = _clip(x0.copy(), lo, hi)
    return pop


def _graded(f, n: int) -> np.ndarray:
    """A fitness call's answer for n rows as (n,) floats, NaN as +inf."""
    f = np.asarray(f, dtype=float)
    if f.shape != (n,):
        raise ValueError(f"fitness must return shape ({n},), got {f.shape}")
    return np.where(np.isnan(f), np.inf, f)


def run_search(fitness: Fitness, search: Search) -> OptimizeResult:
    """Drive one search: every population it yields scored by one ``fitness`` call (on a
    copy: the fitness cannot disturb the search)."""
    x = next(search)
    while True:
        try:
            x = search.send(_graded(fitness(x.copy()), x.shape[0]))
        except StopIteration as done:
            return done.value


def search_together(fitness: Callable[[np.ndarray, np.ndarray], np.ndarray],
                    searches: Sequence[Search]) -> list[OptimizeResult]:
    """Drive several searches of one dimension side by side.

    Each round, the populations every unfinished search yielded go to one call
    ``fitness(owner, x)``: ``x`` (P, D) their rows stacked in the order of ``searches``,
    ``owner`` (P,) the index of the search each row belongs to; it returns (P,) values. Each
    search is sent its own rows' values. Returns the searches' results, in their order.
    """
    results: list[OptimizeResult | None] = [None] * len(searches)
    asked = {k: next(s) for k, s in enumerate(searches)}
    owners: dict[tuple, np.ndarray] = {}
    """The owner of each row, by the searches asking and their rows (a few arrangements:
    read-only, made once)."""
    while asked:
        keys = list(asked)
        sizes = [asked[k].shape[0] for k in keys]
        arrangement = (tuple(keys), tuple(sizes))
        owner = owners.get(arrangement)
        if owner is None:
            owner = np.repeat(np.asarray(keys, dtype=np.intp), sizes)
            owner.setflags(write=False)
            owners[arrangement] = owner
        f = _graded(fitness(owner, np.concatenate([asked[k] for k in keys])), owner.size)
        start = 0
        for k, n in zip(keys, sizes):
            try:
                asked[k] = searches[k].send(f[start:start + n].copy())
            except StopIteration as done:
                results[k] = done.value
                del asked[k]
            start += n
    return [r for r in results if r is not None]


def _clip(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Clip (P, D) ``x`` into the box, in place; returns it."""
    np.maximum(x, lo, out=x)
    return np.minimum(x, hi, out=x)


def _levy_sigma(beta: float) -> float:
    """Mantegna's sigma_u of Eq. (9)."""
    num = math.gamma(1.0 + beta) * math.sin(math.pi * beta / 2.0)
    den = math.gamma((1.0 + beta) / 2.0) * beta * 2.0 ** ((beta - 1.0) / 2.0)
    return (num / den) ** (1.0 / beta)


def harris_hawks(fitness: Fitness, lower, upper, *, n_pop: int = 30, n_iter: int = 50,
                 rng: np.random.Generator, init=None, beta: float = 1.5) -> OptimizeResult:
    """Minimise ``fitness`` over the box by Harris hawks optimisation (Heidari et al. 2019).

    Parameters
    ----------
    fitness : callable
        (P, D) array -> (P,) values, lower is better; called on whole batches.
    lower, upper : array_like
        (D,) bounds; ``lower == upper`` fixes a variable.
    n_pop, n_iter : int
        Hawks and iterations T (defaults 30 x 50).
    rng : numpy.random.Generator
        The only source of random numbers.
    init : array_like, optional
        (k, D) points, k <= n_pop, that replace the first k random hawks.
    beta : float
        Levy exponent of Eq. (9), 0 < beta < 2.

    Returns
    -------
    OptimizeResult
        The rabbit (best point found), its fitness, the rows evaluated and the
        best fitness per iteration. ``fitness`` is called at most
        ``1 + 2 n_iter`` times.
    """
    return run_search(fitness, hho_search(lower, upper, n_pop=n_pop, n_iter=n_iter, rng=rng,
                                          init=init, beta=beta))


def hho_search(lower, upper, *, n_pop: int = 30, n_iter: int = 50, rng: np.random.Generator,
               init=None, beta: float = 1.5) -> Search:
    """:func:`harris_hawks` as a :data:`Search` (arguments checked here, at once)."""
    _check(rng, n_pop, n_iter, 1, "harris_hawks")
    if not 0.0 < beta < 2.0:
        raise ValueError(f"harris_hawks: beta must lie in (0, 2), got {beta}")
    lo, hi = _box(lower, upper)
    return _hho(lo, hi, int(n_pop), int(n_iter), rng, init, beta)


def _hho(lo: np.ndarray, hi: np.ndarray, n_pop: int, n_iter: int, rng: np.random.Generator,
         init, beta: float) -> Search:
    dim = lo.size
    sigma = _levy_sigma(beta)
    span = hi - lo

    x = _initial(rng, lo, hi, n_pop, init)
    fit = yield x
    n_evals = n_pop
    best = int(np.argmin(fit))
    rabbit, rabbit_f = x[best].copy(), float(fit[best])
    history = np.empty(n_iter + 1)
    history[0] = rabbit_f

    for t in range(n_iter):
        u = rng.random((9, n_pop))
        e = 2.0 * (2.0 * u[0] - 1.0) * (1.0 - t / n_iter)      # Eq. (3), E0 ~ U(-1, 1)
        jump = 2.0 * (1.0 - u[1])                              # J = 2 (1 - r5)
        q, r, r1, r2, r3, r4 = u[2:8]
        pick = np.minimum((u[8] * n_pop).astype(np.intp), n_pop - 1)   # X_rand of Eq. (1)
        x_m = x.sum(axis=0) / n_pop                            # Eq. (2): (D,), per dimension
        abs_e = np.abs(e)
        explore = abs_e >= 1.0
        soft = abs_e >= 0.5
        dive = ~explore & (r < 0.5)
        besiege = ~explore & ~dive

        # every hawk's move, Eqs. (1), (4)-(7), (12), clipped (one compiled pass)
        cand = _hho_move(e, jump, q, r1, r2, r3, r4, pick, explore, soft, dive, besiege, x,
                         x_m, rabbit, lo, hi, span, np.empty((n_pop, dim)))

        # one call: every hawk's move, and the Y candidate of every diving hawk
        f_c = yield cand
        n_evals += n_pop
        take = ~dive | (f_c < fit)                             # Eqs. (10), (11): Y if better
        x[take] = cand[take]
        fit[take] = f_c[take]

        failed = np.flatnonzero(~take)
        if failed.size:
            # Eqs. (8), (13): Z = Y + S x LF(D), Levy flight by Mantegna's method, Eq. (9)
            s = rng.random((failed.size, dim))
            g = rng.standard_normal((2, failed.size, dim))
            z = _clip(cand[failed] + s * (0.01 * g[0] * sigma / np.abs(g[1]) ** (1.0 / beta)),
                      lo, hi)
            f_z = yield z
            n_evals += failed.size
            take_z = f_z < fit[failed]                         # else Z if better, else stay
            x[failed[take_z]] = z[take_z]
            fit[failed[take_z]] = f_z[take_z]

        best = int(np.argmin(fit))
        if fit[best] < rabbit_f:
            rabbit, rabbit_f = x[best].copy(), float(fit[best])
        history[t + 1] = rabbit_f

    return OptimizeResult(x=rabbit, f=rabbit_f, n_evals=n_evals, history=history)


@numba.njit(cache=True, nogil=True)
def _hho_move(e, jump, q, r1, r2, r3, r4, pick, explore, soft, dive, besiege, x, x_m, rabbit,
              lo, hi, span, out):  # pragma: no cover (compiled)
    """Every hawk's move before the dives' Z, clipped into the box, into ``out`` (returned):
    hawk i's row from its energy ``e[i]``, jump ``jump[i]``, draws ``q[i]``, ``r1[i]`` ...
    ``r4[i]``, perch ``pick[i]`` and strategy flags, with the pack ``x``, its mean ``x_m``
    (Eq. 2) and the rabbit.

    - exploitation, one expression for all four strategies: base - E |J' X_rabbit - ref|,
      with base = X_rabbit - X for the soft besiege, Eqs. (4)-(5), else X_rabbit (Eqs. (6),
      (7), (12)); J' = 1 for the hard besiege, Eq. (6), else J; ref = X_m for the hard
      besiege with dives, Eq. (12), else X. For a diving hawk this is Y.
    - exploration, Eq. (1): ``X_rand - r1 |X_rand - 2 r2 X|`` where q >= 0.5, else
      ``(X_rabbit - X_m) - r3 (LB + r4 (UB - LB))``.

    numpy's whole-array expressions of them, element by element in their order of operations
    (the same bits: a value numpy computes and ``np.where`` drops is not computed here)."""
    for i in range(x.shape[0]):
        keep_x = besiege[i] and soft[i]
        hard = besiege[i] and not soft[i]
        to_mean = dive[i] and not soft[i]
        jj = 1.0 if hard else jump[i]
        r2_2, xr = 2.0 * r2[i], x[pick[i]]
        for j in range(x.shape[1]):
            if explore[i]:
                if q[i] >= 0.5:
                    c = xr[j] - r1[i] * abs(xr[j] - r2_2 * x[i, j])
                else:
                    c = (rabbit[j] - x_m[j]) - r3[i] * (lo[j] + r4[i] * span[j])
            else:
                base = rabbit[j] - (x[i, j] if keep_x else 0.0)
                ref = x_m[j] if to_mean else x[i, j]
                c = base - e[i] * abs(jj * rabbit[j] - ref)
            c = c if c > lo[j] or c != c else lo[j]                  # np.maximum(c, lo)
            out[i, j] = c if c < hi[j] or c != c else hi[j]          # np.minimum(c, hi)
    return out


def grey_wolf(fitness: Fitness, lower, upper, *, n_pop: int = 30, n_iter: int = 50,
              rng: np.random.Generator, init=None) -> OptimizeResult:
    """Minimise ``fitness`` over the box by the grey wolf optimizer (Mirjalili et al. 2014).

    Parameters
    ----------
    fitness : callable
        (P, D) array -> (P,) values, lower is better; called on whole batches.
    lower, upper : array_like
        (D,) bounds; ``lower == upper`` fixes a variable.
    n_pop, n_iter : int
        Wolves (at least 3, one per leader) and iterations T (defaults 30 x 50).
    rng : numpy.random.Generator
        The only source of random numbers.
    init : array_like, optional
        (k, D) points, k <= n_pop, that replace the first k random wolves.

    Returns
    -------
    OptimizeResult
        alpha (best point found), its fitness, the rows evaluated and the best
        fitness per iteration. ``fitness`` is called exactly ``1 + n_iter``
        times.
    """
    return run_search(fitness, gwo_search(lower, upper, n_pop=n_pop, n_iter=n_iter, rng=rng,
                                          init=init))


def gwo_search(lower, upper, *, n_pop: int = 30, n_iter: int = 50, rng: np.random.Generator,
               init=None) -> Search:
    """:func:`grey_wolf` as a :data:`Search` (arguments checked here, at once)."""
    _check(rng, n_pop, n_iter, 3, "grey_wolf")
    lo, hi = _box(lower, upper)
    return _gwo(lo, hi, int(n_pop), int(n_iter), rng, init)


@numba.njit(cache=True, nogil=True)
def _gwo_move(r, a, leaders, x, lo, hi, out):  # pragma: no cover (compiled)
    """The pack's move, Eqs. (3.3)-(3.7), clipped into the box, into ``out`` (returned): for
    every wolf i, dimension j and leader k, ``A = 2 a r1 - a``, ``D = |C X_k - X|`` with
    ``C = 2 r2``, ``X_k' = X_k - A D``, and ``X(t+1) = (X_alpha' + X_beta' + X_delta') / 3``,
    with ``r1 = r[0, k, i, j]``, ``r2 = r[1, k, i, j]``.

    numpy's whole-array expressions of them, element by element in their order of operations
    (the same bits), in one pass: the (3, P, D) temporaries of a dozen array operations cost
    more than the arithmetic."""
    two_a = 2.0 * a
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            x_ij = x[i, j]
            total = 0.0
            for k in range(3):
                big_a = r[0, k, i, j] * two_a - a                    # Eq. (3.3)
                dist = abs(r[1, k, i, j] * 2.0 * leaders[k, j] - x_ij)   # Eqs. (3.4), (3.5)
                moved = leaders[k, j] - dist * big_a                 # Eq. (3.6)
                total = moved if k == 0 else total + moved
            out[i, j] = min(max(total / 3.0, lo[j]), hi[j])          # Eq. (3.7), clipped
    return out


@numba.njit(cache=True, nogil=True)
def _gwo_lead(leaders, leaders_f, x, fit):  # pragma: no cover (compiled)
    """The new leaders and their fitness, ``(3, D)`` and ``(3,)``: the best three of the pool
    of the old leaders (first) and the new pack ``x`` with fitness ``fit``, the rows
    ``np.argsort(pool_f, kind="stable")[:3]`` picks (a tie keeps the pool's order, a NaN sorts
    last), without the pool's copies."""
    n_old = leaders_f.size
    top = np.empty(3, np.int64)
    top_f = np.empty(3)
    kept = 0
    for k in range(n_old + fit.size):
        f = leaders_f[k] if k < n_old else fit[k - n_old]
        at = kept                                # after every kept value not above f
        while at > 0 and (f < top_f[at - 1] or (top_f[at - 1] != top_f[at - 1] and f == f)):
            at -= 1
        if at >= 3:
            continue
        for s in range(min(kept, 2), at, -1):
            top[s], top_f[s] = top[s - 1], top_f[s - 1]
        top[at], top_f[at] = k, f
        kept = min(kept + 1, 3)
    out = np.empty((3, x.shape[1]))
    for s in range(3):
        k = top[s]
        out[s] = leaders[k] if k < n_old else x[k - n_old]
    return out, top_f


def _gwo(lo: np.ndarray, hi: np.ndarray, n_pop: int, n_iter: int, rng: np.random.Generator,
         init) -> Search:
    dim = lo.size

    x = _initial(rng, lo, hi, n_pop, init)
    fit = yield x
    n_evals = n_pop
    top = np.argsort(fit, kind="stable")[:3]
    leaders, leaders_f = x[top], fit[top]                      # alpha, beta, delta
    history = np.empty(n_iter + 1)
    history[0] = leaders_f[0]

    r = np.empty((2, 3, n_pop, dim))                           # r1, r2 per leader, wolf, dim
    for t in range(n_iter):
        a = 2.0 * (1.0 - t / n_iter)                           # linearly from 2 towards 0
        rng.random(out=r)                                      # (the draws of rng.random(shape))
        x = _gwo_move(r, a, leaders, x, lo, hi, np.empty((n_pop, dim)))
        fit = yield x
        n_evals += n_pop
        # leaders: the best three of the old leaders and the new pack (old ones win ties)
        leaders, leaders_f = _gwo_lead(leaders, leaders_f, x,
                                       np.ascontiguousarray(fit, dtype=np.float64))
        history[t + 1] = leaders_f[0]

    return OptimizeResult(x=leaders[0].copy(), f=float(leaders_f[0]), n_evals=n_evals,
                          history=history)
