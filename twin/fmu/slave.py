"""The runtime inside every FMU twin exports: one twin component behind pythonfmu's ``Fmi2Slave``.

An exported FMU carries no model code, only data in its resources: the scenario file, the
network file where the scenario names one, and :data:`SPEC_FILE`, which says which role of the
scenario's plant to build. :class:`TwinSlave` builds that component with twin's own wiring
(:func:`twin.wiring.collect_plant`, the role's factory, the same name and so the same random
stream as in a run of the scenario) and drives it through the component protocol:

=========================  ====================================================
FMI 2.0                    :class:`TwinSlave`
=========================  ====================================================
fmi2Instantiate            the scenario is read, the component built once to lay out its ports
fmi2Set* (parameters)      ``seed``, ``start_hour`` and the tunable parameters are kept
fmi2ExitInitializationMode rebuilt if a parameter changed, then ``setup([start_hour], [seed])``
fmi2SetReal (inputs)       kept per scalar; sent as ports at the next step
fmi2DoStep(t, dt)          ``set_inputs``, then ``do_step(t / 3600, dt / 3600)``
fmi2GetReal (outputs)      the component's outputs after the last step (or after setup)
fmi2Get/Set/SerializeFMU   the component's ``get_state`` / ``set_state``, as JSON
=========================  ====================================================

Ports become scalars as :mod:`twin.fmu.names` says (``p_avail_mw_W3``); one scenario per FMU
instance (B = 1). A flag is a Real 0.0 / 1.0. An input whose scalars are all NaN is not
given: the component then follows its own default (a thermal unit holds its output), except
a device's settable inputs (a battery's ``p_set_mw``), for which NaN itself means "no
setpoint". Where an input and an output of a component share a port name (the grid's
``gen_p_mw``), the output's scalars are named after ``<port>_out`` (``gen_p_mw_out_W3``).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Collection, Mapping

import numpy as np
from pythonfmu import (Boolean, Fmi2Causality, Fmi2Slave,
                       Fmi2Variability, Integer, Real)
from pythonfmu.default_experiment import DefaultExperiment

from twin.components.base import HOURS_PER_YEAR, Component, Port
from twin.fmu.names import STEP_S, axis_labels, port_record, scalar_names
from twin.grid import Network, load_case
from twin.scenario import load_scenario
from twin.schema import (BUILDER_ARGS, PLANT_BUILDER_ARGS, Scenario, ScenarioError)
from twin.wiring import BuildContext, Role, collect_plant

__all__ = ["SPEC_FILE", "ExportTarget", "Parameter", "PortLayout", "TwinSlave", "load_target",
           "state_from_json", "state_to_json"]

SPEC_FILE = "twin_fmu.json"
"""The resource that says what an FMU builds: ``{"role", "scenario", "network", "model"}``."""
UNIT_KIND = {"wind": "wind", "solar": "pv", "thermal": "thermal"}
"""The kind of generator a default role's own units (axis ``unit``) are."""
MODEL_SECTIONS = ("load", "wind", "solar")
"""Default roles whose parameters are their scenario section's ``params``."""
SPEC_SECTIONS = {"thermal": "thermal", "grid": "power_flow"}
"""Default roles whose parameters are the fields of a scenario section."""
STRUCTURAL = frozenset({"n_quantiles", "bus"})
"""Constructor arguments that are no tunable parameter: they shape the ports (the number of
quantiles) or say where the component is (a battery's bus)."""
PARAMETER_UNITS = (("_mwh", "MWh"), ("_mw", "MW"), ("_mvar", "MVAr"), ("_mva", "MVA"),
                   ("_m_s", "m/s"), ("_w_m2", "W/m2"), ("_deg", "deg"), ("_per_h", "1/h"),
                   ("_pu", "p.u."), ("_h", "h"), ("_day", "d"), ("_hour", "h"))
"""A parameter's unit from the end of its name (twin puts units in names)."""


def _input_starts(net: Network, index: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Start values of the inputs a component needs every hour: the network case's own
    operating point (its loads and setpoints), all units in service, no other injection. Any
    other input starts at NaN: not given."""
    g = net.gens
    return {"p_load_mw": net.p_load_mw, "q_load_mvar": net.q_load_mvar,
            "gen_p_mw": g.p_set_mw, "gen_vm_pu": g.vm_set_pu,
            "thermal_p_mw": g.p_set_mw[index["thermal"]],
            "thermal_on": np.ones(index["thermal"].size),
            "gen_available": np.ones(net.n_gen), "available": np.ones(1),
            "bus_p_inj_mw": np.zeros(1), "bus_q_inj_mvar": np.zeros(1)}


@dataclass(frozen=True)
class Parameter:
    """A parameter of the FMU: ``kind`` is ``integer``, ``real`` or ``boolean``."""

    name: str
    """The constructor's (or the scenario section's) name of it."""
    kind: str
    value: Any
    unit: str = ""
    description: str = ""
    fmu_name: str = ""
    """Its variable's name: ``name``, or ``<name>_param`` where a port's scalar has that name
    (a battery's ``q_mvar``)."""


@dataclass(frozen=True)
class PortLayout:
    """One port of the component as FMU scalars: ``fmu_name`` is the prefix of its scalars,
    ``offset`` the position of its first scalar among the component's inputs (or outputs)."""

    port: Port
    fmu_name: str
    labels: tuple[tuple[str, ...], ...]
    offset: int
    start: np.ndarray | None = None
    """Inputs: one start value per scalar (NaN: not given)."""

    @functools.cached_property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(x) for x in self.labels)

    @functools.cached_property
    def size(self) -> int:
        """(cached: the hour reads it per port, and a frozen dataclass keeps its labels)"""
        return int(np.prod(self.shape, dtype=np.int64))

    @property
    def variables(self) -> list[str]:
        return scalar_names(self.fmu_name, self.labels)

    def record(self) -> dict:
        """Its entry in twin's annotation (:func:`twin.fmu.names.port_record`), with the
        FMU's scalar names."""
        rec = port_record(self.port.name, self.port.unit, self.port.causality, self.port.shape,
                          self.labels, self.port.description)
        rec["variables"] = self.variables
        return rec


@dataclass(frozen=True)
class ExportTarget:
    """One role of a scenario's plant, with what it is built from."""

    scenario: Scenario
    role: Role
    net: Network
    index: Mapping[str, np.ndarray]

    def build(self, changes: Mapping[str, Any] | None = None) -> Component:
        """The component, by the role's own factory, from the scenario with ``changes`` to
        the role's parameters (:meth:`parameters`)."""
        scenario = self.scenario_with(changes or {})
        plant, problems = collect_plant(scenario)
        role = plant.role(self.role.name)
        if problems or role is None or role.make is None:
            raise ScenarioError(problems or [f"{self.role.name}: no component to build"],
                                scenario.source or None)
        return role.make(BuildContext(scenario, self.net, self.index))

    def scenario_with(self, changes: Mapping[str, Any]) -> Scenario:
        """The scenario with ``changes`` to the role's parameters, where the scenario keeps them."""
        sc, name = self.scenario, self.role.name
        if not changes:
            return sc
        if self.role.path:                                      # a plant component
            comps = tuple(dataclasses.replace(c, params={**c.params, **changes})
                          if c.name == name else c for c in sc.plant.components)
            return sc.replace(plant=dataclasses.replace(sc.plant, components=comps))
        if name in MODEL_SECTIONS:
            spec = getattr(sc, name)
            return sc.replace(**{name: dataclasses.replace(spec, params={**spec.params,
                                                                          **changes})})
        section = SPEC_SECTIONS[name]
        return sc.replace(**{section: dataclasses.replace(getattr(sc, section), **changes)})

    def parameters(self, taken: Collection[str] = ()) -> list[Parameter]:
        """The role's scalar numeric (and boolean) parameters, at the scenario's values: a
        section's fields (thermal, grid), or the constructor's keywords with what the scenario
        gives them (load, wind, solar, plant components). ``taken``: the names of the port
        scalars, which a parameter's variable must not have."""
        name = self.role.name
        if name in SPEC_SECTIONS and not self.role.path:
            spec = getattr(self.scenario, SPEC_SECTIONS[name])
            found = [(f.name, getattr(spec, f.name), f.metadata.get("doc", ""))
                     for f in dataclasses.fields(spec)]
        else:
            given = (self.role.params if self.role.path
                     else getattr(self.scenario, name).params) or {}
            skip = BUILDER_ARGS | PLANT_BUILDER_ARGS | STRUCTURAL
            found = [(k, given.get(k, p.default), "")
                     for k, p in inspect.signature(self.role.cls).parameters.items()
                     if k not in skip and p.kind is not p.VAR_KEYWORD]
        taken = {"seed", "start_hour", *taken}
        out = []
        for key, value, doc in found:
            kind = _parameter_kind(value)
            if kind:
                fmu_name = f"{key}_param" if key in taken else key
                out.append(Parameter(key, kind, value, _parameter_unit(key), doc, fmu_name))
        return out

    def layout(self, component: Component) -> tuple[list[PortLayout], list[PortLayout]]:
        """The component's inputs and outputs as FMU scalars (parameter ports are left out:
        they are fixed by the network)."""
        starts = _input_starts(self.net, self.index)
        inputs_named = {p.name for p in component.ports if p.causality == "input"}
        layouts: dict[str, list[PortLayout]] = {"input": [], "output": []}
        for port in component.ports:
            if port.causality not in layouts:
                continue
            labels = tuple(self.labels(axis, component) for axis in port.shape)
            rows = layouts[port.causality]
            offset = sum(x.size for x in rows)
            fmu_name = (f"{port.name}_out" if port.causality == "output"
                        and port.name in inputs_named else port.name)
            start = None
            if port.causality == "input":
                size = int(np.prod([len(x) for x in labels], dtype=np.int64))
                given = starts.get(port.name)
                start = (np.broadcast_to(np.asarray(given, float), (size,)).copy()
                         if given is not None and np.size(given) in (1, size)
                         else np.full(size, np.nan))
            rows.append(PortLayout(port, fmu_name, labels, offset, start))
        return layouts["input"], layouts["output"]

    def labels(self, axis: str, component: Component) -> tuple[str, ...]:
        """The labels of ``axis`` of the component's ports (:func:`twin.fmu.names.axis_labels`)."""
        if axis == "quantile":
            return axis_labels(self.net, axis, n=int(getattr(component, "n_quantiles")))
        if axis == "unit":
            kind = UNIT_KIND.get(self.role.name)
            if kind is None:
                raise ValueError(f"component {self.role.name!r}: its ports have own units "
                                 "(axis 'unit') that are no generators of the network; it "
                                 "cannot be exported")
            return axis_labels(self.net, axis, unit_kind=kind)
        return axis_labels(self.net, axis)


def _parameter_kind(value: Any) -> str | None:
    if isinstance(value, (bool, np.bool_)):
        return "boolean"
    if isinstance(value, (int, np.integer)):
        return "integer"
    if isinstance(value, (float, np.floating)):
        return "real"
    return None


def _parameter_unit(name: str) -> str:
    return next((unit for end, unit in PARAMETER_UNITS if name.endswith(end)), "")


def load_target(scenario_file: str | Path, role: str, *, network: str | Path | None = None
                ) -> ExportTarget:
    """The role ``role`` of the scenario in ``scenario_file``; ``network`` replaces the
    scenario's network (the copy an FMU carries of a network file).

    The scenario's controller is not part of any exported component; it is read as
    ``nominal``, so that a controller's own files (a policy checkpoint) are not needed."""
    over: dict[str, Any] = {"controller": {"name": "nominal"}}
    if network is not None:
        over["network"] = str(network)
    scenario = load_scenario(scenario_file, **over)
    plant, problems = collect_plant(scenario)
    if problems:
        raise ScenarioError(problems, scenario.source or None)
    found = plant.role(role)
    if found is None or found.make is None:
        raise ValueError(f"{scenario.source}: no component {role!r} to export; components: "
                         f"{', '.join(r.name for r in plant.roles if r.make is not None)}")
    net = load_case(scenario.network)
    kind = np.array(net.gens.kind)
    index = {k: np.flatnonzero(kind == k) for k in ("thermal", "wind", "pv")}
    index["renewable"] = np.concatenate([index["wind"], index["pv"]])
    return ExportTarget(scenario, found, net, index)


# -- the slave script's namespace ------------------------------------------------------------------
_PINNED: list[dict] = []


def pin(namespace: dict) -> None:
    """Hold one more reference to an FMU slave script's namespace; the script calls it each
    time it runs.

    pythonfmu 0.7's runtime runs the script again at every fmi2Instantiate, in the module's
    namespace (``PyModule_GetDict``, a borrowed reference), and then releases that namespace
    once as if it owned it. Without a reference to make up for it, the namespace is freed while
    its module still uses it, and the process crashes later (at the second instance of an FMU,
    or in the garbage collector)."""
    _PINNED.append(namespace)


# -- state as JSON -----------------------------------------------------------------------------
def state_to_json(value: Any) -> Any:
    """A component state (:meth:`Component.get_state`) as JSON data: an array becomes
    ``{"ndarray": dtype, "shape", "data"}`` (a complex one ``"re"`` and ``"im"``), a numpy
    number a Python one; generator states are dicts of ints already."""
    if isinstance(value, np.ndarray):
        head = {"ndarray": value.dtype.str, "shape": list(value.shape)}
        if np.iscomplexobj(value):
            return {**head, "re": value.real.ravel().tolist(), "im": value.imag.ravel().tolist()}
        return {**head, "data": value.ravel().tolist()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): state_to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [state_to_json(v) for v in value]
    return value


def state_from_json(value: Any) -> Any:
    """The inverse of :func:`state_to_json`: arrays come back with their dtype and shape."""
    if isinstance(value, Mapping):
        if "ndarray" in value and "shape" in value:
            dtype, shape = np.dtype(value["ndarray"]), tuple(value["shape"])
            if "re" in value:
                flat = np.asarray(value["re"], float) + 1j * np.asarray(value["im"], float)
                return flat.astype(dtype).reshape(shape)
            return np.asarray(value["data"], dtype=dtype).reshape(shape)
        return {k: state_from_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [state_from_json(v) for v in value]
    return value


# -- the slave -----------------------------------------------------------------------------------
class TwinSlave(Fmi2Slave):
    """A twin component as an FMI 2.0 co-simulation slave (see the module docstring)."""

    author = "twin"

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        resources = Path(self.resources)
        spec = json.loads((resources / SPEC_FILE).read_text(encoding="utf-8"))
        network = resources / spec["network"] if spec.get("network") else None
        self.target = load_target(resources / spec["scenario"], spec["role"], network=network)
        self.modelName = spec["model"]
        scenario = self.target.scenario
        self.description = (f"twin component {spec['role']!r} of scenario "
                            f"{scenario.name or spec['scenario']!r} (network {scenario.network})")
        self.default_experiment = DefaultExperiment(start_time=0.0,
                                                    stop_time=HOURS_PER_YEAR * STEP_S,
                                                    step_size=STEP_S)
        self.seed = int(scenario.seed)
        self.start_hour = int(scenario.start_hour)
        self.component: Component | None = self.target.build()
        self._ready = False
        self.input_ports, self.output_ports = self.target.layout(self.component)
        self.parameters = self.target.parameters(
            {v for x in self.input_ports + self.output_ports for v in x.variables})
        self.params = {p.name: p.value for p in self.parameters}
        self._built_with = dict(self.params)
        self._u = np.concatenate([x.start for x in self.input_ports if x.start is not None] or
                                 [np.zeros(0)])
        self._y = np.full(sum(x.size for x in self.output_ports), np.nan)
        self._register()

    # -- variables ---------------------------------------------------------------------------
    def _register(self) -> None:
        par, fixed = Fmi2Causality.parameter, Fmi2Variability.fixed
        self.register_variable(Integer("seed", causality=par, variability=fixed,
                                       description="seed of the scenario (its random stream)",
                                       getter=lambda: self.seed,
                                       setter=lambda v: setattr(self, "seed", int(v))))
        self.register_variable(Integer("start_hour", causality=par, variability=fixed,
                                       description="hour of the year of FMU time 0",
                                       getter=lambda: self.start_hour,
                                       setter=lambda v: setattr(self, "start_hour", int(v))))
        kinds = {"integer": (Integer, int), "real": (Real, float), "boolean": (Boolean, bool)}
        for p in self.parameters:
            var, conv = kinds[p.kind]
            self.register_variable(var(p.fmu_name, causality=par, variability=fixed,
                                       description=p.description or None,
                                       getter=self._param_getter(p.name),
                                       setter=self._param_setter(p.name, conv)))
        for layout in self.input_ports:
            for j, name in enumerate(layout.variables):
                k = layout.offset + j
                self.register_variable(Real(name, causality=Fmi2Causality.input,
                                            variability=Fmi2Variability.discrete,
                                            description=layout.port.description or None,
                                            getter=self._input_getter(k),
                                            setter=self._input_setter(k)))
        for layout in self.output_ports:
            for j, name in enumerate(layout.variables):
                self.register_variable(Real(name, causality=Fmi2Causality.output,
                                            variability=Fmi2Variability.discrete,
                                            description=layout.port.description or None,
                                            getter=self._output_getter(layout.offset + j)))
        names = [v.name for v in self.vars.values()]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"{self.modelName}: variable names used twice: {', '.join(twice)}")
        # where each input and output scalar sits in _u / _y, by value reference: get_real
        # and set_real read and write those arrays in one step instead of a closure per scalar
        by_name = {v.name: vr for vr, v in self.vars.items()}
        self._u_at = {by_name[n]: x.offset + j for x in self.input_ports
                      for j, n in enumerate(x.variables)}
        self._y_at = {by_name[n]: x.offset + j for x in self.output_ports
                      for j, n in enumerate(x.variables)}
        self._picks: dict[tuple, tuple[str, np.ndarray] | None] = {}
        # every input (output) scalar's value reference in the order of _u (_y): a host that
        # exchanges all of them in that order (twin's importer does) is answered by one copy
        self._u_vrs = sorted(self._u_at, key=self._u_at.__getitem__)
        self._y_vrs = sorted(self._y_at, key=self._y_at.__getitem__)
        self._in_plan: list[tuple] | None = None
        """Per input port: name, where its values sit in the hour's (1, n) row of _u, flag,
        NaN means none, its first scalar and its scalars (:meth:`_plan_inputs`)."""
        self._in_views: list[tuple[str, Any]] = []
        """(name, index) of the ports whose (1, ...) array is ``row[index]``, a view."""
        self._in_reshaped: list[tuple[str, int, int, tuple[int, ...]]] = []
        """(name, first, end, shape) of the ports of two axes or more, reshaped."""
        self._in_flags: list[str] = []
        self._checked: Any = slice(0, 0)
        """The scalars of _u that must not be NaN alone: a slice where they are one run."""
        self._out_names = [x.port.name for x in self.output_ports]

    def _pick(self, vrs) -> tuple[str, np.ndarray] | None:
        """Which array (``u`` or ``y``) and positions ``vrs`` are, where they are all inputs or
        all outputs; None for anything else (parameters, a mix), which goes scalar by scalar."""
        key = tuple(vrs)
        if key not in self._picks:
            pick = None
            for name, at in (("y", self._y_at), ("u", self._u_at)):
                if key and all(vr in at for vr in key):
                    pick = (name, np.array([at[vr] for vr in key], dtype=np.int64))
                    break
            self._picks[key] = pick
        return self._picks[key]

    def get_real(self, vrs):
        if vrs == self._y_vrs:                  # every output, in order: the usual call
            return self._y.tolist()
        pick = self._pick(vrs)
        if pick is None:
            return super().get_real(vrs)
        return (self._y if pick[0] == "y" else self._u)[pick[1]].tolist()

    def set_real(self, vrs, values):
        if vrs == self._u_vrs:                  # every input, in order: the usual call
            self._u[:] = values
            return
        pick = self._pick(vrs)
        if pick is None or pick[0] != "u":
            return super().set_real(vrs, values)       # names what is not an input
        self._u[pick[1]] = np.asarray(values, dtype=float)

    # closures per scalar: pythonfmu calls a variable's getter and setter with no context
    def _param_getter(self, name: str):
        return lambda: self.params[name]

    def _param_setter(self, name: str, conv):
        def put(value):
            self.params[name] = conv(value)
        return put

    def _input_getter(self, k: int):
        return lambda: float(self._u[k])

    def _input_setter(self, k: int):
        def put(value):
            self._u[k] = float(value)
        return put

    def _output_getter(self, k: int):
        return lambda: float(self._y[k])

    # -- FMI ---------------------------------------------------------------------------------
    def exit_initialization_mode(self) -> None:
        self._start()

    def do_step(self, current_time: float, step_size: float) -> bool:
        comp = self._component()
        self._send_inputs(comp)
        comp.do_step(current_time / STEP_S, step_size / STEP_S)
        self._read_outputs(comp)
        return True

    def _component(self) -> Component:
        if self.component is None or not self._ready:
            raise RuntimeError(f"{self.modelName}: step before initialization "
                               "(call fmi2ExitInitializationMode first)")
        return self.component

    def _start(self) -> None:
        """Build (again, if a parameter changed) and set up the experiment."""
        if self.component is None or self.params != self._built_with:
            changed = {k: v for k, v in self.params.items() if self._built_with.get(k) != v}
            self.component = self.target.build(changed)
            self._built_with = dict(self.params)
        self.component.setup([self.start_hour], [self.seed])
        self._ready = True
        self._read_outputs(self.component)

    def _plan_inputs(self, comp: Component) -> list[tuple]:
        """What :meth:`_send_inputs` needs of each input port, made once: its name, the
        index of its values in the hour's ``(1, n)`` row of ``_u`` (a slice, or a position for
        a port of one value; ports of two axes are reshaped), whether it is a flag, whether
        NaN is its value "none" (a device's settable input), and its first and last scalar."""
        nan_means_none = set(comp.device.settable) if comp.device else set()
        plan: list[tuple] = []
        checked: list[int] = []
        self._in_views, self._in_reshaped, self._in_flags = [], [], []
        for x in self.input_ports:
            a, b = x.offset, x.offset + x.size
            name, nan_ok = x.port.name, x.port.name in nan_means_none
            at: Any = (slice(None), a) if not x.shape else (slice(None), slice(a, b))
            shape = (1,) + x.shape if len(x.shape) > 1 else None
            plan.append((name, at, shape, x.port.unit == "1", nan_ok, a, b, x.variables))
            if shape is None:
                self._in_views.append((name, at))
            else:
                self._in_reshaped.append((name, a, b, shape))
            if x.port.unit == "1":
                self._in_flags.append(name)
            if not nan_ok:
                checked.extend(range(a, b))
        if not checked:
            self._checked = slice(0, 0)
        elif checked == list(range(checked[0], checked[-1] + 1)):
            self._checked = slice(checked[0], checked[-1] + 1)
        else:
            self._checked = np.array(checked, dtype=np.int64)
        return plan

    def _send_inputs(self, comp: Component) -> None:
        """The hour's inputs to the component: views of one copy of ``_u`` (so that nothing
        it keeps changes with the next fmi2SetReal). A port all NaN is not given, a port
        partly NaN refused, except for a device's settable inputs, for which NaN is a value."""
        if self._in_plan is None:
            self._in_plan = self._plan_inputs(comp)
        row = self._u.reshape(1, -1).copy()
        # a sum is NaN where a checked scalar is NaN (or where infinities cancel: the port by
        # port path then finds none)
        total = np.add.reduce(row[0, self._checked])
        if total != total:
            self._send_some(comp, row)
            return
        given = {name: row[at] for name, at in self._in_views}   # the usual hour: every port
        for name, a, b, shape in self._in_reshaped:
            given[name] = row[:, a:b].reshape(shape)
        for name in self._in_flags:
            given[name] = given[name] != 0.0
        comp.set_inputs(given)

    def _send_some(self, comp: Component, row: np.ndarray) -> None:
        """:meth:`_send_inputs` in an hour where some ports are NaN, port by port."""
        assert self._in_plan is not None
        u = row[0]
        given, unset = {}, []
        for name, at, shape, flag, nan_ok, a, b, variables in self._in_plan:
            if not nan_ok:
                gap = int(np.isnan(u[a:b]).sum())
                if gap == b - a:
                    unset.append(name)          # not given: the component's own default
                    continue
                if gap:
                    bad = [v for v, m in zip(variables, np.isnan(u[a:b]), strict=True) if m]
                    raise ValueError(f"input {name}: {', '.join(bad[:5])} are NaN while "
                                     "other scalars of the port are set; set all or none "
                                     "of them")
            array = row[at] if shape is None else row[:, a:b].reshape(shape)
            given[name] = array != 0.0 if flag else array
        if unset:
            comp.unset_inputs(unset)
        comp.set_inputs(given)

    def _read_outputs(self, comp: Component) -> None:
        out = comp.outputs()
        if self._y.size:
            # B = 1: each output is (1, ...); flattened (axis None), its scalars row-major as
            # the FMU's variables
            np.concatenate([out[n] for n in self._out_names], axis=None, out=self._y,
                           casting="unsafe")

    # -- state -------------------------------------------------------------------------------
    def _get_fmu_state(self) -> dict[str, Any]:
        comp = self.component if self._ready else None
        return {"seed": self.seed, "start_hour": self.start_hour, "params": dict(self.params),
                "inputs": self._u.tolist(), "outputs": self._y.tolist(),
                "component": state_to_json(comp.get_state()) if comp is not None else None}

    def _set_fmu_state(self, state: Mapping[str, Any]) -> None:
        self.seed, self.start_hour = int(state["seed"]), int(state["start_hour"])
        self.params = dict(state["params"])
        self._u = np.asarray(state["inputs"], dtype=float)
        if state["component"] is None:
            self._ready = False
        else:
            self._start()
            comp = self._component()
            self._send_inputs(comp)
            comp.set_state(state_from_json(state["component"]))
        self._y = np.asarray(state["outputs"], dtype=float)

    def record(self) -> list[dict]:
        """twin's annotation of this FMU's ports (:func:`twin.fmu.names.port_record` entries)."""
        return [x.record() for x in self.input_ports + self.output_ports]
