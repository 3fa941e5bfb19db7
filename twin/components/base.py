"""The component protocol: an FMI 2.0 co-simulation slave, batched over scenarios.

Every part of the twin that advances in time (weather, load, thermal units, the
grid, the controller stage, the metrics) is a :class:`Component`. Its life
follows FMI 2.0 for co-simulation:

=====================  ===========================================
FMI 2.0                twin
=====================  ===========================================
fmi2Instantiate        ``__init__`` (parameters are fixed here)
fmi2SetupExperiment    :meth:`Component.setup` (start hours, seeds)
fmi2SetReal (inputs)   :meth:`Component.set_inputs`
fmi2DoStep             :meth:`Component.do_step`
fmi2GetReal (outputs)  :meth:`Component.outputs`
fmi2Get/SetFMUstate    :meth:`Component.get_state` / ``set_state``
=====================  ===========================================

Batching: every input and output carries a leading scenario axis B (B = 1 for
an ordinary run). Scenario ``b`` draws only from its own generator
``rngs[b]``, so row ``b`` of a batched run equals a run of that scenario alone,
bit for bit. A component that cannot batch (an FMU) sets ``can_batch = False``
and is only accepted where B = 1.

Time: ``t_h`` is hours since the start of the run (the communication point),
``dt_h`` the step. The hour of the year of scenario ``b`` at ``t_h`` is
``(start_h[b] + t_h) % HOURS_PER_YEAR``; scenarios of one batch may start at
different hours (evaluation episodes do).
"""

from __future__ import annotations

import functools

import zlib
from dataclasses import dataclass
from typing import ClassVar, Iterable, Mapping, Sequence

import numpy as np

from twin.errors import TwinError

HOURS_PER_YEAR = 8760
"""A simulated year: 365 days of 24 hours (no leap day)."""
_HOURS_KEPT = 24
"""Hours of year :meth:`Component.hour_of_year` works out at once."""

CAUSALITIES = ("parameter", "input", "output")


class ComponentError(TwinError, RuntimeError):
    """A component failed while stepping; names the component and the simulation time."""

    def __init__(self, component: str, t_h: float, message: str) -> None:
        # args are the constructor's: SimPy re-raises a process's error as type(e)(*e.args)
        super().__init__(component, t_h, message)
        self.component = component
        self.t_h = t_h
        self.message = message

    def __str__(self) -> str:
        return f"component {self.component!r} failed at t = {self.t_h:g} h: {self.message}"


@dataclass(frozen=True)
class Port:
    """One declared variable of a component (an FMI ScalarVariable, vector-valued).

    ``shape`` names the per-scenario axes, e.g. ``("unit",)`` for one value per
    unit: the array is then ``(B, n_unit)``; ``()`` is one value per scenario, ``(B,)``.
    ``summed``: an input that several connections may feed, their values added in the
    plant's order (the grid's injections from two batteries); any other input takes one.
    """

    name: str
    unit: str
    causality: str
    shape: tuple[str, ...] = ()
    description: str = ""
    summed: bool = False

    def __post_init__(self) -> None:
        if self.causality not in CAUSALITIES:
            raise ValueError(f"port {self.name!r}: causality {self.causality!r} is not one of "
                             f"{', '.join(CAUSALITIES)}")


@dataclass(frozen=True)
class Device:
    """What a controller sees of a component and what it may set (its entries in
    :class:`twin.control.Observation` and :class:`twin.control.Action`, ``devices``).

    The build wires each ``observe`` output into the controller stage (last hour's value, a
    delayed connection) and each ``settable`` input (shape (), one value per scenario) from
    it. An entry the controller does not set arrives as NaN: the component then follows
    its own rule.
    """

    observe: tuple[str, ...] = ()
    settable: tuple[str, ...] = ()


class Component:
    """Base class of the native components; see the module docstring for the protocol.

    Subclasses declare ``ports`` (class attribute), implement :meth:`_setup`,
    :meth:`_step`, and keep their outputs in ``self._out`` (a dict of arrays,
    each with the leading scenario axis). A step puts new arrays into
    ``self._out`` and never writes into the arrays it published before: the
    scheduler hands last hour's outputs to feedback connections without copying. State is everything that
    :meth:`do_step` changes, returned by :meth:`get_state` as a dict of numpy
    arrays, numbers and generator states (JSON- and npz-friendly).
    """

    ports: ClassVar[tuple[Port, ...]] = ()
    can_batch: ClassVar[bool] = True
    device: ClassVar[Device | None] = None
    """What a controller sees of it and may set; None: nothing (see :class:`Device`)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.n_scenarios = 0
        self.start_h = np.zeros(0, dtype=np.int64)
        self.rngs: list[np.random.Generator] = []
        self._in: dict[str, np.ndarray] = {}
        self._out: dict[str, np.ndarray] = {}
        self.messages: list[str] = []
        """What the last step has to tell the user (e.g. an hour that could not be served);
        the scheduler moves them into its event log after each step."""

    # -- protocol -------------------------------------------------------------------------
    def setup(self, start_h: Sequence[int], seeds: Sequence[int]) -> None:
        """Enter the experiment: scenario ``b`` starts at hour of year ``start_h[b]`` with seed ``seeds[b]``.

        Outputs are valid after setup (the initial values, t = 0).
        """
        start = np.asarray(start_h, dtype=np.int64).reshape(-1)
        if len(seeds) != start.size:
            raise ValueError(f"component {self.name!r}: {len(seeds)} seeds for "
                             f"{start.size} scenarios")
        if start.size > 1 and not self.can_batch:
            raise ValueError(f"component {self.name!r} cannot batch scenarios (B = "
                             f"{start.size}); run it with B = 1")
        self.n_scenarios = start.size
        self.start_h = start % HOURS_PER_YEAR
        self.rngs = [component_rng(int(s), self.name) for s in seeds]
        self._in = {}
        self.messages = []
        self._setup()

    def set_inputs(self, values: Mapping[str, np.ndarray]) -> None:
        """Set input ports for the next step (unknown names are refused)."""
        known = self.input_names
        for key, value in values.items():
            if key not in known:
                raise KeyError(f"component {self.name!r} has no input {key!r}; inputs: "
                               f"{', '.join(sorted(known)) or '(none)'}")
            self._in[key] = value

    def take_inputs(self, values: Mapping[str, np.ndarray]) -> None:
        """:meth:`set_inputs` for a caller that has checked the names once before (the
        scheduler, when it was built): the same, without looking each name up every hour."""
        self._in.update(values)

    def unset_inputs(self, names: Iterable[str]) -> None:
        """Forget the inputs ``names`` set before: the component follows its own default for
        them again, as if they had never been set (an exported FMU's input no longer given)."""
        for key in names:
            self._in.pop(key, None)

    def do_step(self, t_h: float, dt_h: float) -> None:
        """Advance from ``t_h`` to ``t_h + dt_h``; outputs then describe that step."""
        try:
            self._step(t_h, dt_h)
        except ComponentError:
            raise
        except Exception as exc:  # a failing step names who and when
            raise ComponentError(self.name, t_h, f"{type(exc).__name__}: {exc}") from exc

    def outputs(self) -> dict[str, np.ndarray]:
        """The output ports after the last step (arrays are not copied: read, don't write)."""
        return self._out

    def get_state(self) -> dict:
        """Everything needed to continue later exactly (FMI fmi2GetFMUstate)."""
        return {"rngs": [r.bit_generator.state for r in self.rngs], **self._get_state()}

    def set_state(self, state: Mapping) -> None:
        """Restore a state from :meth:`get_state` (after :meth:`setup` with the same scenarios)."""
        for rng, s in zip(self.rngs, state["rngs"], strict=True):
            rng.bit_generator.state = s
        self._set_state({k: v for k, v in state.items() if k != "rngs"})

    def device_hour(self, seen: Mapping, inp: Mapping, dt_h: float = 1.0
                    ) -> dict[str, np.ndarray]:
        """A device's outputs of one hour from what it showed the controller (``seen``, its
        entry of :attr:`twin.control.Observation.devices`) and the hour's inputs ``inp``,
        changing nothing: what :class:`twin.hour.HourModel` runs the device's hour with, the
        function its step runs. A device without one is refused by the hour model by name."""
        raise NotImplementedError(f"component {self.name!r} has no hour for the hour model")

    def close(self) -> None:
        """Free what the component holds outside Python (FMI fmi2FreeInstance: an FMU's
        instances); nothing for a native component. The run calls it once it is done with the
        component, also after an error; calling it twice does nothing."""

    @classmethod
    def specialise(cls, name: str, params: Mapping, base_dir) -> type["Component"]:
        """The class the wiring checks and builds component ``name`` with, given the scenario's
        ``params`` and the scenario's folder ``base_dir``: ``cls`` itself for a component whose
        ports are fixed; an FMU's declares the ports of its mapping
        (:meth:`twin.fmu.component.FmuComponent.specialise`). A ValueError is a problem of
        the params, ``key: what is wrong``."""
        return cls

    def summary(self) -> dict:
        """What the run's summary reports of this component (a battery's energy totals);
        {} (nothing) by default."""
        return {}

    # -- helpers --------------------------------------------------------------------------
    @functools.cached_property
    def input_names(self) -> frozenset[str]:
        """The input ports' names (a component's ports are fixed once it is built)."""
        return frozenset(p.name for p in self.ports if p.causality == "input")

    @functools.cached_property
    def output_names(self) -> frozenset[str]:
        """The output ports' names."""
        return frozenset(p.name for p in self.ports if p.causality == "output")

    def hour_of_year(self, t_h: float) -> np.ndarray:
        """Hour of the year (0..8759) of each scenario at run time ``t_h``, shape (B,), read
        only: ``(start_h + t) % 8760``, worked out for a day of hours at a time (two numpy
        calls a day, not two an hour) and handed out as a row of that day's table."""
        t = int(t_h)
        kept = getattr(self, "_hours_kept", None)
        if kept is not None and kept[0] is self.start_h and 0 <= t - kept[1] < _HOURS_KEPT:
            return kept[2][t - kept[1]]
        rows = (self.start_h + np.arange(t, t + _HOURS_KEPT)[:, None]) % HOURS_PER_YEAR
        rows.setflags(write=False)
        self._hours_kept = (self.start_h, t, rows)
        return rows[0]

    # -- to implement ---------------------------------------------------------------------
    def _setup(self) -> None:
        raise NotImplementedError

    def _step(self, t_h: float, dt_h: float) -> None:
        raise NotImplementedError

    def _get_state(self) -> dict:
        return {}

    def _set_state(self, state: Mapping) -> None:
        pass


def device_of(cls: type[Component]) -> Device:
    """``cls.device`` of a plant's device class; a component that is none is a wiring bug."""
    if cls.device is None:
        raise ValueError(f"component class {cls.__name__} is not a device (its device is None)")
    return cls.device


def component_rng(seed: int, name: str) -> np.random.Generator:
    """The generator of component ``name`` in the scenario with ``seed``.

    Streams are keyed by the component's name (not its position), so adding a
    component to a scenario leaves the others' draws unchanged.
    """
    key = zlib.crc32(name.encode("utf-8"))
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), key])))
