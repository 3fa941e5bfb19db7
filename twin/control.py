"""The controller protocol, the controller registry and the controller stage of the scheduler.

A controller is what a scenario swaps: each hour it reads an
:class:`Observation` and returns an :class:`Action`, every generator's
``[p, v]`` (paper Eq. action) and, for thermal units, a commitment request.
It is built with the network it controls and its own parameters, reset with
one seed per scenario, and acts on all B scenarios at once::

    class MyController(Controller):
        def act(self, obs: Observation) -> Action:
            return Action(p_mw=obs.p_hi_mw, vm_pu=np.ones_like(obs.p_hi_mw))

Controllers are named by a short alias (``nominal``, and those that
``twin.controllers`` registers) or by ``"module:Class"``; :func:`resolve_controller`
is the one place names are resolved.

:class:`ControllerStage` is the component that wraps a controller for the
scheduler: it assembles the observation from its inputs, asks the controller,
and holds the returned action inside the hour's bounds (counting what it had
to clip: a well-behaved controller never needs it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np

import numba

from twin.arrays import columns, shaped
from twin.components.base import Component, Port, device_of
from twin.errors import TwinError
from twin.grid import Network
from twin.hour import HourModel
from twin.plant import join_start
from twin.registry import resolve


@dataclass(frozen=True, eq=False)
class Observation:
    """What a controller sees at the start of an hour; every array has a leading scenario axis B.

    Bounds: ``p_lo_mw`` / ``p_hi_mw`` are this hour's reachable active output of
    each unit: for a renewable unit [0, available power], for a committed
    thermal unit its ramp window inside [p_min, p_max], for an off thermal
    unit [0, 0]. Voltages and flows are those of the previous hour.
    """

    t_h: float
    hour_of_year: np.ndarray
    """(B,) hour of the year, 0 = 1 January 00:00."""
    p_load_mw: np.ndarray
    q_load_mvar: np.ndarray
    p_avail_mw: np.ndarray
    """(B, n_gen) available active power: renewables' weather, thermal units' p_max when up."""
    p_lo_mw: np.ndarray
    p_hi_mw: np.ndarray
    p_quantiles_mw: np.ndarray
    """(B, n_gen, Q) forecast distribution of available power (thermal: p_max)."""
    thermal_on: np.ndarray
    thermal_p_mw: np.ndarray
    """(B, n_thermal) last hour's output."""
    can_shut_down: np.ndarray
    can_start_up: np.ndarray
    vm_pu: np.ndarray
    va_rad: np.ndarray
    branch_p_mw: np.ndarray
    branch_q_mvar: np.ndarray
    gen_available: np.ndarray
    """(B, n_gen) False for a failed unit."""
    v_start_pu: np.ndarray
    """(B, n_bus) complex voltages this hour's power flow starts from: last hour's solution,
    or a flat start after an hour that did not converge (:func:`twin.plant.next_start`)."""
    gen_q_mvar: np.ndarray | None = None
    """(B, n_gen) last hour's reactive output of every unit (None where the stage is not wired
    to the grid's output)."""
    devices: Mapping[str, Mapping[str, np.ndarray]] = field(
        default_factory=lambda: MappingProxyType({}))
    """What each device of the plant shows (:class:`twin.components.base.Device`), by device
    and port: last hour's values (a battery's ``soc``, its reachable ``p_lo_mw``..``p_hi_mw``)."""
    device_inputs: Mapping[str, Mapping[str, np.ndarray]] = field(
        default_factory=lambda: MappingProxyType({}))
    """By device and input port, what a device reads of last hour from the rest of the plant
    (its delayed inputs: a battery's ``p_loss_mw``), the values its step gets this hour: what
    the hour model runs the device's own rule with."""


@dataclass(frozen=True, eq=False)
class Action:
    """Every unit's active power and voltage setpoint (B, n_gen); ``commit``: thermal on/off (B, n_thermal)."""

    p_mw: np.ndarray
    vm_pu: np.ndarray
    commit: np.ndarray | None = None
    """None: every thermal unit stays as it is."""
    devices: Mapping[str, Mapping[str, np.ndarray]] | None = None
    """Setpoints of devices by device and port, (B,) each; a device or port left out (or NaN)
    follows the device's own rule."""


class Controller:
    """Base class of controllers (see the module docstring). ``params`` are the scenario's."""

    alias: ClassVar[str] = ""
    can_batch: ClassVar[bool] = True

    def __init__(self, net: Network, **params: Any) -> None:
        if params:
            raise TypeError(f"controller {self.alias or type(self).__name__!r} takes no "
                            f"parameter {', '.join(sorted(params))}")
        self.net = net
        gens = net.gens
        self.kind = np.array(gens.kind)
        self.thermal = np.flatnonzero(self.kind == "thermal")
        self.messages: list[str] = []
        """What the last :meth:`act` has to tell the user; they go to the run's event log."""
        self._model: HourModel | None = None

    @property
    def model(self):
        """The :class:`twin.hour.HourModel` of the scenario (bound by the build; Table defaults otherwise)."""
        if self._model is None:
            self._model = HourModel(self.net)
        return self._model

    def bind(self, model) -> None:
        """Give the controller the scenario's hour model (reward weights, costs, power-flow options)."""
        if model.net is not self.net:
            raise ValueError("the hour model belongs to another network")
        self._model = model

    def reset(self, *, seeds: Sequence[int]) -> None:
        """Start of a run: one seed per scenario (a stochastic controller draws from them only)."""
        self.rngs = [np.random.default_rng(int(s)) for s in seeds]

    def act(self, obs: Observation) -> Action:
        raise NotImplementedError

    def prepare_kernels(self) -> None:
        """Load (or, once per machine, compile) the numba kernels :meth:`act` calls, on
        arguments of the hours' types; the build calls it (:func:`twin.kernels.prepare`), so
        no hour's time holds a compile. Nothing by default."""

    def kernel_tasks(self) -> list:
        """:meth:`prepare_kernels` as separate calls, each readying its own kernels, that
        :func:`twin.kernels.prepare` may share between two processes on a machine's first
        run; by default the one call."""
        return [self.prepare_kernels]

    def get_state(self) -> dict:
        return {"rngs": [r.bit_generator.state for r in getattr(self, "rngs", [])]}

    def set_state(self, state: Mapping) -> None:
        for r, s in zip(self.rngs, state["rngs"], strict=True):
            r.bit_generator.state = s


def nominal_hour(net: Network) -> Observation:
    """One scenario's hour at the network's nominal point: its loads, every unit up and on at
    its set point with its whole range reachable, flat voltages. What a controller's
    :meth:`Controller.prepare_kernels` can hand its hour's code to ready its kernels."""
    gens = net.gens
    kind = np.array(gens.kind)
    th = np.flatnonzero(kind == "thermal")
    g, n_th = net.n_gen, th.size
    p_max = np.array(gens.p_max_mw, float)[None]
    lo = np.zeros((1, g))
    lo[:, th] = np.asarray(gens.p_min_mw, float)[th]
    ones_th = np.ones((1, n_th), bool)
    return Observation(
        t_h=0.0, hour_of_year=np.zeros(1, np.int64), p_load_mw=np.array(net.p_load_mw, float)[None],
        q_load_mvar=np.array(net.q_load_mvar, float)[None], p_avail_mw=p_max, p_lo_mw=lo,
        p_hi_mw=p_max.copy(), p_quantiles_mw=p_max[..., None].copy(), thermal_on=ones_th,
        thermal_p_mw=np.array(gens.p_set_mw, float)[th][None], can_shut_down=ones_th.copy(),
        can_start_up=ones_th.copy(), vm_pu=np.ones((1, net.n_bus)),
        va_rad=np.zeros((1, net.n_bus)), branch_p_mw=np.zeros((1, net.f_bus.size)),
        branch_q_mvar=np.zeros((1, net.f_bus.size)), gen_available=np.ones((1, g), bool),
        v_start_pu=np.ones((1, net.n_bus), complex), gen_q_mvar=np.zeros((1, g)))



# -- registry ------------------------------------------------------------------------------
BUILTIN = {
    "nominal": "twin.nominal:NominalController",
    "ip": "twin.controllers.ip:InteriorPointController",
    "lqp": "twin.controllers.lqp:LinDistFlowController",
    "qsens": "twin.controllers.qsens:ReactiveSensitivityController",
    "hho": "twin.controllers.swarm:HarrisHawksController",
    "gwo": "twin.controllers.swarm:GreyWolfController",
    "ddpg": "twin.controllers.ddpg.agent:DDPGController",
}
"""Short aliases; ``ddpg`` acts with the policy shipped for the network, or ``params:
{checkpoint: PATH}`` (a policy ``twin.train`` wrote)."""
OPTIONAL = {"ddpg": ({"torch", "safetensors"},
                     "pip install torch==2.13.0, then the learn extra: pip install "
                     "'twin[learn]' (from a checkout: pip install -e '.[learn]'); torch's CPU "
                     "build first")}
"""Aliases that need optional packages: the packages and how to install them."""


class ControllerUnavailable(TwinError, ValueError):
    """A controller whose solver is not installed; the message says how to install it."""


class ControllerNameError(TwinError, ValueError):
    """An unknown controller name; the message lists the known ones and the nearest match."""


def known_controllers() -> list[str]:
    return sorted(BUILTIN)


def resolve_controller(name: str) -> type[Controller]:
    """The controller class for an alias or ``"module:Class"`` (:func:`twin.registry.resolve`)."""
    return resolve(name, BUILTIN, what="controller", base=Controller, optional=OPTIONAL,
                   error=ControllerNameError, unavailable=ControllerUnavailable)


# -- the stage -----------------------------------------------------------------------------
_G, _T = ("gen",), ("thermal",)


class ControllerStage(Component):
    """The controller inside the scheduler: observation in, bounded setpoints out."""

    ports: ClassVar[tuple[Port, ...]] = (
        Port("p_load_mw", "MW", "input", ("bus",)), Port("q_load_mvar", "MVAr", "input", ("bus",)),
        Port("wind_p_avail_mw", "MW", "input", ("wind",)),
        Port("solar_p_avail_mw", "MW", "input", ("pv",)),
        Port("wind_p_quantiles_mw", "MW", "input", ("wind", "quantile")),
        Port("solar_p_quantiles_mw", "MW", "input", ("pv", "quantile")),
        Port("thermal_p_mw", "MW", "input", _T, "last hour"),
        Port("thermal_on", "1", "input", _T), Port("thermal_p_lo_mw", "MW", "input", _T),
        Port("thermal_p_hi_mw", "MW", "input", _T), Port("can_shut_down", "1", "input", _T),
        Port("can_start_up", "1", "input", _T),
        Port("gen_available", "1", "input", _G, "False: failed unit"),
        Port("vm_pu", "p.u.", "input", ("bus",), "last hour"),
        Port("va_rad", "rad", "input", ("bus",), "last hour"),
        Port("branch_p_mw", "MW", "input", ("branch",), "last hour"),
        Port("branch_q_mvar", "MVAr", "input", ("branch",), "last hour"),
        Port("gen_q_mvar", "MVAr", "input", _G, "last hour's reactive output"),
        Port("v_start_re_pu", "p.u.", "input", ("bus",), "where this hour's power flow starts"),
        Port("v_start_im_pu", "p.u.", "input", ("bus",)),
        Port("gen_p_mw", "MW", "output", _G, "active setpoints, inside the hour's bounds"),
        Port("gen_vm_pu", "p.u.", "output", _G), Port("p_avail_mw", "MW", "output", _G),
        Port("p_request_mw", "MW", "output", _T, "thermal setpoints"),
        Port("commit_request", "1", "output", _T),
        Port("n_clipped", "1", "output", (), "action entries the stage held inside bounds"),
    )

    def __init__(self, name: str, net: Network, controller: Controller,
                 devices: Mapping[str, type[Component]] = MappingProxyType({}),
                 device_inputs: Mapping[str, Sequence[Port]] = MappingProxyType({})) -> None:
        super().__init__(name)
        # the instance narrows the class's can_batch and ports (Component declares them ClassVar)
        if not controller.can_batch:
            self.can_batch = False  # type: ignore[misc]
        self.net = net
        self.controller = controller
        self.devices = {n: device_of(cls) for n, cls in devices.items()}
        self.device_inputs = {n: tuple(p.name for p in ports)
                              for n, ports in device_inputs.items()}
        self.ports = (type(self).ports                                  # type: ignore[misc]
                      + self.device_ports(devices, device_inputs))
        kind = np.array(net.gens.kind)
        self.idx = {k: np.flatnonzero(kind == k) for k in ("thermal", "wind", "pv")}
        self._cols = {k: columns(v) for k, v in self.idx.items()}
        self._p_max_th = np.ascontiguousarray(net.gens.p_max_mw[self.idx["thermal"]], float)
        self._vm_min = np.array(net.gens.vm_min_pu, float, order="C")
        self._vm_max = np.array(net.gens.vm_max_pu, float, order="C")
        self._index = tuple(np.ascontiguousarray(self.idx[k], np.int64)
                            for k in ("thermal", "wind", "pv"))
        self.last_observation: Observation | None = None

    def prepare_kernels(self) -> None:
        """Load (or, once per machine, compile) the stage's kernels and its controller's, on
        arguments of the hours' types (:func:`twin.kernels.prepare`, at build)."""
        for task in self.kernel_tasks():
            task()

    def kernel_tasks(self) -> list:
        """The stage's kernels, then its controller's tasks (:meth:`Controller.kernel_tasks`)."""
        return [self._stage_kernels, *self.controller.kernel_tasks()]

    def _stage_kernels(self) -> None:
        g, n_t = self.net.n_gen, self.idx["thermal"].size
        one = np.zeros((1, g))
        n_w, n_s = self.idx["wind"].size, self.idx["pv"].size
        _observed_bounds(np.ones((1, g), bool), self._p_max_th, self._index,
                         np.zeros((1, n_t)), np.zeros((1, n_t)), np.zeros((1, n_w)),
                         np.zeros((1, n_w, 1)), np.zeros((1, n_s)), np.zeros((1, n_s, 1)))
        _held(one, one, one, one, self._vm_min, self._vm_max, np.ones((1, n_t), bool),
              self._index[0], self._p_max_th)

    @staticmethod
    def device_ports(devices: Mapping[str, type[Component]],
                     device_inputs: Mapping[str, Sequence[Port]] = MappingProxyType({})
                     ) -> tuple[Port, ...]:
        """The stage's ports of the plant's devices: ``<device>.<port>`` for each observed
        output (an input here) and each settable input (an output here), with its unit, and
        for each of ``device_inputs`` (a device's input ports that read last hour's value of
        another component: inputs here too, fed the same, :attr:`Observation.device_inputs`)."""
        out = []
        for name, cls in devices.items():
            dev = device_of(cls)
            for port in cls.ports:
                if port.causality == "output" and port.name in dev.observe:
                    out.append(Port(f"{name}.{port.name}", port.unit, "input", port.shape,
                                    f"{name}'s {port.name}, last hour"))
                if port.causality == "input" and port.name in dev.settable:
                    out.append(Port(f"{name}.{port.name}", port.unit, "output", port.shape,
                                    f"setpoint of {name}'s {port.name} (NaN: its own rule)"))
        out += [Port(f"{name}.{port.name}", port.unit, "input", port.shape,
                     f"what {name}'s {port.name} reads, last hour")
                for name, ports in device_inputs.items() for port in ports]
        return tuple(out)

    def _setup(self) -> None:
        seeds = [int(r.integers(2 ** 63)) for r in self.rngs]
        self.controller.reset(seeds=seeds)
        b, g, t = self.n_scenarios, self.net.n_gen, self.idx["thermal"].size
        self._out = {"gen_p_mw": np.zeros((b, g)), "gen_vm_pu": np.ones((b, g)),
                     "p_avail_mw": np.zeros((b, g)), "p_request_mw": np.zeros((b, t)),
                     "commit_request": np.ones((b, t), dtype=bool),
                     "n_clipped": np.zeros(b, dtype=np.int64),
                     **{f"{n}.{p}": np.full(b, np.nan) for n, d in self.devices.items()
                        for p in d.settable}}

    def observe(self, t_h: float) -> Observation:
        """The observation of the hour starting at ``t_h`` from the current inputs."""
        inp, idx = self._in, self.idx
        b, g = self.n_scenarios, self.net.n_gen
        avail_gen = shaped(inp["gen_available"], (b, g), bool)
        q_w, q_s = inp["wind_p_quantiles_mw"], inp["solar_p_quantiles_mw"]
        n_q = (q_w if idx["wind"].size else q_s).shape[-1]
        n_t, n_w, n_s = (idx[k].size for k in ("thermal", "wind", "pv"))
        given = (("thermal_p_lo_mw", (b, n_t)), ("thermal_p_hi_mw", (b, n_t)),
                 ("wind_p_avail_mw", (b, n_w)), ("wind_p_quantiles_mw", (b, n_w, n_q)),
                 ("solar_p_avail_mw", (b, n_s)), ("solar_p_quantiles_mw", (b, n_s, n_q)))
        # a kind without units: its inputs are not read
        arrays = [_contiguous(shaped(inp[key], shape), float) if shape[1] else np.zeros(shape)
                  for key, shape in given]
        p_avail, lo, hi, quant = _observed_bounds(_contiguous(avail_gen, bool), self._p_max_th,
                                                  self._index, *arrays)
        devices = self.devices
        return Observation(
            t_h=t_h, hour_of_year=self.hour_of_year(t_h), p_load_mw=inp["p_load_mw"],
            q_load_mvar=inp["q_load_mvar"], p_avail_mw=p_avail, p_lo_mw=lo, p_hi_mw=hi,
            p_quantiles_mw=quant, thermal_on=inp["thermal_on"],
            thermal_p_mw=inp["thermal_p_mw"], can_shut_down=inp["can_shut_down"],
            can_start_up=inp["can_start_up"], vm_pu=inp["vm_pu"], va_rad=inp["va_rad"],
            branch_p_mw=inp["branch_p_mw"], branch_q_mvar=inp["branch_q_mvar"],
            gen_available=avail_gen,
            v_start_pu=join_start(inp["v_start_re_pu"], inp["v_start_im_pu"]),
            gen_q_mvar=inp.get("gen_q_mvar"),
            devices=_NO_DEVICES if not devices else MappingProxyType({
                n: MappingProxyType({p: inp[f"{n}.{p}"] for p in d.observe if f"{n}.{p}" in inp})
                for n, d in devices.items()}),
            device_inputs=_NO_DEVICES if not self.device_inputs else MappingProxyType({
                n: MappingProxyType({p: inp[f"{n}.{p}"] for p in ports if f"{n}.{p}" in inp})
                for n, ports in self.device_inputs.items()}))

    def _step(self, t_h: float, dt_h: float) -> None:
        obs = self.observe(t_h)
        self.last_observation = obs
        act = self.controller.act(obs)
        if self.controller.messages:
            self.messages.extend(self.controller.messages)
            self.controller.messages = []
        b, g = obs.p_avail_mw.shape
        p = _contiguous(act.p_mw, float)
        v = _contiguous(act.vm_pu, float)
        if p.shape != (b, g) or v.shape != (b, g):
            raise ValueError(f"controller {type(self.controller).__name__} returned p {p.shape}"
                             f" and v {v.shape}; expected ({b}, {g}) each")
        commit = np.array(shaped(obs.thermal_on if act.commit is None else act.commit,
                                 (b, self.idx["thermal"].size), bool))
        # bound_setpoints' numbers, with what the stage makes of them, in one pass
        p_c, v_c, clipped, finite, request = _held(p, v, obs.p_lo_mw, obs.p_hi_mw,
                                                   self._vm_min, self._vm_max, commit,
                                                   self._index[0], self._p_max_th)
        if not finite:
            raise ValueError(f"controller {type(self.controller).__name__} returned a "
                             "non-finite setpoint")
        self._out = {"gen_p_mw": p_c, "gen_vm_pu": v_c, "p_avail_mw": obs.p_avail_mw,
                     "p_request_mw": request, "commit_request": commit, "n_clipped": clipped}
        if self.devices or act.devices:
            self._out.update(self._device_setpoints(act, b))

    def _device_setpoints(self, act: Action, b: int) -> dict[str, np.ndarray]:
        """The action's device entries as the stage's outputs: (B,) each, NaN where not set."""
        given = act.devices or {}
        unknown = sorted(set(given) - set(self.devices))
        if unknown:
            raise ValueError(f"controller {type(self.controller).__name__} set the devices "
                             f"{', '.join(unknown)}, which the plant does not have (devices: "
                             f"{', '.join(self.devices) or 'none'})")
        out = {}
        for name, dev in self.devices.items():
            for port in dev.settable:
                value = given.get(name, {}).get(port)
                out[f"{name}.{port}"] = (np.full(b, np.nan) if value is None else
                                         np.broadcast_to(np.asarray(value, float), (b,)).copy())
        return out

    def _get_state(self) -> dict:
        return {"controller": self.controller.get_state()}

    def _set_state(self, state: Mapping) -> None:
        self.controller.set_state(state["controller"])


_NO_DEVICES: Mapping[str, Mapping[str, np.ndarray]] = MappingProxyType({})


def _contiguous(x, dtype) -> np.ndarray:
    """``x`` as a C-contiguous array of ``dtype`` (itself where it is one): what the stage's
    compiled helpers take, one signature for every controller."""
    return np.ascontiguousarray(x, dtype=dtype)


@numba.njit(cache=True)
def _observed_bounds(avail_gen, p_max_th, index, th_lo, th_hi, w_avail, q_w, s_avail,
                     q_s):  # pragma: no cover (compiled)
    """Every unit's available power, bounds and quantile points (B, n_gen[, Q]) from its
    kind's inputs, the columns ``index`` (thermal, wind, PV): a thermal unit shows p_max
    when available (else 0) in every quantile and its ramp window; a renewable unit its
    weather's available power as upper bound, 0 as lower. Copies and selections only."""
    th, wind, pv = index
    b, g = avail_gen.shape
    n_q = q_w.shape[2]
    p_avail = np.zeros((b, g))
    lo = np.zeros((b, g))
    hi = np.zeros((b, g))
    quant = np.zeros((b, g, n_q))
    for i in range(b):
        for k in range(th.size):
            j = th[k]
            a = p_max_th[k] if avail_gen[i, j] else 0.0
            p_avail[i, j] = a
            lo[i, j] = th_lo[i, k]
            hi[i, j] = th_hi[i, k]
            quant[i, j, :] = a
        # element by element: a slice assigned from an array brings in numba's shape-error
        # message (string formatting), seconds of compile on a machine's first run
        for k in range(wind.size):
            j = wind[k]
            p_avail[i, j] = hi[i, j] = w_avail[i, k]
            for m in range(n_q):
                quant[i, j, m] = q_w[i, k, m]
        for k in range(pv.size):
            j = pv[k]
            p_avail[i, j] = hi[i, j] = s_avail[i, k]
            for m in range(n_q):
                quant[i, j, m] = q_s[i, k, m]
    return p_avail, lo, hi, quant


@numba.njit(cache=True)
def _held(p, v, p_lo, p_hi, vm_min, vm_max, commit, th, p_max_th):  # pragma: no cover
    """What the stage makes of the controller's setpoints ``p``, ``v`` (B, n_gen): their
    values held inside the hour's bounds ``p_lo`` .. ``p_hi`` and the units' voltage limits
    (:func:`twin.plant.bound_setpoints`' numbers: np.maximum's, then np.minimum's choice, a
    NaN kept, the bound taken at a tie), each row's count of entries held (beyond 1e-9,
    relative for p), whether every setpoint is finite, and the thermal requests (B, N_T),
    :func:`twin.plant.thermal_request`'s numbers (np.clip's rule: a NaN stays, a bound wins
    a tie)."""
    tol = 1e-9
    b, g = p.shape
    p_c = np.empty((b, g))
    v_c = np.empty((b, g))
    clipped = np.zeros(b, np.int64)
    request = np.empty((b, th.size))
    finite = True
    for i in range(b):
        n = 0
        for j in range(g):
            x, y = p[i, j], v[i, j]
            lo, hi = p_lo[i, j], p_hi[i, j]
            a = x if x > lo or x != x else lo
            p_c[i, j] = a if a < hi or a != a else hi
            lo, hi = vm_min[j], vm_max[j]
            a = y if y > lo or y != y else lo
            v_c[i, j] = a if a < hi or a != a else hi
            finite = finite and np.isfinite(x) and np.isfinite(y)
            n += abs(p_c[i, j] - x) > tol * (1.0 + abs(x))
            n += abs(v_c[i, j] - y) > tol
        clipped[i] = n
        for k in range(th.size):
            x = p[i, th[k]] if commit[i, k] else 0.0
            if x == x:
                x = x if x > 0.0 else 0.0
                x = x if x < p_max_th[k] else p_max_th[k]
            request[i, k] = x
    return p_c, v_c, clipped, finite, request
