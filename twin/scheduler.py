"""The co-simulation master: a SimPy environment that steps components hour by hour.

The scheduler knows time, ordering and the component protocol
(:mod:`twin.components.base`), and no physics. Each hour the components
step in dependency order, the order of the connections between their ports:

    weather and load -> controller -> thermal units -> power flow -> metrics

then the observers (recorders) see the hour's outputs. A connection either
reads the value its source produced in the same hour (``delayed=False``: the
source must step first) or the value of the previous hour (``delayed=True``:
feedback, e.g. the controller observing last hour's voltages); the order is
the topological order of the undelayed connections, ties kept in the order
the components were given.

The hour is one SimPy process that steps the components in that order, then
lets the observers see it, and waits for the next hour (one event an hour, not
one per component: the hour's order is the same, and the event loop's cost is
paid once). Within one SimPy time, events run in the order they were scheduled;
scheduled input changes (a generator failure and its repair) are SimPy
processes created before the hour's and scheduled earlier, so they act at the
start of their hour, before any component steps.

A run may also stop inside an hour, just before one component steps (its
inputs set): ``run(hours, pause_before=name)``, the way an FMI master holds a
slave between exchanging its inputs and calling doStep. The next ``run``
continues that hour from there. The Gymnasium environment uses it to show an
agent the hour it acts for before it acts.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import simpy

from twin.components.base import Component, ComponentError


@dataclass(frozen=True)
class Connection:
    """Output ``src.src_port`` feeds input ``dst.dst_port`` (same hour, or the previous if ``delayed``)."""

    src: str
    src_port: str
    dst: str
    dst_port: str
    delayed: bool = False


@dataclass(frozen=True)
class InputEvent:
    """At ``t_h``, set ``component.port[:, index] = value`` (an external input, e.g. a failure).

    The value stays until another event changes it; ``label`` is what the
    results say happened.
    """

    t_h: float
    component: str
    port: str
    index: int
    value: Any
    label: str | None = ""
    """What the results' event log says; "" a generated description, None nothing."""


@dataclass
class StepTimes:
    """Wall time spent per component (seconds, summed over the run) and in the scheduler itself."""

    per_component: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    observers: float = 0.0
    total: float = 0.0

    @property
    def scheduler(self) -> float:
        """Time not spent inside components or observers: SimPy, input routing."""
        return self.total - sum(self.per_component.values()) - self.observers


class SchedulerError(ValueError):
    """The wiring of a scenario is wrong: unknown component or port, a cycle, an input fed twice."""


class Scheduler:
    """Steps ``components`` over time with SimPy; see the module docstring.

    ``external`` gives the initial value of inputs no connection feeds (e.g.
    availability masks), by component and port; :class:`InputEvent` s change
    them during the run.
    """

    def __init__(self, components: Sequence[Component], connections: Sequence[Connection], *,
                 dt_h: float = 1.0, events: Sequence[InputEvent] = (),
                 external: dict[str, dict[str, np.ndarray]] | None = None) -> None:
        self.components = {c.name: c for c in components}
        if len(self.components) != len(components):
            raise SchedulerError("component names must be unique")
        self.connections = tuple(connections)
        self.dt_h = float(dt_h)
        self.events = tuple(sorted(events, key=lambda e: e.t_h))
        self.external = {name: {k: np.array(v) for k, v in ports.items()}
                         for name, ports in (external or {}).items()}
        self._check()
        self.order = self._order([c.name for c in components])
        self._feeds: dict[str, list[tuple[Connection, bool]]] = defaultdict(list)
        fed: set[tuple[str, str]] = set()
        for con in self.connections:
            # True: a summed input's second or later source, added to what came before
            self._feeds[con.dst].append((con, (con.dst, con.dst_port) in fed))
            fed.add((con.dst, con.dst_port))
        self._plan = tuple(
            (name, self.components[name],
             tuple((con.dst_port, con.src, con.src_port, con.delayed, add)
                   for con, add in self._feeds.get(name, ())))
            for name in self.order)
        """Each component in order with its feeds resolved once: (input, source, output,
        delayed, added to the one before)."""
        self.now_h = 0.0
        self.times = StepTimes()
        self.event_log: list[tuple[float, str]] = []
        self.trace: list[tuple[float, str]] | None = None  # set to [] to record the step order
        self._hour_start = -1.0
        self.hour_times: dict[str, float] = {}
        """Wall time of each component in the hour being stepped (seconds)."""
        self._failure: ComponentError | None = None
        self._phase = 0
        """Components of the hour ``now_h`` that have stepped already (a paused run)."""
        self._pause_before: str | None = None
        self._paused_at: float | None = None
        self._previous: dict[str, dict] = {}
        self._outputs: dict[str, dict] = {}
        self._ext: dict[str, dict[str, np.ndarray]] = {}

    # -- building -------------------------------------------------------------------------
    def _check(self) -> None:
        problems = []
        fed: dict[tuple[str, str], Connection] = {}
        summed = {(c.name, p.name) for c in self.components.values() for p in c.ports
                  if p.summed and p.causality == "input"}
        for con in self.connections:
            for comp, port, kind in ((con.src, con.src_port, "output"),
                                     (con.dst, con.dst_port, "input")):
                if comp not in self.components:
                    problems.append(f"connection {con.src}.{con.src_port} -> {con.dst}."
                                    f"{con.dst_port}: no component {comp!r}")
                    continue
                names = getattr(self.components[comp], f"{kind}_names")
                if port not in names:
                    problems.append(f"connection {con.src}.{con.src_port} -> {con.dst}."
                                    f"{con.dst_port}: {comp!r} has no {kind} {port!r} "
                                    f"({kind}s: {', '.join(sorted(names)) or 'none'})")
            key = (con.dst, con.dst_port)
            if key in fed and key not in summed:
                problems.append(f"input {con.dst}.{con.dst_port} is fed twice")
            fed[key] = con
        for name, ports in self.external.items():
            if name not in self.components:
                continue        # one for a component the plant lacks feeds nothing: left alone
            known = self.components[name].input_names
            for port in ports:
                if port not in known:
                    problems.append(f"external input {name}.{port}: {name!r} has no input "
                                    f"{port!r} (inputs: {', '.join(sorted(known)) or 'none'})")
        for ev in self.events:
            target = self.components.get(ev.component)
            if target is None or ev.port not in target.input_names:
                problems.append(f"event at t = {ev.t_h:g} h: no input {ev.component}.{ev.port}")
            elif (ev.component, ev.port) in fed:
                problems.append(f"event at t = {ev.t_h:g} h: input {ev.component}.{ev.port} "
                                "is fed by a connection")
        if problems:
            raise SchedulerError("; ".join(problems))

    def _order(self, given: list[str]) -> list[str]:
        after: dict[str, set[str]] = {n: set() for n in given}
        for con in self.connections:
            if not con.delayed:
                after[con.dst].add(con.src)
        order: list[str] = []
        while len(order) < len(given):
            ready = [n for n in given if n not in order and after[n] <= set(order)]
            if not ready:
                stuck = [n for n in given if n not in order]
                raise SchedulerError("same-hour connections form a cycle among "
                                     f"{', '.join(stuck)}; mark a feedback connection delayed")
            order.append(ready[0])
        return order

    # -- running --------------------------------------------------------------------------
    def setup(self, start_h: Sequence[int], seeds: Sequence[int]) -> None:
        """Set every component up for the scenarios (start hours, seeds); time restarts at 0."""
        for name in self.order:
            self.components[name].setup(start_h, seeds)
        n = len(seeds)
        self._ext = {name: {k: np.array(np.broadcast_to(v, (n,) + v.shape[-1:]))
                            for k, v in ports.items()}
                     for name, ports in self.external.items()}
        self._outputs = {name: dict(self.components[name].outputs()) for name in self.order}
        self.now_h = 0.0
        self._phase = 0
        self.times = StepTimes()
        self.event_log = []

    @property
    def paused(self) -> bool:
        """True while a run stopped inside the hour ``now_h`` (see ``pause_before``)."""
        return self._phase > 0

    def run(self, hours: float, observers: Sequence[Callable[[float, dict], None]] = (), *,
            pause_before: str | None = None) -> bool:
        """Advance ``hours`` from the current time; ``observers(t_h, outputs)`` see each hour.

        ``outputs`` maps component name to its output dict after that hour's step.
        A component error stops the run at that hour (earlier hours are observed).
        ``pause_before``: after the ``hours``, go on into the next hour up to that
        component's step (its inputs set) and stop there; returns True if the run paused.
        From a pause, ``hours`` count from the start of the paused hour: ``run(1,
        pause_before=c)`` finishes it and pauses before ``c`` in the next.
        """
        if pause_before is not None and pause_before not in self.components:
            raise SchedulerError(f"pause_before: no component {pause_before!r} (components: "
                                 f"{', '.join(self.order)})")
        env = simpy.Environment(initial_time=self.now_h)
        t0 = time.perf_counter()
        resumed = self._phase
        for ev in self.events:
            if ev.t_h > self.now_h or (ev.t_h == self.now_h and not resumed):
                env.process(self._event_process(env, ev))
        env.process(self._hour_process(env, observers, resumed))
        target = self.now_h + hours
        end = target + (self.dt_h if pause_before is not None else 0.0)
        if pause_before is not None and resumed and hours == 0:
            return True                                  # already there
        self._failure = None
        self._pause_before = pause_before
        self._pause_hour = target
        self._paused_at = None
        try:
            env.run(until=end)
        finally:
            self.times.total += time.perf_counter() - t0
            self._pause_before = None
        if self._failure is not None:
            failure, self._failure = self._failure, None
            raise failure
        if self._paused_at is not None:
            self.now_h = self._paused_at
            return True
        self.now_h = end
        self._phase = 0
        return False

    def _inputs(self, name: str, previous: dict[str, dict], feeds: tuple) -> dict:
        """Component ``name``'s inputs of the hour: its external ones and its ``feeds``."""
        values = dict(self._ext.get(name, {}))
        now = self._outputs
        for port, src, src_port, delayed, add in feeds:
            value = (previous if delayed else now)[src][src_port]
            values[port] = values[port] + value if add else value
        return values

    def _hour_process(self, env: simpy.Environment, observers, phase: int = 0):
        """Each hour: every component from ``phase`` on (0, or where a paused hour resumes)
        steps in order, then the observers see the hour."""
        spent = self.times.per_component
        while self._failure is None and self._paused_at is None:
            t_h = env.now
            if self._hour_start != t_h:
                # the hour's first step: freeze last hour's outputs for delayed feeds (each
                # component's dict is replaced by a new one when it steps, never changed:
                # copying the mapping of them is enough)
                self._previous = dict(self._outputs)
                self._hour_start = t_h
                self.hour_times = {}
            for k in range(phase, len(self._plan)):
                name, comp, feeds = self._plan[k]
                t = time.perf_counter()
                try:
                    # the names were checked when the scheduler was built (_check)
                    comp.take_inputs(self._inputs(name, self._previous, feeds))
                    if name == self._pause_before and t_h == self._pause_hour:
                        # hold it here: stop the run before any other event of this time
                        # (an urgent stop event, as simpy's own run(until=...) schedules one)
                        self._paused_at, self._phase = t_h, k
                        stop = env.event()
                        stop.callbacks.append(simpy.core.StopSimulation.callback)
                        stop._ok, stop._value = True, None
                        env.schedule(stop, simpy.events.URGENT)
                        return
                    comp.do_step(t_h, self.dt_h)
                except ComponentError as exc:
                    # stop this hour here: nothing downstream may step on stale inputs
                    self._failure = exc
                    return
                self._outputs[name] = dict(comp.outputs())
                if comp.messages:
                    self.event_log.extend((t_h, f"{name}: {m}") for m in comp.messages)
                    comp.messages = []
                dt = time.perf_counter() - t
                spent[name] += dt
                self.hour_times[name] = dt
                if self.trace is not None:
                    self.trace.append((t_h, name))
            phase = 0
            t = time.perf_counter()
            for obs in observers:
                obs(t_h, self._outputs)
            self.times.observers += time.perf_counter() - t
            yield env.timeout(self.dt_h)

    def _event_process(self, env: simpy.Environment, ev: InputEvent):
        if ev.t_h > env.now:
            yield env.timeout(ev.t_h - env.now)
        arr = self._ext.setdefault(ev.component, {}).get(ev.port)
        if arr is None:
            raise SchedulerError(f"event at t = {ev.t_h:g} h: input {ev.component}.{ev.port} "
                                 "has no initial value")
        arr = arr.copy()  # never change an array a component may still hold
        arr[:, ev.index] = ev.value
        self._ext[ev.component][ev.port] = arr
        if ev.label is not None:
            self.event_log.append((ev.t_h, ev.label or f"{ev.component}.{ev.port}[{ev.index}]"
                                                       f" = {ev.value}"))

    # -- state ----------------------------------------------------------------------------
    def get_state(self) -> dict:
        """The scheduler's and every component's state, to continue later exactly."""
        if self._phase:
            raise SchedulerError(f"the run is paused inside hour {self.now_h:g}: its state is "
                                 "saved between hours only")
        return {"now_h": self.now_h,
                "external": {n: {k: v.copy() for k, v in p.items()} for n, p in self._ext.items()},
                "outputs": {n: {k: np.array(v) for k, v in o.items()}
                            for n, o in self._outputs.items()},
                "event_log": list(self.event_log),
                "components": {n: self.components[n].get_state() for n in self.order}}

    def set_state(self, state: dict) -> None:
        """Restore :meth:`get_state` (after :meth:`setup` with the same scenarios)."""
        # a state saved by a twin whose components published fewer outputs (an older version)
        # would fail an hour later on a missing input: refuse it here, naming what is missing
        missing = [f"{n}.{port}" for n in self.order
                   for port in sorted(self.components[n].output_names
                                      - set(state["outputs"].get(n, {})))]
        if missing:
            raise SchedulerError(f"the saved state lacks the outputs {', '.join(missing)} "
                                 "(saved by another version of twin?)")
        self.now_h = float(state["now_h"])
        self._ext = {n: {k: np.array(v) for k, v in p.items()}
                     for n, p in state["external"].items()}
        self._outputs = {n: dict(o) for n, o in state["outputs"].items()}
        self.event_log = [tuple(e) for e in state["event_log"]]
        for n in self.order:
            self.components[n].set_state(state["components"][n])
        self._hour_start = -1.0
