"""Build a runnable twin from a validated scenario: grid, components, controller, wiring.

Everything that can be wrong with a scenario is found here or in
:mod:`twin.scenario`, before the first hour (STYLE principle 2): each
component's constructor checks its parameters, and the problems of all of
them are raised together as one :class:`~twin.schema.ScenarioError`.

The components and their wiring are the scenario's plant
(:func:`twin.wiring.describe_plant`): by default the paper's, in the order of each hour::

    load, wind, solar -> controller -> thermal -> grid -> metrics

with the controller reading last hour's thermal state and grid state
(delayed connections), and whatever the scenario's ``plant`` section adds. A fault
becomes two input events (failure, repair) on the failing unit's component and on the grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Any, Mapping, Sequence

import numpy as np

from twin.components.base import HOURS_PER_YEAR, Component
from twin.control import Controller, ControllerStage, resolve_controller
from twin.grid import Network, load_case
from twin.grid.kernels import KernelPrep
from twin.kernels import prepare as prepare_kernels
from twin.hour import HourModel
from twin.nominal import prepare_kernels as rule_kernels
from twin.schema import Scenario, ScenarioError
from twin.scheduler import InputEvent, Scheduler
from twin.wiring import BuildContext, Plant, model_class  # noqa: F401 (model_class: re-exported)
from twin.wiring import collect_plant as plant_of

SECTIONS = {"grid": "power_flow"}
"""The scenario section a default component's constructor problems are reported under."""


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
    plant: Plant | None = None
    """What it was built from: the components by role and their connections."""
    kernels: KernelPrep | None = None
    """How long making the run's compiled kernels ready took at build (the power flow's, the
    components' and the controller's: :func:`twin.kernels.prepare`; compiled on a machine's
    first run, loaded from numba's cache after)."""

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

    def close(self) -> None:
        """Free what the components hold outside Python (an FMU's instances); twice: nothing."""
        for comp in self.components.values():
            comp.close()

    def __enter__(self) -> "Twin":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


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
          controller_params: dict | None = None, net: Network | None = None,
          compile_helper: bool = False) -> Twin:
    """Build the twin of ``scenario`` for the given scenario seeds (default: ``seed + b``).

    ``compile_helper``: on a machine's first run, share compiling the kernels with a helper
    process that builds the same twin (:func:`twin.kernels.prepare`; ``python -m twin.run``
    does)."""
    again = (partial(build, scenario, seeds=seeds, start_hours=start_hours, controller=controller,
                     controller_params=controller_params, net=net) if compile_helper else None)
    seeds = tuple(int(s) for s in (seeds if seeds is not None else scenario_seeds(scenario)))
    if start_hours is None:
        start_hours = (scenario.start_hour,) * len(seeds)
    start_hours = tuple(int(h) for h in start_hours)
    if len(start_hours) != len(seeds):
        raise ValueError(f"{len(start_hours)} start hours for {len(seeds)} seeds")
    net = net if net is not None else load_case(scenario.network)
    kind = np.array(net.gens.kind)
    idx = {k: np.flatnonzero(kind == k) for k in ("thermal", "wind", "pv")}
    idx["renewable"] = np.concatenate([idx["wind"], idx["pv"]])
    plant, problems = plant_of(scenario)
    ctx = BuildContext(scenario, net, idx)
    comps: dict[str, Component] = {}
    ctrl = None
    for role in plant.roles:
        if role.make is None:                       # the controller stage
            ctrl = _controller(scenario, net, controller, controller_params, problems)
            continue
        try:
            comps[role.name] = role.make(ctx)
        except (ValueError, TypeError) as exc:
            problems.append(role.error_path(str(exc)) if role.path
                            else f"{SECTIONS.get(role.name, role.name)}: {exc}")
    if problems:
        raise ScenarioError(problems, scenario.source or None)
    assert ctrl is not None        # every plant has the controller role; no controller came with a problem
    comps["controller"] = ControllerStage("controller", net, ctrl, devices=plant.devices,
                                          device_inputs=plant.device_inputs)
    if len(seeds) > 1:
        lonely = [n for n, c in comps.items() if not c.can_batch]
        if lonely:
            raise ScenarioError([f"{n}: cannot run {len(seeds)} scenarios at once (it does not "
                                 "batch); use scenarios: 1" for n in lonely],
                                scenario.source or None)
    ctrl.model.add_plant(plant.connections, comps)     # its devices in the candidates' hour
    components = [comps[r.name] for r in plant.roles]
    connections = plant.connections
    n_g = net.n_gen
    external = {"controller": {"gen_available": np.ones(n_g, dtype=bool)},
                "grid": {"gen_available": np.ones(n_g, dtype=bool)},
                "wind": {"available": np.ones(idx["wind"].size, dtype=bool)},
                "solar": {"available": np.ones(idx["pv"].size, dtype=bool)},
                "thermal": {"available": np.ones(idx["thermal"].size, dtype=bool)}}
    events = _fault_events(scenario, net, idx)
    sched = Scheduler(components, connections, events=events, external=external)
    options = getattr(comps.get("grid"), "options", None) or {}
    # the commitment rule every built-in controller shares, then each part's own kernels
    kernels = prepare_kernels(net, [partial(rule_kernels, net), *components], batch=len(seeds),
                              method=options.get("method", "auto"), helper=again)
    return Twin(scenario=scenario, net=net, scheduler=sched, controller=ctrl, seeds=seeds,
                start_hours=start_hours, index=idx, plant=plant, kernels=kernels)


def _controller(scenario: Scenario, net: Network, name: str | None,
                controller_params: Mapping[str, Any] | None, problems: list[str]) -> Controller | None:
    """The run's controller, bound to the scenario's hour model; None (and problems) if unusable."""
    name = name or scenario.controller.name
    if controller_params is None:
        # the scenario's parameters belong to the scenario's controller only
        controller_params = (scenario.controller.params if name == scenario.controller.name
                             else {})
    params = dict(controller_params)
    try:
        ctrl = resolve_controller(name)(net, **params)
        ctrl.bind(HourModel.from_scenario(scenario, net))
        return ctrl
    except ValueError as exc:
        problems.append(f"controller: {exc}")
    except TypeError as exc:
        # a parameter of a type the constructor cannot use ('<' not supported ...): name the
        # parameters, since the constructor's message does not
        given = ", ".join(f"{k}={v!r}" for k, v in params.items())[:200] or "none"
        problems.append(f"controller.params: {name} cannot use its parameters ({given}): {exc}")
    return None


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
