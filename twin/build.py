"""Build a runnable twin from a validated scenario: grid, components, controller, wiring.

Everything that can be wrong with a scenario is found here or in
:mod:`twin.scenario`, before the first hour (STYLE principle 2): each
component's constructor checks its parameters, and the problems of all of
them are raised together as one :class:`~twin.schema.ScenarioError`.

The wiring, in the order of each hour::

    load, wind, solar -> controller -> thermal -> grid -> metrics

with the controller reading last hour's thermal state and grid state
(delayed connections). A fault becomes two input events (failure, repair) on
the failing unit's component and on the grid.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from twin.components.base import HOURS_PER_YEAR, Component
from twin.components.grid import GridPowerFlow
from twin.components.reward import HourlyMetrics
from twin.components.thermal import ThermalUnits
from twin.control import Controller, ControllerStage, resolve_controller
from twin.grid import Network, load_case
from twin.hour import HourModel
from twin.plant import GRADED_GRID_PORTS
from twin.schema import COMPONENT_MODELS, Scenario, ScenarioError
from twin.scheduler import Connection, InputEvent, Scheduler

C = Connection


@dataclass
class Twin:
    """A built twin: the network, the components, the scheduler that steps them."""

    scenario: Scenario
    net: Network
    scheduler: Scheduler
    controller: Controller
    seeds: tuple[int, ...]
    start_hours: tuple[int, ...]
    index: dict[str, np.ndarray] = field(default_factory=dict)
    """Generator positions by kind: ``thermal``, ``wind``, ``pv``, ``renewable``."""

    @property
    def n_scenarios(self) -> int:
        return len(self.seeds)

    @property
    def components(self) -> dict[str, Component]:
        return self.scheduler.components

    def setup(self) -> None:
        self.scheduler.setup(self.start_hours, self.seeds)

    def run(self, hours: int, observers=(), *, pause_before: str | None = None) -> bool:
        """Step ``hours`` (see :meth:`twin.scheduler.Scheduler.run`); True if it paused."""
        return self.scheduler.run(hours, observers, pause_before=pause_before)


def model_class(section: str, model: str) -> type[Component]:
    """The component class of ``model`` in a scenario's ``section`` (``load``, ``wind``, ``solar``):
    the names are the schema's (:data:`twin.schema.COMPONENT_MODELS`), resolved here."""
    module, _, cls = COMPONENT_MODELS[section][model].partition(":")
    return getattr(importlib.import_module(module), cls)


def scenario_seeds(scenario: Scenario, n: int | None = None) -> tuple[int, ...]:
    """Scenario b of a run uses ``seed + b``: a batch of B equals B runs with those seeds."""
    n = scenario.scenarios if n is None else n
    return tuple(scenario.seed + b for b in range(n))


def episode_plan(scenario: Scenario) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Start hours and seeds of the evaluation episodes (paper Sec. IV-A-2), from ``evaluation.seed``.

    Every controller evaluated on a scenario gets the same episodes: the same
    start hours and the same weather.
    """
    ev = scenario.evaluation
    rng = np.random.default_rng(np.random.SeedSequence([ev.seed, 0x5EED]))
    starts = rng.integers(0, HOURS_PER_YEAR - ev.episode_hours + 1, size=ev.episodes)
    seeds = rng.integers(0, 2 ** 31, size=ev.episodes)
    return tuple(int(s) for s in starts), tuple(int(s) for s in seeds)


def build(scenario: Scenario, *, seeds: Sequence[int] | None = None,
          start_hours: Sequence[int] | None = None, controller: str | None = None,
          controller_params: dict | None = None, net: Network | None = None) -> Twin:
    """Build the twin of ``scenario`` for the given scenario seeds (default: ``seed + b``)."""
    seeds = tuple(int(s) for s in (seeds if seeds is not None else scenario_seeds(scenario)))
    if start_hours is None:
        start_hours = (scenario.start_hour,) * len(seeds)
    start_hours = tuple(int(h) for h in start_hours)
    if len(start_hours) != len(seeds):
        raise ValueError(f"{len(start_hours)} start hours for {len(seeds)} seeds")
    problems: list[str] = []
    net = net if net is not None else load_case(scenario.network)
    kind = np.array(net.gens.kind)
    idx = {k: np.flatnonzero(kind == k) for k in ("thermal", "wind", "pv")}
    idx["renewable"] = np.concatenate([idx["wind"], idx["pv"]])
    gens = net.gens

    def make(section: str, factory):
        try:
            return factory()
        except (ValueError, TypeError) as exc:
            problems.append(f"{section}: {exc}")
            return None

    comps: dict[str, Component | None] = {}
    load = scenario.load
    comps["load"] = make("load", lambda: model_class("load", load.model)(
        name="load", p_peak_mw=net.p_load_mw, q_peak_mvar=net.q_load_mvar, **load.params))
    for key, kind_name, spec in (("wind", "wind", scenario.wind), ("solar", "pv", scenario.solar)):
        comps[key] = make(key, lambda key=key, kind_name=kind_name, spec=spec: model_class(
            key, spec.model)(name=key, p_rated_mw=gens.p_max_mw[idx[kind_name]], **spec.params))
    name = controller or scenario.controller.name
    if controller_params is None:
        # the scenario's parameters belong to the scenario's controller only
        controller_params = (scenario.controller.params if name == scenario.controller.name
                             else {})
    params = dict(controller_params)
    ctrl = None
    try:
        ctrl = resolve_controller(name)(net, **params)
        ctrl.bind(HourModel.from_scenario(scenario, net))
    except ValueError as exc:
        problems.append(f"controller: {exc}")
    except TypeError as exc:
        # a parameter of a type the constructor cannot use ('<' not supported ...): name the
        # parameters, since the constructor's message does not
        given = ", ".join(f"{k}={v!r}" for k, v in params.items())[:200] or "none"
        problems.append(f"controller.params: {name} cannot use its parameters ({given}): {exc}")
    th = scenario.thermal
    comps["thermal"] = make("thermal", lambda: ThermalUnits(
        "thermal", gens.p_min_mw[idx["thermal"]], gens.p_max_mw[idx["thermal"]],
        ramp_mw_per_h=th.ramp_fraction * gens.p_max_mw[idx["thermal"]], min_up_h=th.min_up_h,
        min_down_h=th.min_down_h, initial_on=th.initial_on, cost_a=th.cost_a,
        cost_b=th.cost_b, cost_c=th.cost_c))
    pf = scenario.power_flow
    comps["grid"] = make("power_flow", lambda: GridPowerFlow(
        "grid", net, thermal_index=idx["thermal"], method=pf.method, tol_mva=pf.tol_mva,
        max_iter=pf.max_iter, enforce_q_limits=pf.enforce_q_limits))
    rw, co = scenario.reward, scenario.costs
    comps["metrics"] = HourlyMetrics("metrics", net, w_vol=rw.w_vol, w_rer=rw.w_rer,
                                     w_gen=rw.w_gen, penalty=rw.penalty, c_reserve=co.reserve,
                                     c_penalty=co.penalty)
    if problems:
        raise ScenarioError(problems, scenario.source or None)
    comps["controller"] = ControllerStage("controller", net, ctrl)
    if len(seeds) > 1:
        lonely = [n for n, c in comps.items() if not c.can_batch]
        if lonely:
            raise ScenarioError([f"{n}: cannot run {len(seeds)} scenarios at once (it does not "
                                 "batch); use scenarios: 1" for n in lonely],
                                scenario.source or None)
    order = ("load", "wind", "solar", "controller", "thermal", "grid", "metrics")
    components = [comps[n] for n in order]
    connections = _wiring()
    n_g = net.n_gen
    external = {"controller": {"gen_available": np.ones(n_g, dtype=bool)},
                "grid": {"gen_available": np.ones(n_g, dtype=bool)},
                "wind": {"available": np.ones(idx["wind"].size, dtype=bool)},
                "solar": {"available": np.ones(idx["pv"].size, dtype=bool)},
                "thermal": {"available": np.ones(idx["thermal"].size, dtype=bool)}}
    events = _fault_events(scenario, net, idx)
    sched = Scheduler(components, connections, events=events, external=external)
    return Twin(scenario=scenario, net=net, scheduler=sched, controller=ctrl, seeds=seeds,
                start_hours=start_hours, index=idx)


def _wiring() -> list[Connection]:
    cons = []
    for dst in ("controller", "grid"):
        cons += [C("load", "p_load_mw", dst, "p_load_mw"), C("load", "q_load_mvar", dst,
                                                            "q_load_mvar")]
    cons.append(C("load", "p_load_mw", "metrics", "p_load_mw"))
    for src in ("wind", "solar"):
        cons += [C(src, "p_avail_mw", "controller", f"{src}_p_avail_mw"),
                 C(src, "p_quantiles_mw", "controller", f"{src}_p_quantiles_mw"),
                 C(src, "p_quantiles_mw", "metrics", f"{src}_p_quantiles_mw")]
    # feedback: the controller sees last hour's thermal and grid state
    for src_port, dst_port in (("p_mw", "thermal_p_mw"), ("on", "thermal_on"),
                               ("p_lo_mw", "thermal_p_lo_mw"), ("p_hi_mw", "thermal_p_hi_mw"),
                               ("can_shut_down", "can_shut_down"),
                               ("can_start_up", "can_start_up")):
        cons.append(C("thermal", src_port, "controller", dst_port, delayed=True))
    for port in ("vm_pu", "va_rad", "branch_p_mw", "branch_q_mvar", "gen_q_mvar",
                 "v_start_re_pu", "v_start_im_pu"):
        cons.append(C("grid", port, "controller", port, delayed=True))
    cons += [C("controller", "p_request_mw", "thermal", "p_request_mw"),
             C("controller", "commit_request", "thermal", "commit_request"),
             C("controller", "gen_p_mw", "grid", "gen_p_mw"),
             C("controller", "gen_vm_pu", "grid", "gen_vm_pu"),
             C("thermal", "p_mw", "grid", "thermal_p_mw"),
             C("thermal", "on", "grid", "thermal_on"),
             C("thermal", "cost_per_h", "metrics", "thermal_cost_per_h"),
             C("controller", "p_avail_mw", "metrics", "p_avail_mw")]
    for port in GRADED_GRID_PORTS:        # what the hour model grades too
        cons.append(C("grid", port, "metrics", port))
    return cons


def _fault_events(scenario: Scenario, net: Network, idx) -> list[InputEvent]:
    """Failures and repairs as input events; overlapping faults of one unit are merged."""
    names = list(net.gens.name)
    spans: dict[int, list[list[int]]] = {}
    for f in sorted(scenario.faults, key=lambda f: f.start_h):
        g = names.index(f.generator)
        s, e = f.start_h, f.start_h + f.duration_h
        runs = spans.setdefault(g, [])
        if runs and s <= runs[-1][1]:
            runs[-1][1] = max(runs[-1][1], e)
        else:
            runs.append([s, e])
    owner = {"thermal": "thermal", "wind": "wind", "pv": "solar"}
    events = []
    for g, runs in spans.items():
        kind = net.gens.kind[g]
        local = int(np.flatnonzero(idx[kind] == g)[0]) if kind in owner else None
        for s, e in runs:
            for t, value, what in ((s, False, "fails"), (e, True, "is repaired")):
                label = f"{names[g]} {what}"
                events.append(InputEvent(t, "grid", "gen_available", g, value, label))
                events.append(InputEvent(t, "controller", "gen_available", g, value, None))
                if local is not None:
                    events.append(InputEvent(t, owner[kind], "available", local, value,
                                              None))
    return events
