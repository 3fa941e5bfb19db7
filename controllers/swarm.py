"""The ``hho`` and ``gwo`` controllers: Harris hawks and grey wolves searching each hour's setpoints.

Each hour and scenario, the optimizer (:mod:`twin.controllers.metaheuristics`)
searches the generators' ``[p, v]`` box, paper Eq. (action):

- ``p`` of every unit in its reachable window (``obs.p_lo_mw``/``p_hi_mw``:
  renewables in [0, available], committed thermal units in their ramp window);
  a thermal unit whose output the unit rules fix this hour (off, starting up,
  shutting down) is a fixed dimension;
- ``v`` of every unit in its voltage limits.

The fitness of a candidate is minus the hour's reward with its penalties
(paper Eq. reward_func), the exact reward the run then records: the whole
population is scored at once by the hour's screen (:mod:`twin.controllers.screen`: what
:meth:`twin.hour.HourModel.evaluate` gives, bit for bit, with the hour's arguments prepared
once), one batched AC power flow per optimizer call. The B scenarios' searches run side by
side (:func:`twin.controllers.metaheuristics.search_together`): one power flow scores every
scenario's population of a round, and each scenario's search is the one it runs alone. One exception: a candidate whose
power flow does not converge ranks below every converged one. Its hour scores
only the power-balance penalty (-10, and no voltage term), which is more than
an operating point with two violated classes scores (-20 plus a voltage term
of at most sqrt(N_L) = 8.1 on 69 buses); searched on the reward alone, both
optimizers drove the 69-bus feeder into voltage collapse in 43 % of the
evaluation hours. The paper ends an episode at such an hour (Sec. III-B),
forfeiting every later reward, so no policy it trains would prefer it. Commitment is the rule every
built-in controller shares (:func:`twin.controllers.nominal.commitment`).

The initial population holds the scenario's best setpoints of the previous
hour and the ``nominal`` action (both pulled into this hour's box), the rest is
uniform in the box; the optimizer can only improve on them. Every draw comes
from the scenario's seeded generator (``reset(seeds=...)``), so a run is
reproducible bit for bit. Defaults: 30 agents x 50 iterations, as in the
paper's comparison (Sec. IV-B-1 leaves them open; 30 x 50 is the budget of
the issue's timing target).
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar, Mapping

import numpy as np

from twin.controllers.metaheuristics import Search, gwo_search, hho_search, search_together
from twin.controllers.nominal import NominalController
from twin.controllers.screen import screen_for
from twin.control import Action, Controller, Observation, nominal_hour


DIVERGED = 1e6
"""Added to the fitness of a candidate whose power flow does not converge."""


class _SwarmController(Controller):
    """Common part of the population-based controllers (see the module docstring)."""

    search: ClassVar[Callable[..., Search]]
    """Each algorithm's search (a staticmethod of the subclass)."""

    def __init__(self, net, *, n_pop: int = 30, n_iter: int = 50, warm_start: bool = True,
                 reserve_margin: float = 0.1, screen_max_iter: int = 8,
                 screen: bool = True) -> None:
        super().__init__(net)
        if not isinstance(screen, bool):
            raise ValueError(f"{self.alias}: screen must be true or false, got {screen!r}")
        self.screen = screen
        if not isinstance(screen_max_iter, int) or screen_max_iter < 1:
            raise ValueError(f"{self.alias}: screen_max_iter must be an integer >= 1, got "
                             f"{screen_max_iter!r}")
        self.screen_max_iter = screen_max_iter
        for name, value, least in (("n_pop", n_pop, 3), ("n_iter", n_iter, 1)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < least:
                raise ValueError(f"{self.alias}: {name} must be an integer >= {least}, "
                                 f"got {value!r}")
        self.n_pop, self.n_iter = int(n_pop), int(n_iter)
        self.warm_start = bool(warm_start)
        self.params: dict[str, Any] = {}
        """Further keyword arguments of the optimizer."""
        self.nominal = NominalController(net, reserve_margin=reserve_margin)
        self._best: list[np.ndarray | None] = []
        self.last_fitness: np.ndarray | None = None
        """(B,) best fitness (minus reward) of the last hour, for diagnostics."""
        self.n_evaluations = 0

    def reset(self, *, seeds) -> None:
        super().reset(seeds=seeds)
        self._best = [None] * len(seeds)
        self._bad: list[list[str]] = [[] for _ in seeds]

    def act(self, obs: Observation) -> Action:
        base = self.nominal.act(obs)
        n_b, n_g = obs.p_lo_mw.shape
        commit = base.commit
        boxes = [self._box(obs, base, b) for b in range(n_b)]
        # The search runs in box coordinates z in [-1, 1] (0 = the box's centre): both
        # algorithms' moves scale positions about the origin (HHO's soft besiege, Eq. 4, and
        # J X_rabbit; GWO's C X), a pull toward 0 that in physical units would drag every p
        # toward 0 MW and every v toward 0 p.u.
        mid = np.array([(lo + hi) / 2 for lo, hi, _ in boxes])
        half = np.array([(hi - lo) / 2 for lo, hi, _ in boxes])
        free = half > 0
        searches = []
        for b, (lo, hi, init) in enumerate(boxes):
            z_init = np.where(free[b], (np.clip(init, lo, hi) - mid[b])
                              / np.where(free[b], half[b], 1.0), 0.0)
            z_box = np.where(free[b], 1.0, 0.0)
            searches.append(type(self).search(-z_box, z_box, n_pop=self.n_pop,
                                              n_iter=self.n_iter, rng=self.rngs[b],
                                              init=z_init, **self.params))
        score = self._scorer(obs, commit)

        box_rows: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

        def fitness(rows, z):
            # each arrangement of rows (a round's population sizes) gathered once an hour
            key = rows.tobytes()
            if key not in box_rows:
                box_rows[key] = mid[rows], half[rows]
            mid_r, half_r = box_rows[key]
            x = mid_r + half_r * z
            reward, ok = score(rows, x[:, :n_g], x[:, n_g:])
            # a collapsed grid ranks below every operating point (see the module docstring)
            return np.where(ok, -reward, DIVERGED - reward)

        # every scenario's population of a round in one power flow
        results = search_together(fitness, searches)
        p_out, v_out = np.array(base.p_mw, float), np.array(base.vm_pu, float)
        fitness_b = np.zeros(n_b)
        for b, ((lo, hi, _), res) in enumerate(zip(boxes, results)):
            x = np.clip(mid[b] + half[b] * res.x, lo, hi)
            self.n_evaluations += res.n_evals
            self._best[b] = x.copy()
            p_out[b], v_out[b] = x[:n_g], x[n_g:]
            fitness_b[b] = res.f
        self.last_fitness = fitness_b
        self._report(obs, p_out, v_out, commit)
        return Action(p_mw=p_out, vm_pu=v_out, commit=commit)

    def _box(self, obs: Observation, base: Action, b: int
             ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """Scenario b's search box ``[p, v]`` (lower, upper) and its initial points: last
        hour's best (with ``warm_start``) and the nominal action."""
        commit = base.commit
        th = self.thermal
        lo = np.concatenate([obs.p_lo_mw[b], self.net.gens.vm_min_pu])
        hi = np.concatenate([obs.p_hi_mw[b], self.net.gens.vm_max_pu])
        if th.size:
            # units whose output the unit rules fix this hour are fixed dimensions
            fixed = ~(np.asarray(obs.thermal_on[b], bool)
                      & (commit[b] if commit is not None else True))
            p_fix, _ = self.model.thermal_output(obs, b, obs.p_lo_mw[b:b + 1, th],
                                                 None if commit is None else commit[b])
            # (inside the stage's bounds: a start-up is asked by commit and lands on p_min)
            p_fix = np.clip(p_fix[0], obs.p_lo_mw[b, th], obs.p_hi_mw[b, th])
            lo[th] = np.where(fixed, p_fix, lo[th])
            hi[th] = np.where(fixed, p_fix, hi[th])
        init = [np.concatenate([base.p_mw[b], base.vm_pu[b]])]
        best = self._best[b]
        if self.warm_start and best is not None:
            init.insert(0, best)
        return lo, hi, init

    def _scorer(self, obs: Observation, commit: np.ndarray | None
                ) -> Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """``score(rows, p, v) -> (reward, converged)`` of candidates of this hour, candidate k
        of scenario ``rows[k]``: the hour's screen, prepared once (:mod:`twin.controllers.screen`),
        or, for a plant whose devices the model runs per candidate (or with ``screen`` off),
        the model's ``evaluate``, scenario by scenario: the same numbers, more slowly."""
        screen = (screen_for(self.model, obs, commit, max_iter=self.screen_max_iter)
                  if self.screen else None)
        if screen is not None:
            return screen
        model, max_iter = self.model, self.screen_max_iter

        def score(rows, p, v):
            reward, ok = np.empty(rows.size), np.empty(rows.size, bool)
            for b in np.unique(rows):
                k = rows == b
                r = model.evaluate(obs, p[k], v[k], None if commit is None else commit[b],
                                   scenario=int(b), max_iter=max_iter)
                reward[k], ok[k] = r["reward"], r["converged"]
            return reward, ok
        return score

    def _report(self, obs: Observation, p: np.ndarray, v: np.ndarray, commit) -> None:
        """A message for each scenario whose best setpoints found still violate a constraint
        class (and when one meets them all again): one evaluation of every scenario's."""
        n_b = p.shape[0]
        r = self.model.evaluate(obs, p, v, commit, scenario=np.arange(n_b))
        for b in range(n_b):
            bad = [k for k in ("power_balance", "load_voltage", "branch_rating", "gen_q")
                   if r[k][b]]
            # said when it changes, not every hour of a long spell
            if bad != self._bad[b]:
                if bad:
                    self.messages.append(
                        f"scenario {b}: no setpoints found that meet every constraint "
                        f"(violated: {', '.join(bad)}); using the least-violating found "
                        f"(reward {r['reward'][b]:.2f})")
                else:
                    self.messages.append(f"scenario {b}: every constraint met again")
                self._bad[b] = bad

    def prepare_kernels(self) -> None:
        """The search's and the screen's kernels loaded (or, once per machine, compiled) on
        arguments of the hours' types: a one-round search of a small box, and the screen of
        the network's nominal hour scoring a small population."""
        search = type(self).search(-np.ones(2), np.ones(2), n_pop=4, n_iter=1,
                                   rng=np.random.default_rng(0), **self.params)
        search_together(lambda rows, z: np.zeros(rows.size), [search])
        if not self.screen:
            return
        obs = nominal_hour(self.net)
        base = self.nominal.act(obs)
        screen = screen_for(self.model, obs, base.commit, max_iter=self.screen_max_iter)
        if screen is not None:
            rows = np.zeros(4, np.int64)
            screen(rows, np.repeat(base.p_mw, 4, axis=0), np.repeat(base.vm_pu, 4, axis=0))

    def get_state(self) -> dict:
        state = super().get_state()
        state["best"] = [None if x is None else x.tolist() for x in self._best]
        state["bad"] = [list(x) for x in self._bad]
        return state

    def set_state(self, state: Mapping) -> None:
        super().set_state(state)
        self._best = [None if x is None else np.asarray(x, float) for x in state["best"]]
        self._bad = [list(x) for x in state["bad"]]


class HarrisHawksController(_SwarmController):
    """Harris hawks optimization of each hour's ``[p, v]`` (Heidari et al., 2019).

    Parameters: ``n_pop`` hawks (30), ``n_iter`` iterations (50), ``beta`` of
    the Lévy flight (1.5), ``warm_start`` (True: last hour's best is a hawk),
    ``reserve_margin`` of the commitment rule (0.1), ``screen_max_iter``
    power-flow iterations of a candidate's screening (8; see
    :meth:`twin.hour.HourModel.evaluate`), ``screen`` (True: the hour's prepared screen;
    False: ``HourModel.evaluate`` per call, the same decisions, for comparison).
    """

    alias = "hho"
    search = staticmethod(hho_search)

    def __init__(self, net, *, beta: float = 1.5, **kwargs: Any) -> None:
        if not 0 < beta <= 2:
            raise ValueError(f"hho: beta must be in (0, 2], got {beta!r}")
        super().__init__(net, **kwargs)
        self.params = {"beta": float(beta)}


class GreyWolfController(_SwarmController):
    """Grey wolf optimization of each hour's ``[p, v]`` (Mirjalili et al., 2014).

    Parameters: ``n_pop`` wolves (30), ``n_iter`` iterations (50),
    ``warm_start`` (True: last hour's best is a wolf), ``reserve_margin`` of the
    commitment rule (0.1), ``screen_max_iter`` power-flow iterations of a
    candidate's screening (8), ``screen`` (True; as ``hho``).
    """

    alias = "gwo"
    search = staticmethod(gwo_search)
