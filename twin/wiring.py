"""The plant as data: its components by role, how each is made, and the connections of their ports.

Issue 14. :func:`describe_plant` turns a scenario into a :class:`Plant`: the paper's plant
(:data:`DEFAULT_ORDER`, :func:`default_connections`), then the scenario's ``plant``
section, which adds components or replaces a default role and wires them by port name::

    plant:
      components:
        battery: {model: battery, params: {bus: 18, e_max_mwh: 2.0}}   # alias or module:Class
      connections:
        - {from: battery.bus_p_mw, to: grid.bus_p_inj_mw}
        - {from: grid.slack_p_mw, to: battery.slack_p_mw, delayed: true}

A connection into an input that a default connection feeds replaces that one. Names are
resolved by :func:`resolve_component` (an alias of :data:`twin.schema.PLANT_MODELS` or
``"module:Class"``, never evaluated). :func:`wiring_problems` checks the wiring from the
classes' port declarations before anything is built (STYLE principle 2): unknown components
and ports, units and shapes that disagree, an input fed twice, same-hour cycles. Every
problem is named with its key path and raised together, as the scheduler's checks do.

Shapes: a port's axes are named (``bus``, ``gen``, ``wind``); ``unit`` is a component's own
units, whose number the builder gives it, and matches any axis of the other side.

Devices (a component with a :class:`~twin.components.base.Device` declaration, such as the
battery) are wired to the controller stage by :func:`device_connections`: what a controller
sees of them and what it may set, in :class:`twin.control.Observation` / ``Action.devices``.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from twin.components.base import Component, Port, device_of
from twin.components.grid import GridPowerFlow
from twin.components.reward import HourlyMetrics
from twin.components.thermal import ThermalUnits
from twin.control import ControllerStage
from twin.grid import Network
from twin.plant import GRADED_GRID_PORTS
from twin.registry import resolve
from twin.scheduler import Connection
from twin.schema import (COMPONENT_MODELS, PLANT_MODELS, PlantSpec, Scenario, ScenarioError)

C = Connection
DEFAULT_ORDER = ("load", "wind", "solar", "controller", "thermal", "grid", "metrics")
"""The paper's components in the order given to the scheduler (its ties follow it)."""
OWN_UNITS = "unit"
"""The axis name of a component's own units: it matches any axis (see the module docstring)."""


@dataclass(frozen=True)
class BuildContext:
    """What a factory builds a component from."""

    scenario: Scenario
    net: Network
    index: Mapping[str, np.ndarray]
    """Generator positions by kind: ``thermal``, ``wind``, ``pv``, ``renewable``."""


@dataclass(frozen=True)
class Role:
    """One component of the plant: its name, its class, and how it is made."""

    name: str
    cls: type[Component]
    make: Callable[[BuildContext], Component] | None
    """None for the controller stage, which :func:`twin.build.build` makes with its controller."""
    path: str = ""
    """Where the scenario defines it (``plant.components.battery``); "" for a default role."""
    params: Mapping | None = None
    extra_ports: tuple[Port, ...] = ()
    """Ports beyond the class's: the controller stage's ports of the plant's devices."""

    @property
    def ports(self) -> tuple[Port, ...]:
        return tuple(self.cls.ports) + self.extra_ports

    def error_path(self, message: str) -> str:
        """A constructor's ``key: problem`` message placed at the key's path."""
        head, sep, rest = message.partition(":")
        if sep and self.params and head.strip() in self.params:
            return f"{self.path}.params.{head.strip()}:{rest}"
        return f"{self.path}: {message}"


@dataclass(frozen=True)
class Link:
    """A connection and where the scenario gives it (``plant.connections[2]``; "" a default)."""

    connection: Connection
    path: str = ""


@dataclass(frozen=True)
class Plant:
    """The components by role (in the scheduler's given order) and their connections."""

    roles: tuple[Role, ...]
    links: tuple[Link, ...]
    device_inputs: Mapping[str, tuple[Port, ...]] = dataclasses.field(default_factory=dict)
    """Each device's inputs that read last hour's value of another component, which the
    controller stage is fed too (:func:`mirror_device_inputs`)."""

    @property
    def connections(self) -> list[Connection]:
        return [link.connection for link in self.links]

    def role(self, name: str) -> Role | None:
        return next((r for r in self.roles if r.name == name), None)

    @property
    def devices(self) -> dict[str, type[Component]]:
        """The components a controller sees and may set (:class:`~twin.components.base.Device`)."""
        return {r.name: r.cls for r in self.roles if r.cls.device is not None}


# -- names ---------------------------------------------------------------------------------
def resolve_component(name: str) -> type[Component]:
    """The component class of an alias (:data:`twin.schema.PLANT_MODELS`) or ``"module:Class"``
    (:func:`twin.registry.resolve`); a ValueError says what is known, the nearest name, and
    why an import failed."""
    return resolve(name, PLANT_MODELS, what="component model", base=Component,
                   optional={"fmu": ({"fmpy", "lxml", "attrs"}, "pip install 'twin[fmu]' (from a checkout: pip install -e '.[fmu]')")})


def model_class(section: str, model: str) -> type[Component]:
    """The component class of ``model`` in a scenario's ``section`` (``load``, ``wind``, ``solar``):
    the names are the schema's (:data:`twin.schema.COMPONENT_MODELS`), resolved here."""
    module, _, cls = COMPONENT_MODELS[section][model].partition(":")
    return getattr(importlib.import_module(module), cls)


# -- the paper's plant -----------------------------------------------------------------------
def _data_args(cls: Callable[..., Component], ctx: BuildContext, names) -> dict:
    """What a model that reads the user's files (:mod:`twin.components.timeseries`) takes from
    the builder, where its constructor asks for it: the names its columns go by (the units',
    or the buses' numbers), the scenario's folder (a relative path is read against it) and
    the hours the run plays (a file shorter than a year must hold them)."""
    sc = ctx.scenario
    given = {"names": tuple(names), "base_dir": Path(sc.source).parent if sc.source else None,
             "run_hours": (sc.start_hour, sc.hours)}
    takes = inspect.signature(cls).parameters
    return {k: v for k, v in given.items() if k in takes}


def _load(ctx: BuildContext) -> Component:
    spec, net = ctx.scenario.load, ctx.net
    make: Callable[..., Component] = model_class("load", spec.model)     # the model's own keywords
    extra = _data_args(make, ctx, (str(int(b)) for b in net.bus_id))
    return make(name="load", p_peak_mw=net.p_load_mw, q_peak_mvar=net.q_load_mvar, **extra,
                **spec.params)


def _renewable(section: str, kind: str) -> Callable[[BuildContext], Component]:
    def make(ctx: BuildContext) -> Component:
        spec = getattr(ctx.scenario, section)
        model: Callable[..., Component] = model_class(section, spec.model)   # its own keywords
        units = ctx.index[kind]
        extra = _data_args(model, ctx, (ctx.net.gens.name[i] for i in units))
        return model(name=section, p_rated_mw=ctx.net.gens.p_max_mw[units], **extra,
                     **spec.params)
    return make


def _thermal(ctx: BuildContext) -> Component:
    th, gens, i = ctx.scenario.thermal, ctx.net.gens, ctx.index["thermal"]
    return ThermalUnits("thermal", gens.p_min_mw[i], gens.p_max_mw[i],
                        ramp_mw_per_h=th.ramp_fraction * gens.p_max_mw[i], min_up_h=th.min_up_h,
                        min_down_h=th.min_down_h, initial_on=th.initial_on, cost_a=th.cost_a,
                        cost_b=th.cost_b, cost_c=th.cost_c)


def _grid(ctx: BuildContext) -> Component:
    pf = ctx.scenario.power_flow
    return GridPowerFlow("grid", ctx.net, thermal_index=ctx.index["thermal"], method=pf.method,
                         tol_mva=pf.tol_mva, max_iter=pf.max_iter,
                         enforce_q_limits=pf.enforce_q_limits)


def _metrics(ctx: BuildContext) -> Component:
    rw, co = ctx.scenario.reward, ctx.scenario.costs
    return HourlyMetrics("metrics", ctx.net, w_vol=rw.w_vol, w_rer=rw.w_rer, w_gen=rw.w_gen,
                         penalty=rw.penalty, c_reserve=co.reserve, c_penalty=co.penalty)


def default_roles(scenario: Scenario) -> tuple[Role, ...]:
    """The paper's components (the scenario's load, wind and solar models), in
    :data:`DEFAULT_ORDER`."""
    return (Role("load", model_class("load", scenario.load.model), _load),
            Role("wind", model_class("wind", scenario.wind.model), _renewable("wind", "wind")),
            Role("solar", model_class("solar", scenario.solar.model), _renewable("solar", "pv")),
            Role("controller", ControllerStage, None),
            Role("thermal", ThermalUnits, _thermal),
            Role("grid", GridPowerFlow, _grid),
            Role("metrics", HourlyMetrics, _metrics))


def default_connections() -> list[Connection]:
    """The paper's wiring, in the order of an hour; the controller reads last hour's thermal
    and grid state (delayed connections)."""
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


# -- the scenario's plant --------------------------------------------------------------------
def _plant_factory(name: str, cls: type[Component], params: Mapping
                   ) -> Callable[[BuildContext], Component]:
    takes_net = "net" in inspect.signature(cls).parameters

    def make(ctx: BuildContext) -> Component:
        return cls(name=name, **({"net": ctx.net} if takes_net else {}), **dict(params))
    return make


def describe_plant(scenario: Scenario) -> Plant:
    """The plant of ``scenario``; a :class:`ScenarioError` lists every problem of its wiring."""
    plant, problems = collect_plant(scenario)
    if problems:
        raise ScenarioError(problems, scenario.source or None)
    return plant


def plant_problems(scenario: Scenario) -> list[str]:
    """What is wrong with the plant of ``scenario`` (nothing: [])."""
    return collect_plant(scenario)[1]


def collect_plant(scenario: Scenario) -> tuple[Plant, list[str]]:
    spec: PlantSpec = scenario.plant
    problems: list[str] = []
    base_dir = Path(scenario.source).parent if scenario.source else None
    roles = {r.name: r for r in default_roles(scenario)}
    for comp in spec.components:
        path = f"plant.components.{comp.name}"
        if comp.name == "controller":
            problems.append(f"{path}: the controller stage is the scenario's controller "
                            "(controller: {name: ...}); give this component another name")
            continue
        try:
            cls = resolve_component(comp.model)
        except ValueError as exc:
            problems.append(f"{path}.model: {exc}")
            continue
        try:
            cls = cls.specialise(comp.name, comp.params, base_dir)
        except ValueError as exc:
            problems.append(_params_path(path, comp.params, str(exc)))
            continue
        roles[comp.name] = Role(comp.name, cls, _plant_factory(comp.name, cls, comp.params),
                                path, comp.params)
    devices = {n: r.cls for n, r in roles.items() if r.cls.device is not None}
    problems += _device_problems(roles, devices)
    links = [Link(c) for c in default_connections() + device_connections(devices)]
    given: dict[tuple[str, str], str] = {}
    for i, ln in enumerate(spec.connections):
        path = f"plant.connections[{i}]"
        key = (ln.dst, ln.dst_port)
        dst_port = _port(roles[ln.dst], ln.dst_port, "input") if ln.dst in roles else None
        if key in given and not (dst_port is not None and dst_port.summed):
            problems.append(f"{path}.to: input {ln.dst}.{ln.dst_port} is fed already by "
                            f"{given[key]}; an input takes one connection (only summed "
                            "inputs, the grid's bus_p_inj_mw and bus_q_inj_mvar, take several)")
            continue
        given[key] = path
        # a scenario's connection into an input that a default one feeds replaces it
        links = [lk for lk in links if lk.path or (lk.connection.dst, lk.connection.dst_port)
                 != key]
        links.append(Link(C(ln.src, ln.src_port, ln.dst, ln.dst_port, ln.delayed), path))
    inputs: dict[str, tuple[Port, ...]] = {}
    if devices and not problems:
        inputs, mirrors = mirror_device_inputs(links, roles, devices)
        links += mirrors
        roles["controller"] = dataclasses.replace(
            roles["controller"], extra_ports=ControllerStage.device_ports(devices, inputs))
    plant = Plant(tuple(roles.values()), tuple(links), inputs)
    if not problems:
        problems += wiring_problems(plant)
    return plant, problems


def _params_path(path: str, params: Mapping, message: str) -> str:
    """A ``key: problem`` message of a component's params placed at the key's path."""
    head, sep, rest = message.partition(":")
    if sep and head.strip() in params:
        return f"{path}.params.{head.strip()}:{rest}"
    return f"{path}.params: {message}"


def device_connections(devices: Mapping[str, type[Component]]) -> list[Connection]:
    """Each device's observed outputs into the controller stage (last hour's: delayed), and its
    settable inputs from it (``<device>.<port>`` on the stage)."""
    cons = []
    for name, cls in devices.items():
        dev = device_of(cls)
        cons += [C(name, p, "controller", f"{name}.{p}", delayed=True) for p in dev.observe]
        cons += [C("controller", f"{name}.{p}", name, p) for p in dev.settable]
    return cons


def mirror_device_inputs(links: list[Link], roles: Mapping[str, Role],
                         devices: Mapping[str, type[Component]]
                         ) -> tuple[dict[str, tuple[Port, ...]], list[Link]]:
    """Each device's inputs that read last hour's value of another component (delayed, not
    from the controller stage: a battery's ``grid.p_loss_mw``), and the same connections into
    the stage's ``<device>.<port>``: the controller, and with it the hour model, sees what the
    device's step reads this hour (:attr:`twin.control.Observation.device_inputs`)."""
    inputs: dict[str, list[Port]] = {}
    mirrors = []
    for link in links:
        con = link.connection
        if con.dst not in devices or not con.delayed or con.src == "controller":
            continue
        if con.dst_port in device_of(devices[con.dst]).settable:
            continue
        port = _port(roles[con.dst], con.dst_port, "input")
        src = _port(roles[con.src], con.src_port, "output") if con.src in roles else None
        if port is None or src is None or src.unit != port.unit or not _shapes_agree(
                src.shape, port.shape):
            continue                          # wiring_problems names it, once
        inputs.setdefault(con.dst, []).append(port)
        mirrors.append(Link(C(con.src, con.src_port, "controller", f"{con.dst}.{con.dst_port}",
                              delayed=True), link.path))
    return {n: tuple(p) for n, p in inputs.items()}, mirrors


def _device_problems(roles: Mapping[str, Role], devices: Mapping[str, type[Component]]
                     ) -> list[str]:
    """A device must name ports it has; what a controller sets is one value per scenario."""
    problems = []
    for name, cls in devices.items():
        where = roles[name].path or name
        for side, causality in (("observe", "output"), ("settable", "input")):
            for port in getattr(cls.device, side):
                found = _port(roles[name], port, causality)
                if found is None:
                    problems.append(f"{where}: {cls.__name__}.device.{side} names {port!r}, "
                                    f"which is no {causality} of it")
                elif side == "settable" and found.shape:
                    problems.append(f"{where}: {cls.__name__}.device.settable {port!r} has "
                                    f"shape {found.shape}; a setpoint is one value per scenario")
    return problems


# -- the checks ------------------------------------------------------------------------------
def _port(role: Role, name: str, causality: str) -> Port | None:
    return next((p for p in role.ports if p.name == name and p.causality == causality), None)


def _shapes_agree(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    return len(a) == len(b) and all(x == y or OWN_UNITS in (x, y)
                                    for x, y in zip(a, b, strict=True))


def wiring_problems(plant: Plant) -> list[str]:
    """Every problem of ``plant``'s wiring, each with the key path that causes it."""
    problems: list[str] = []
    roles = {r.name: r for r in plant.roles}
    for link in plant.links:
        con = link.connection
        ends = {"from": (con.src, con.src_port, "output"), "to": (con.dst, con.dst_port, "input")}
        # a default connection's problem comes from the role that replaced its default
        blame = link.path or next((roles[n].path for n in (con.src, con.dst)
                                   if n in roles and roles[n].path), "plant")
        what = "" if link.path else (f" (the default connection {con.src}.{con.src_port} -> "
                                     f"{con.dst}.{con.dst_port})")
        ports: dict[str, Port] = {}
        for side, (comp, port, causality) in ends.items():
            where = f"{blame}.{side}" if link.path else blame
            if comp not in roles:
                near = difflib.get_close_matches(comp, roles, n=1)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
                problems.append(f"{where}: no component {comp!r}{hint}; components: "
                                f"{', '.join(roles)}{what}")
                continue
            found = _port(roles[comp], port, causality)
            if found is None:
                names = sorted({p.name for p in roles[comp].ports
                                if p.causality == causality})
                near = difflib.get_close_matches(port, names, n=1)
                hint = f" (did you mean {near[0]!r}?)" if near else ""
                problems.append(f"{where}: {comp!r} has no {causality} {port!r}{hint}; "
                                f"{causality}s: {', '.join(names) or 'none'}{what}")
                continue
            ports[side] = found
        if len(ports) < 2:
            continue
        src, dst = ports["from"], ports["to"]
        pair = f"{con.src}.{con.src_port} -> {con.dst}.{con.dst_port}"
        if src.unit != dst.unit:
            problems.append(f"{blame}: units disagree in {pair}: {src.unit or 'none'} into "
                            f"{dst.unit or 'none'}; connect an output of the input's unit")
        if not _shapes_agree(src.shape, dst.shape):
            problems.append(f"{blame}: shapes disagree in {pair}: ({', '.join(src.shape)}) "
                            f"into ({', '.join(dst.shape)}) (per scenario)")
    problems += _cycle_problems(plant, roles)
    return problems


def _cycle_problems(plant: Plant, roles: Mapping[str, Role]) -> list[str]:
    """A cycle of same-hour connections, named by its connections and where each is given."""
    after: dict[str, list[Link]] = {n: [] for n in roles}
    for link in plant.links:
        con = link.connection
        if not con.delayed and con.src in roles and con.dst in roles:
            after[con.dst].append(link)
    state: dict[str, int] = {}
    stack: list[Link] = []

    def visit(n: str) -> list[Link] | None:
        state[n] = 1
        for link in after[n]:
            m = link.connection.src
            stack.append(link)
            if state.get(m) == 1:
                start = next(i for i, lk in enumerate(stack) if lk.connection.dst == m)
                return stack[start:]
            if m not in state:
                found = visit(m)
                if found:
                    return found
            stack.pop()
        state[n] = 2
        return None

    for n in roles:
        if n not in state:
            cycle = visit(n)
            if cycle:
                steps = ", ".join(f"{lk.connection.src}.{lk.connection.src_port} -> "
                                  f"{lk.connection.dst}.{lk.connection.dst_port}"
                                  f" ({lk.path or 'default'})" for lk in reversed(cycle))
                where = next((lk.path for lk in cycle if lk.path), "plant.connections")
                return [(f"{where}: same-hour connections form a cycle: {steps}; mark a "
                         "feedback connection delayed: true (it then reads last hour's value)")]
    return []
