"""An FMU as a plant component (``model: fmu``): FMI 2.0 and 3.0 co-simulation, through fmpy.

The scenario names the FMU, its parameters and how its variables map onto twin's ports
(:mod:`twin.fmu.plan`, which also runs the checks an FMU gets on the way in). The wiring asks
:meth:`FmuComponent.specialise` for a class whose ports are the mapped ones, so that the plant's
connections are checked against them before anything runs, like a native component's.

Life of the FMU, per scenario row b of a batch (B rows run as B instances of the one
unpacked FMU, so batched runs and the evaluation protocol work): the FMU is unpacked once
into a private temporary folder; each instance is instantiated once and reused (loading an
FMU again and again leaks: fmpy issues #110 and #608); every :meth:`setup` resets it (FMI
``Reset``), sets the parameters (an FMU parameter ``seed`` / ``start_hour`` takes the row's
seed and start hour unless the scenario sets it), and initialises it; every hour sets the
inputs, calls ``doStep`` over 3600 s (:data:`twin.fmu.names.STEP_S`) and reads the outputs.
:meth:`close` terminates and frees the instances and removes the folder; the run calls it
at the end, after an error and after Ctrl-C, and a finaliser calls it for a component that
is dropped without it.

A failing FMI call (``doStep`` returning an error among them) raises a
:class:`~twin.components.base.ComponentError` naming the FMU, the scenario row, the call and
the FMU's own log messages, at the simulated hour. State: where the FMU can get, set and
serialise its state (``canGetAndSetFMUstate`` and ``canSerializeFMUstate``), the serialised
states are the component's checkpoint; where it cannot, restoring one (``--resume``) is refused.
"""

from __future__ import annotations

import itertools
import shutil
import sys
import tempfile
import weakref
from ctypes import POINTER, byref, c_bool, c_double, c_int, c_size_t, c_uint, c_void_p
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np

from twin.arrays import row_sum
from twin.components.base import Component, ComponentError, Port
from twin.fmu.names import STEP_S, axis_labels, scalar_names
from twin.fmu.plan import FmuPlan, Mapped, plan_fmu

__all__ = ["FmuComponent"]

_SELF_SET = ("seed", "start_hour")
"""FMU parameters twin sets per scenario row where the FMU has them (twin's exported FMUs do)."""


@dataclass(frozen=True)
class _Io:
    """A mapped port resolved on the network: its FMU value references and where they sit."""

    mapped: Mapped
    vrs: tuple[int, ...]
    types: tuple[str, ...]
    shape: tuple[int, ...]
    """The port's per-scenario shape."""
    index: np.ndarray | None = None
    """``sum``: the entries added (None: all); ``at``: the one entry."""


class FmuComponent(Component):
    """A plant component that runs an FMU; see the module docstring.

    ``path``: the FMU; ``parameters``: its parameters by name; ``ports``: twin port -> FMU
    variable(s) (:mod:`twin.fmu.plan`; optional for an FMU twin exported); ``device``: what a
    controller sees of it and may set, as a native device declares it; ``validate``: fmpy's
    validation of the model description (on by default).
    """

    ports: ClassVar[tuple[Port, ...]] = ()
    plan: ClassVar[FmuPlan | None] = None
    """The checked FMU and its mapping; set on the class :meth:`specialise` makes."""

    @classmethod
    def specialise(cls, name: str, params: Mapping[str, Any], base_dir: Path | None
                   ) -> type["FmuComponent"]:
        """The class of component ``name`` with these ``params``: its ports and device those of
        the FMU's mapping. A ValueError lists every problem of the FMU and its mapping."""
        plan = plan_fmu(params, base_dir)
        return type(f"FmuComponent_{name}", (cls,), {"ports": plan.ports, "device": plan.device,
                                                     "plan": plan, "__module__": cls.__module__})

    def __init__(self, name: str, net, *, path: str, parameters: Mapping | None = None,
                 ports: Mapping | None = None, device: Mapping | None = None,
                 validate: bool = True) -> None:
        super().__init__(name)
        plan = type(self).plan
        if plan is None:                     # made directly, not through the wiring
            plan = plan_fmu({"path": path, "parameters": parameters, "ports": ports,
                             "device": device, "validate": validate}, None)
            self.ports = plan.ports          # type: ignore[misc]  # an instance's own ports
            self.device = plan.device        # type: ignore[misc]
        self._plan = plan
        self.net = net
        problems: list[str] = []
        self._io = [io for m in plan.mapped if (io := self._resolve(m, problems)) is not None]
        if problems:
            raise ValueError("; ".join(f"FMU {plan.path.name}: {p}" for p in problems))
        self._inputs = [io for io in self._io if io.mapped.port.causality == "input"]
        self._outputs = [io for io in self._io if io.mapped.port.causality == "output"]
        self._in_slots, self._n_in = _slots(self._inputs)
        self._out_slots, self._n_out = _slots(self._outputs)
        # what the hour reads of each port, as plain tuples: name, where it sits in the
        # (B, n) rows of FMU values (:func:`_block`), its slots, how it maps
        self._in_names = tuple(io.mapped.port.name for io in self._inputs)
        self._in_set = frozenset(self._in_names)
        self._in_layout = [(n, _block(*self._in_slots[n], io.shape), *self._in_slots[n],
                            io.mapped.how == "sum", io.index, io.shape)
                           for n, io in zip(self._in_names, self._inputs)]
        self._out_layout = [(io.mapped.port.name,
                             _block(*self._out_slots[io.mapped.port.name], io.shape),
                             *self._out_slots[io.mapped.port.name],
                             int(io.index[0]) if io.mapped.how == "at" and io.index is not None
                             else -1, io.shape) for io in self._outputs]
        # the usual ports: one value or one axis, each value its own FMU variable
        self._in_blocks = [(name, block) for name, block, _, _, summed, _, _ in self._in_layout
                           if block is not None and not summed]
        self._out_blocks = [(name, block) for name, block, _, _, at, _ in self._out_layout
                            if block is not None and at < 0]
        # the others: sums, "at" outputs, ports of two axes
        self._in_others = [x for x in self._in_layout if x[1] is None or x[4]]
        self._out_others = [x for x in self._out_layout if x[1] is None or x[4] >= 0]
        self._x = np.zeros((0, self._n_in))
        """The hour's FMU input values, one row per scenario; the instances' buffers."""
        self._exchanges: list[_Exchange] = []
        self._instances: list[Any] = []
        self._initialised: list[bool] = []
        self._logs: list[_Log] = []
        self._callbacks: list[Any] = []
        self._unzipped: str | None = None
        self._seeds: list[int] = []
        self._closer = weakref.finalize(self, _free, self._instances, self._initialised, None)

    # -- mapping on the network ---------------------------------------------------------------
    def _labels(self, m: Mapped) -> list[tuple[str, ...]]:
        if m.labels is not None:
            return list(m.labels)
        return [axis_labels(self.net, axis, unit_kind=m.unit_kind) for axis in m.port.shape]

    def _resolve(self, m: Mapped, problems: list[str]) -> _Io | None:
        variables = self._plan.variables
        labels = self._labels(m)
        shape = tuple(len(x) for x in labels)
        where = f"ports.{m.port.name}"
        if m.names is not None:
            names = list(m.names)
        elif m.how == "each":
            names = scalar_names(m.var, labels)
        else:
            names = [m.var]
        if m.how == "each":
            missing = [n for n in names if n not in variables]
            if missing:
                problems.append(f"{where}: the FMU has no variable {missing[0]!r}"
                                + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
                return None
        index = None
        if m.how in ("sum", "at"):
            known = labels[0]
            picked = m.over if m.how == "sum" else (m.at,)
            bad = [x for x in picked if x not in known]
            if bad:
                problems.append(f"{where}: {', '.join(map(repr, bad))} not on the {m.port.shape[0]} "
                                f"axis ({', '.join(known[:6])}, ...)")
                return None
            if picked:
                index = np.array([known.index(x) for x in picked], dtype=np.int64)
        mvs = [variables[n] for n in names]
        return _Io(m, tuple(int(v.valueReference) for v in mvs), tuple(v.type for v in mvs),
                   shape, index)

    # -- the protocol ---------------------------------------------------------------------------
    def setup(self, start_h: Sequence[int], seeds: Sequence[int]) -> None:
        self._seeds = [int(s) for s in seeds]
        super().setup(start_h, seeds)

    def _setup(self) -> None:
        b = self.n_scenarios
        while len(self._instances) > b:
            _free_one(self._instances.pop(), self._initialised.pop())
            self._logs.pop()
            self._callbacks.pop()
            self._exchanges.pop()
        while len(self._instances) < b:
            self._instantiate(len(self._instances))
        if self._x.shape[0] != b:
            self._x = np.zeros((b, self._n_in))
        rows = []
        for i in range(b):
            self._exchanges[i].bind(self._x[i])
            self._call(i, 0.0, "initialise", self._initialise, i)
            rows.append(self._read(i, 0.0))
        self._publish(rows)

    def _step(self, t_h: float, dt_h: float) -> None:
        # set_inputs admits inputs only: as many as there are inputs is all of them
        given = (self._in_set if len(self._in) == len(self._in_set)
                 else frozenset(self._in.keys() & self._in_set))
        x = self._input_rows(given)
        y = np.empty((self.n_scenarios, self._n_out))
        for i, ex in enumerate(self._exchanges):
            ex.step(x is not None, given, t_h * STEP_S, dt_h * STEP_S, y[i],
                    lambda what, status, i=i: self._failed(i, t_h, what, status))
        self._publish_flat(y)

    def _input_rows(self, given: frozenset) -> np.ndarray | None:
        """(B, n_in) the hour's FMU input values, in the layout of :attr:`_in_slots`, written
        into the rows the instances send from (slots of ports not given keep old values and
        are not sent); None where nothing is given."""
        if not given:
            return None
        b, x, inp = self.n_scenarios, self._x, self._in
        every = given is self._in_set
        for name, block in self._in_blocks:
            if every or name in given:
                x[block] = inp[name]   # (B, ...) or, without the batch axis, broadcast over B
        for name, _, lo, hi, summed, index, shape in self._in_others:
            if name not in given:
                continue
            a = np.asarray(inp[name], dtype=float)
            if a.ndim < 1 + len(shape):                   # an input without the batch axis
                a = np.broadcast_to(a, (b,) + shape)
            if summed:
                x[:, lo] = row_sum(a if index is None else a[:, index])
            else:
                x[:, lo:hi] = a.reshape(b, -1)
        return x

    def _read(self, i: int, t_h: float) -> np.ndarray:
        y = np.empty(self._n_out)
        self._exchanges[i].read(y, lambda what, status: self._failed(i, t_h, what, status))
        return y

    def _publish(self, rows: list[np.ndarray]) -> None:
        self._publish_flat(np.array(rows, dtype=float).reshape(self.n_scenarios, self._n_out))

    def _publish_flat(self, y: np.ndarray) -> None:
        """Outputs from (B, n_out) FMU values: views of ``y``, which is new every hour."""
        b = self.n_scenarios
        out = {name: y[block] for name, block in self._out_blocks}
        for name, _, lo, hi, at, shape in self._out_others:
            if at >= 0:
                full = np.zeros((b,) + shape)
                full[:, at] = y[:, lo]
                out[name] = full
            else:
                out[name] = y[:, lo:hi].reshape((b,) + shape)
        self._out = out

    def _failed(self, i: int, t_h: float, what: str, status: int) -> None:
        label = {1: "warning", 2: "discard", 3: "error", 4: "fatal", 5: "pending"}.get(status,
                                                                                    str(status))
        raise ComponentError(self.name, t_h, f"FMU {self._plan.path.name} (row {i}): {what} "
                             f"returned {label}{_tail(self._logs[i])}")

    # -- instances --------------------------------------------------------------------------------
    def _instantiate(self, i: int) -> None:
        from fmpy import extract
        plan = self._plan
        if self._unzipped is None:
            self._unzipped = tempfile.mkdtemp(prefix=f"twin-fmu-{self.name}-")
            extract(str(plan.path), self._unzipped)
            self._closer.detach()
            self._closer = weakref.finalize(self, _free, self._instances, self._initialised,
                                            self._unzipped)
        log = _Log()
        kw = dict(guid=plan.md.guid if plan.version == 2 else plan.md.instantiationToken,
                  unzipDirectory=self._unzipped, modelIdentifier=plan.model_identifier,
                  instanceName=f"{self.name}[{i}]")
        try:
            if plan.version == 2:
                from fmpy.fmi2 import FMU2Slave
                inst = FMU2Slave(**kw)
                cb = _fmi2_callbacks(log)
                inst.instantiate(callbacks=cb, loggingOn=True)
            else:
                from fmpy.fmi3 import FMU3Slave
                inst = FMU3Slave(**kw)
                cb = _fmi3_logger(log)
                inst.instantiate(loggingOn=True, logMessage=cb)
        except Exception as exc:
            raise ComponentError(self.name, 0.0, f"FMU {plan.path.name}: cannot instantiate "
                                 f"row {i}: {exc}{_tail(log)}") from None
        self._instances.append(inst)
        self._initialised.append(False)
        self._logs.append(log)
        self._callbacks.append(cb)              # ctypes callbacks live as long as the instance
        self._exchanges.append(_Exchange(inst, plan.version, self._inputs, self._in_slots,
                                         self._outputs, self._out_slots))

    def _initialise(self, i: int) -> None:
        inst, plan = self._instances[i], self._plan
        if self._initialised[i]:
            inst.reset()
        values = dict(plan.parameters)
        for key, value in zip(_SELF_SET, (self._seeds[i], int(self.start_h[i]))):
            if key in plan.variables and key not in values:
                values[key] = value
        for key, value in values.items():
            mv = plan.variables[key]
            _set_typed(inst, plan.version, mv.type, [int(mv.valueReference)], [value])
        if plan.version == 2:
            inst.setupExperiment(startTime=0.0)
            inst.enterInitializationMode()
        else:
            inst.enterInitializationMode(startTime=0.0)
        inst.exitInitializationMode()
        self._initialised[i] = True

    def _call(self, i: int, t_h: float, what: str, fn, *args):
        """An FMI call for row ``i``; a failure names the FMU, the row, the call and its log."""
        log = self._logs[i] if i < len(self._logs) else []
        log.clear()
        try:
            return fn(*args)
        except Exception as exc:
            raise ComponentError(self.name, t_h, f"FMU {self._plan.path.name} (row {i}): {what} "
                                 f"failed: {exc}{_tail(log)}") from None

    def close(self) -> None:
        """Terminate and free every instance and remove the unpacked FMU (twice: nothing)."""
        self._closer()
        self._instances.clear()
        self._initialised.clear()
        self._logs.clear()
        self._callbacks.clear()
        self._exchanges.clear()
        self._unzipped = None

    # -- state ------------------------------------------------------------------------------------
    def _get_state(self) -> dict:
        if not self._plan.can_save_state:
            return {"fmu_state": "unsupported"}
        states = []
        for i, inst in enumerate(self._instances):
            if self._plan.version == 2:
                s = inst.getFMUstate()
                data = inst.serializeFMUstate(s)
                inst.freeFMUstate(s)
            else:
                s = inst.getFMUState()
                data = inst.serializeFMUState(s)
                inst.freeFMUState(s)
            states.append(np.frombuffer(bytes(data), dtype=np.uint8).copy())
        return {"fmu_states": states,
                "out": {k: np.asarray(v).copy() for k, v in self._out.items()}}

    def _set_state(self, state: Mapping) -> None:
        if "fmu_states" not in state:
            raise ComponentError(self.name, 0.0, f"FMU {self._plan.path.name} cannot save and "
                                 "restore its state (canGetAndSetFMUstate / canSerializeFMUstate "
                                 "false), so a run with it cannot resume: run it again without "
                                 "--resume")
        for inst, data in zip(self._instances, state["fmu_states"], strict=True):
            raw = bytes(np.asarray(data, dtype=np.uint8))
            if self._plan.version == 2:
                s = inst.deSerializeFMUstate(raw)
                inst.setFMUstate(s)
                inst.freeFMUstate(s)
            else:
                s = inst.deserializeFMUState(raw)
                inst.setFMUState(s)
                inst.freeFMUState(s)
        self._out = {k: np.asarray(v) for k, v in state["out"].items()}


def _slots(ios: Sequence[_Io]) -> tuple[dict[str, tuple[int, int]], int]:
    """Each port's range in the flat row of FMU values: one value for a sum or an ``at``."""
    slots, n = {}, 0
    for io in ios:
        k = len(io.vrs)
        slots[io.mapped.port.name] = (n, n + k)
        n += k
    return slots, n


def _block(lo: int, hi: int, shape: tuple[int, ...]) -> tuple | None:
    """Where a port of per-scenario ``shape`` sits in (B, n) rows of FMU values, as an index
    that gives its (B, ...) array as a view without a reshape: a port of one value is the
    column ``lo``, a port of one axis the columns ``lo:hi``; None for more axes."""
    if not shape:
        return (slice(None), lo)
    if len(shape) == 1:
        return (slice(None), slice(lo, hi))
    return None


_REAL = {"Real", "Float64"}


class _Exchange:
    """One instance's hour as three C calls where its variables are all Real: set the inputs,
    doStep, get the outputs; value references and buffers made once, called through ctypes
    straight into the FMU's library (fmpy loads and instantiates it; its per-call wrappers
    build new ctypes arrays every call). Other types go through fmpy's typed calls.

    The inputs are sent from the instance's row of the component's input values
    (:meth:`bind`): in an hour that gives every input, the whole row as it is, in the order of
    the mapping, which for an FMU twin exported is the FMU's own order of its inputs (its
    slave then takes them in one copy); in other hours the given ports' values, gathered."""

    def __init__(self, inst, version: int, inputs: Sequence[_Io], in_slots, outputs: Sequence[_Io],
                 out_slots) -> None:
        self.inst, self.version = inst, version
        pre = "fmi2" if version == 2 else "fmi3"
        real = "Real" if version == 2 else "Float64"
        self._set = _c_function(inst.dll, f"{pre}Set{real}", version)
        self._get = _c_function(inst.dll, f"{pre}Get{real}", version)
        self._do = inst.dll[f"{pre}DoStep"]
        if version == 2:
            self._do.argtypes = [c_void_p, c_double, c_double, c_int]
        else:
            self._flags = (c_bool(), c_bool(), c_bool(), c_double())
            self._do.argtypes = [c_void_p, c_double, c_double, c_bool, POINTER(c_bool),
                                 POINTER(c_bool), POINTER(c_bool), POINTER(c_double)]
        self._do.restype = c_int
        self.inputs = {io.mapped.port.name: (io, in_slots[io.mapped.port.name]) for io in inputs}
        self._plans: dict[frozenset, tuple] = {}
        self._row = np.zeros(0)
        self.outputs = list(outputs)
        self._out = self._group([(io, out_slots[io.mapped.port.name]) for io in outputs])

    def bind(self, row: np.ndarray) -> None:
        """Send the inputs from ``row`` (this instance's row of the input values, which stays
        in place from hour to hour)."""
        self._row = row
        self._plans = {}
        (vrs, n, _, _, slots), other = plan = self._group(list(self.inputs.values()))
        if not other and np.array_equal(slots, np.arange(row.size)):
            # every input Real and each in its own slot: the row itself is the C buffer
            self._plans[frozenset(self.inputs)] = ((vrs, n, row,
                                                    row.ctypes.data_as(POINTER(c_double)),
                                                    None), other)
        else:
            self._plans[frozenset(self.inputs)] = plan

    def _group(self, pairs) -> tuple:
        """(the Real variables as one call: vrs, buffer, its pointer, slots), (the others)."""
        vrs, slots, other = [], [], []
        for io, (a, _) in pairs:
            for k, (vr, t) in enumerate(zip(io.vrs, io.types)):
                if t in _REAL:
                    vrs.append(vr)
                    slots.append(a + k)
                else:
                    other.append((vr, t, a + k))
        n = len(vrs)
        buf = np.zeros(max(n, 1))
        return ((c_uint * n)(*vrs), n, buf, buf.ctypes.data_as(POINTER(c_double)),
                np.array(slots, dtype=np.int64)), other

    def step(self, send: bool, given: frozenset, t_s: float, dt_s: float, y: np.ndarray,
             fail) -> None:
        """One hour: the ``given`` inputs from the bound row (``send``: any), doStep over
        ``dt_s`` from ``t_s``, the outputs into ``y``; ``fail(what, status)`` raises."""
        comp = self.inst.component
        if send:
            plan = self._plans.get(given)
            if plan is None:                    # the given ports in the mapping's order
                plan = self._plans[given] = self._group([v for k, v in self.inputs.items()
                                                         if k in given])
            (vrs, n, buf, ptr, slots), other = plan
            x = self._row
            if n:
                if slots is not None:
                    buf[:n] = x[slots]
                status = self._call_set(comp, vrs, n, ptr)
                if status > 1:
                    fail("setting the inputs", status)
            for vr, t, k in other:
                _set_typed(self.inst, self.version, t, [vr], [x[k]])
        if self.version == 2:
            status = self._do(comp, t_s, dt_s, 1)
        else:
            f = self._flags
            status = self._do(comp, t_s, dt_s, True, byref(f[0]), byref(f[1]), byref(f[2]),
                              byref(f[3]))
        if status > 1:
            fail(f"doStep at {t_s:g} s", status)
        self.read(y, fail)

    def _call_set(self, comp, vrs, n, ptr) -> int:
        return self._set(comp, vrs, n, ptr) if self.version == 2 else self._set(comp, vrs, n, ptr, n)

    def read(self, y: np.ndarray, fail) -> None:
        (vrs, n, buf, ptr, slots), other = self._out
        if n:
            status = (self._get(self.inst.component, vrs, n, ptr) if self.version == 2
                      else self._get(self.inst.component, vrs, n, ptr, n))
            if status > 1:
                fail("getting the outputs", status)
            y[slots] = buf[:n]
        for vr, t, k in other:
            y[k] = _get_typed(self.inst, self.version, t, vr)


def _c_function(dll, name: str, version: int):
    fn = dll[name]
    fn.argtypes = ([c_void_p, POINTER(c_uint), c_size_t, POINTER(c_double)] if version == 2 else
                   [c_void_p, POINTER(c_uint), c_size_t, POINTER(c_double), c_size_t])
    fn.restype = c_int
    return fn


# -- FMI calls ------------------------------------------------------------------------------------
def _set_typed(inst, version: int, vtype: str, vrs: list[int], values: list) -> None:
    if vtype in ("Real", "Float64", "Float32"):
        (inst.setReal if version == 2 else inst.setFloat64)(vrs, [float(v) for v in values])
    elif vtype == "Boolean":
        inst.setBoolean(vrs, [bool(v) for v in values])
    elif version == 2:
        inst.setInteger(vrs, [int(v) for v in values])
    else:
        (inst.setInt64 if vtype == "Int64" else inst.setInt32)(vrs, [int(v) for v in values])


def _get_typed(inst, version: int, vtype: str, vr: int) -> float:
    if vtype in ("Real", "Float64", "Float32"):
        return float((inst.getReal if version == 2 else inst.getFloat64)([vr])[0])
    if vtype == "Boolean":
        return float(inst.getBoolean([vr])[0])
    if version == 2:
        return float(inst.getInteger([vr])[0])
    return float((inst.getInt64 if vtype == "Int64" else inst.getInt32)([vr])[0])


def _text(x) -> str:
    return x.decode("utf-8", "replace") if isinstance(x, bytes) else str(x or "")


_LOGS: "weakref.WeakValueDictionary[int, _Log]" = weakref.WeakValueDictionary()
"""Each FMI 2.0 instance's log by the key it gets as its componentEnvironment."""
_KEYS = itertools.count(1)
_DISPATCH = None


class _Log(list):
    """One instance's log messages (a list that a weak dictionary can hold)."""


def _dispatch(env, instance, status, category, message) -> None:
    log = _LOGS.get(int(env or 0))
    if log is not None:
        log.append(_text(message))
    else:                                   # another FMU's, in this process: as fmpy prints them
        print(f"[{_text(instance)}] {_text(category)}: {_text(message)}", file=sys.stderr)


def _fmi2_callbacks(log: "_Log"):
    """The callbacks of one FMI 2.0 instance, its messages into ``log``.

    FMI 2.0's logger is variadic, which ctypes cannot receive; fmpy's proxy (addLoggerProxy)
    formats the message in C and calls one logger it keeps for the whole process, the last
    one given to it. So twin gives it one logger that lives as long as the process,
    :func:`_dispatch`, and tells instances apart by their componentEnvironment: a logger that
    was freed while the proxy still held it would crash the next FMU that logs.
    """
    global _DISPATCH
    from fmpy import calloc, free
    from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                           fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
    if _DISPATCH is None:
        _DISPATCH = fmi2CallbackLoggerTYPE(_dispatch)
    key = next(_KEYS)
    _LOGS[key] = log
    cb = fmi2CallbackFunctions()
    cb.logger = _DISPATCH
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    cb.componentEnvironment = c_void_p(key)
    try:
        from fmpy.logging import addLoggerProxy
        addLoggerProxy(byref(cb))
    except Exception:            # no proxy on this platform: the unformatted message is kept
        pass
    return cb


def _fmi3_logger(log: list[str]):
    def logger(env, status, category, message):
        log.append(_text(message))
    return logger


def _tail(log: Sequence[str]) -> str:
    kept = [m.strip() for m in log if m and m.strip()][-3:]
    return f"; the FMU says: {' | '.join(kept)}" if kept else ""


def _free_one(inst, initialised: bool) -> None:
    if initialised:
        try:
            inst.terminate()
        except Exception:         # an instance in error can refuse; it is freed all the same
            pass
    try:
        inst.freeInstance()
    except Exception:
        pass


def _free(instances: list, initialised: list, folder: str | None) -> None:
    for inst, init in zip(instances, initialised):
        _free_one(inst, init)
    instances.clear()
    initialised.clear()
    if folder:
        shutil.rmtree(folder, ignore_errors=True)

