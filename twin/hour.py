"""One hour of the twin for candidate setpoints: what the optimizing controllers search with.

:class:`HourModel` answers "what would this hour score if the units were given
these setpoints?" for a whole population of candidates at once. It calls the
functions the components step with (:mod:`twin.plant`), in the same order and
with the same options:

1. the controller stage's bounds and thermal request
   (:func:`twin.plant.bound_setpoints`, :func:`twin.plant.thermal_request`);
2. the thermal unit rules (:func:`twin.components.thermal.thermal_response`),
   from the window and flags the units published last hour;
3. the plant's devices (a battery): each runs its hour with the function its step runs
   (:meth:`~twin.components.base.Component.device_hour`), from the state it showed the
   controller, with the candidate's device setpoints (NaN or none: its own rule) and the
   inputs its step gets, as the plant wires them (:meth:`HourModel.add_plant`);
4. the units' dispatch and the batched AC power flow with the scenario's
   ``power_flow`` options (:func:`twin.plant.dispatch`, :func:`twin.plant.solve_hour`),
   from the voltages the grid published as this hour's start (the observation's
   ``v_start_pu``, the rule of :func:`twin.plant.next_start`), the devices' injections
   taken as the grid takes its ``bus_p_inj_mw`` / ``bus_q_inj_mvar``: a negative load;
5. the metrics component's grading (:meth:`twin.components.reward.HourlyMetrics.grade`)
   of the grid's outputs it reads: the reward of Eq. (reward_func) with its -10
   penalties and the hour's term of Eq. (optimization_obj).

So a candidate scores exactly what the run then records for it, bit for bit,
converged or not (``tests/test_plant.py``), and no controller carries a second
copy of the physics or of the reward. The model also carries the objective's
weights and cost coefficients, for the controllers that build their own
optimization problem (``ip``, ``lqp``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from twin import metrics
from twin.arrays import columns
from twin.components.reward import HourlyMetrics
from twin.components.thermal import thermal_response
from twin.grid import Network
from twin.plant import (GRADED_GRID_PORTS, POWER_FLOW_DEFAULTS, bound_setpoints, dispatch,
                        grid_outputs, solve_hour, thermal_request)

if TYPE_CHECKING:
    # annotations only: the controller protocol builds on this model (twin.control imports it)
    from twin.control import Observation
    from twin.schema import Scenario

__all__ = ["HourModel", "HOUR_INPUTS"]

HOUR_INPUTS = {("controller", "gen_p_mw"): "p", ("controller", "gen_vm_pu"): "v",
               ("controller", "p_avail_mw"): "p_avail", ("thermal", "p_mw"): "p_th",
               ("thermal", "on"): "on_th"}
"""The same-hour outputs a device may read that the model derives for each candidate: the
stage's bounded setpoints, the thermal units' output and commitment."""
INJECTIONS = {"bus_p_inj_mw": "p_load_mw", "bus_q_inj_mvar": "q_load_mvar"}
"""The grid's injection inputs and the load each counts against (as a negative load)."""


ALL_ROWS = slice(None)
"""The ``scenario`` of :meth:`HourModel.thermal_output` for requests one per observation row,
in order."""


def _as_bool(x, shape: tuple[int, ...]) -> np.ndarray:
    """``x`` as a bool array of ``shape``: itself where it is one already, else broadcast."""
    if isinstance(x, np.ndarray) and x.dtype == bool and x.shape == shape:
        return x
    return np.broadcast_to(np.asarray(x, bool), shape)


class HourModel:
    """The hour's physics and reward of ``net`` for candidate setpoints (defaults: Table parameters).

    Attributes the optimizing controllers read: ``w_vol``, ``w_rer``, ``w_gen``,
    ``penalty`` (reward and objective weights), ``c_reserve``, ``c_penalty``
    (renewable mismatch costs), ``cost_a``/``cost_b``/``cost_c`` (thermal
    fuel cost per thermal unit), ``index`` (generator positions by kind),
    ``load_bus`` (the N_L load buses), ``pf_options`` (the power flow's).
    """

    def __init__(self, net: Network, *, w_vol: float = 1.0, w_rer: float = 1.0,
                 w_gen: float = 0.01, penalty: float = -10.0, c_reserve: float = 1.5,
                 c_penalty: float = 3.0, cost_a: float = 0.0175, cost_b: float = 1.75,
                 cost_c: float = 0.0, pf_options: dict | None = None) -> None:
        self.net = net
        self.metrics = HourlyMetrics("metrics", net, w_vol=w_vol, w_rer=w_rer, w_gen=w_gen,
                                     penalty=penalty, c_reserve=c_reserve, c_penalty=c_penalty)
        self.w_vol, self.w_rer, self.w_gen, self.penalty = w_vol, w_rer, w_gen, penalty
        self.c_reserve, self.c_penalty = c_reserve, c_penalty
        kind = np.array(net.gens.kind)
        self.index = {k: np.flatnonzero(kind == k) for k in ("thermal", "wind", "pv")}
        self.index["renewable"] = np.concatenate([self.index["wind"], self.index["pv"]])
        n_t = self.index["thermal"].size
        self._th_cols = columns(self.index["thermal"])     # a view's slice where contiguous
        self.cost_a = np.broadcast_to(np.asarray(cost_a, float), (n_t,)).copy()
        self.cost_b = np.broadcast_to(np.asarray(cost_b, float), (n_t,)).copy()
        self.cost_c = np.broadcast_to(np.asarray(cost_c, float), (n_t,)).copy()
        self.load_bus = self.metrics.load_bus
        self.pf_options = {**POWER_FLOW_DEFAULTS, **(pf_options or {})}
        self.n_evaluations = 0
        """Candidates evaluated so far (each is one AC power flow)."""
        self._cache: tuple[Observation, Any, dict[str, np.ndarray]] | None = None
        self.devices: tuple = ()
        """The plant's devices as the model runs them: (name, component, {input: source})."""
        self.injections: dict[str, list[tuple[str, str]]] = {}
        """The grid's injection inputs the plant wires: the devices and ports that feed each,
        in the plant's order (a summed input: the grid adds them in that order)."""
        self.device_problems: list[str] = []
        """What of the plant's devices the model cannot run (refused by :meth:`evaluate`)."""

    @classmethod
    def from_scenario(cls, scenario: "Scenario", net: Network) -> "HourModel":
        """The model of ``scenario``'s reward, costs and power-flow options."""
        rw, co, th, pf = scenario.reward, scenario.costs, scenario.thermal, scenario.power_flow
        return cls(net, w_vol=rw.w_vol, w_rer=rw.w_rer, w_gen=rw.w_gen, penalty=rw.penalty,
                   c_reserve=co.reserve, c_penalty=co.penalty, cost_a=th.cost_a,
                   cost_b=th.cost_b, cost_c=th.cost_c,
                   pf_options=dict(method=pf.method, tol_mva=pf.tol_mva, max_iter=pf.max_iter,
                                   enforce_q_limits=pf.enforce_q_limits))

    def add_plant(self, connections, components: Mapping) -> None:
        """Run the plant's devices (``components`` with a ``device`` declaration, in the plant's
        order) in every candidate's hour, each input read where ``connections`` wire it from.

        What the model gives a device's input: the hour's load (what the stage reads of the
        same output), the stage's bounded setpoints and the device setpoints of the candidate,
        the thermal units' output and commitment (:data:`HOUR_INPUTS`), an earlier device's
        output of the hour, and last hour's value of any other output
        (:attr:`twin.control.Observation.device_inputs`). A device's output may feed the
        grid's injection inputs, the stage and other devices. Anything else is a problem in
        :attr:`device_problems`, and :meth:`evaluate` refuses to score the hour without it.
        """
        devices = {n: c for n, c in components.items() if getattr(c, "device", None)}
        if not devices:
            return
        cons = list(connections)
        stage = {(c.src, c.src_port): c.dst_port for c in cons
                 if c.dst == "controller" and not c.delayed}
        problems, runs, done = [], [], set[str]()
        for name, comp in devices.items():
            sources = {}
            for c in (c for c in cons if c.dst == name):
                sources[c.dst_port] = self._source(c, stage, devices, done)
                if sources[c.dst_port] is None:
                    when = "last hour's " if c.delayed else ""
                    problems.append(f"{name}.{c.dst_port}: the hour model cannot give it "
                                    f"{when}{c.src}.{c.src_port}")
            runs.append((name, comp, sources))
            done.add(name)
        for c in cons:
            if c.src in devices and not (
                    (c.dst == "controller" and c.delayed) or c.dst in devices
                    or (c.dst == "grid" and c.dst_port in INJECTIONS and not c.delayed)):
                problems.append(f"{c.src}.{c.src_port} -> {c.dst}.{c.dst_port}: the hour model "
                                f"does not run {c.dst} with a device's output")
        injections: dict[str, list[tuple[str, str]]] = {}
        for c in cons:
            if c.dst == "grid" and c.dst_port in INJECTIONS:
                injections.setdefault(c.dst_port, []).append((c.src, c.src_port))
        for port, feeds in injections.items():
            for src, src_port in feeds:
                if src not in devices:
                    problems.append(f"grid.{port}: the hour model cannot give it {src}."
                                    f"{src_port} (a device's output of the hour only)")
        self.devices, self.injections, self.device_problems = tuple(runs), injections, problems

    @staticmethod
    def _source(c, stage: Mapping, devices: Mapping, done: set) -> tuple | None:
        """Where the model takes connection ``c``'s value for a device's input: ``("hour",
        key)`` of :data:`HOUR_INPUTS`, ``("obs", field)``, ``("set", device, port)`` (the
        candidate's setpoint), ``("last", device, port)`` (:attr:`Observation.device_inputs`),
        ``("device", name, port)`` (an earlier device's output); None: nowhere."""
        if c.delayed:                          # the stage is fed the same (wiring.py)
            mirrored = c.src != "controller" and c.dst_port not in devices[c.dst].device.settable
            return ("last", c.dst, c.dst_port) if mirrored else None
        if (c.src, c.src_port) in HOUR_INPUTS:
            return ("hour", HOUR_INPUTS[c.src, c.src_port])
        if c.src == "controller":
            dev, _, port = c.src_port.partition(".")
            settable = dev in devices and port in devices[dev].device.settable
            return ("set", dev, port) if settable else None
        if stage.get((c.src, c.src_port)) in ("p_load_mw", "q_load_mvar"):
            return ("obs", stage[c.src, c.src_port])
        if c.src in done:
            return ("device", c.src, c.src_port)
        return None

    @property
    def n_load(self) -> int:
        return int(self.load_bus.size)

    def thermal_output(self, obs: Observation, scenario, p_request_mw: np.ndarray,
                       commit: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """What the thermal units do this hour with these requests: ``(p_mw, on)``, each (P, N_T).
        ``scenario``: the observation row of each request (an int for all), or the slice
        ``ALL_ROWS``: row i of the requests is observation row i (views, no gathers)."""
        th = self._th_cols
        s = (scenario if isinstance(scenario, slice)
             else np.broadcast_to(np.asarray(scenario), (np.shape(p_request_mw)[0],)))
        on = np.asarray(obs.thermal_on, bool)[s]
        commit = on if commit is None else _as_bool(commit, on.shape)
        lo, hi = obs.p_lo_mw[s][:, th], obs.p_hi_mw[s][:, th]
        return thermal_response(np.asarray(p_request_mw, float), commit,
                                obs.gen_available[s][:, th], on=on, p_lo_mw=lo, p_hi_mw=hi,
                                p_min_mw=self.net.gens.p_min_mw[th],
                                may_shut_down=np.asarray(obs.can_shut_down, bool)[s],
                                may_start_up=np.asarray(obs.can_start_up, bool)[s])

    def evaluate(self, obs: Observation, p_mw: np.ndarray, vm_pu: np.ndarray,
                 commit: np.ndarray | None = None, *, scenario: int | np.ndarray = 0,
                 max_iter: int | None = None, devices: Mapping | None = None
                 ) -> dict[str, Any]:
        """Score P candidate setpoints (``p_mw``, ``vm_pu``: (P, n_gen)) of this hour.

        ``scenario`` is the observation row each candidate belongs to (one int
        for all, or (P,)); ``commit`` the thermal commitment request ((N_T,)
        or (P, N_T); None keeps the current one). Returns the metrics
        component's outputs for each candidate ((P,) arrays: ``reward``,
        ``objective``, ``j_vol``, ``n_violated``, the violation classes, ...)
        plus ``converged``, ``vm_pu`` (P, n_bus), ``gen_p_mw`` (the units'
        actual output) and ``gen_q_mvar`` (P, n_gen).

        ``max_iter`` caps the power flow's iterations below the scenario's, for
        screening many candidates: one that converges within it scores what the run
        would record (the iterates are the same); one that needs more counts as not
        converged, a conservative verdict on a point close to voltage collapse.

        ``devices``: the candidates' device setpoints as in :attr:`twin.control.Action.devices`
        (by device and port, one value or (P,)); a device or port left out, or NaN, follows
        the device's own rule. With devices in the plant (:meth:`add_plant`) the result also
        has ``devices``: each device's outputs of the hour, by device and port.
        """
        net = self.net
        p_mw = np.atleast_2d(np.asarray(p_mw, dtype=float))
        vm_pu = np.atleast_2d(np.asarray(vm_pu, dtype=float))
        n_p = p_mw.shape[0]
        if p_mw.shape != (n_p, net.n_gen) or vm_pu.shape != p_mw.shape:
            raise ValueError(f"candidates: p {p_mw.shape} and v {vm_pu.shape}; expected "
                             f"(P, {net.n_gen}) each")
        if np.ndim(scenario) == 0:
            # one scenario for all: broadcast views of its row, no copies
            b = int(scenario)
            s = np.full(n_p, b)

            def row(a):
                a = np.asarray(a)
                return np.broadcast_to(a[b:b + 1], (n_p,) + a.shape[1:])
        else:
            s = np.asarray(scenario, dtype=np.int64)
            if s.shape != (n_p,):
                raise ValueError(f"scenario: expected one int or {n_p} of them, got {s.shape}")

            def row(a):
                return np.asarray(a)[s]
        p, v = bound_setpoints(net, row(obs.p_lo_mw), row(obs.p_hi_mw), p_mw, vm_pu)
        gen_p, in_service, c_th, p_th, on_th = self._units(obs, s, p, row(obs.gen_available),
                                                           commit)
        load = {"p_load_mw": row(obs.p_load_mw), "q_load_mvar": row(obs.q_load_mvar)}
        hours = None
        if self.devices or devices:
            known = {"p": p, "v": v, "p_avail": row(obs.p_avail_mw), "p_th": p_th,
                     "on_th": on_th}
            hours = self._device_hours(obs, row, n_p, known, devices or {})
            for port, feeds in self.injections.items():
                # as the grid takes it: the sources added in the plant's order, a negative load
                total = hours[feeds[0][0]][feeds[0][1]]
                for name, src_port in feeds[1:]:
                    total = total + hours[name][src_port]
                load[INJECTIONS[port]] = load[INJECTIONS[port]] - total
        options = (self.pf_options if max_iter is None
                   else {**self.pf_options, "max_iter": min(max_iter, self.pf_options["max_iter"])})
        res = solve_hour(net, p_load_mw=load["p_load_mw"], q_load_mvar=load["q_load_mvar"],
                         gen_p_mw=gen_p, gen_vm_pu=v, gen_in_service=in_service,
                         v_start=row(obs.v_start_pu), options=options)
        self.n_evaluations += n_p
        quant = self._quantiles(obs, scenario if np.ndim(scenario) == 0 else s)
        q_w, q_s = quant["wind"], quant["pv"]
        if q_w.shape[0] != n_p:
            q_w = np.broadcast_to(q_w, (n_p,) + q_w.shape[1:])
            q_s = np.broadcast_to(q_s, (n_p,) + q_s.shape[1:])
        grid = grid_outputs(res, GRADED_GRID_PORTS)
        graded: dict[str, Any] = self.metrics.grade({
            **grid, "p_avail_mw": row(obs.p_avail_mw), "wind_p_quantiles_mw": q_w,
            "solar_p_quantiles_mw": q_s, "thermal_cost_per_h": c_th,
            "p_load_mw": row(obs.p_load_mw)})
        graded.update(converged=grid["converged"], vm_pu=grid["vm_pu"],
                      gen_p_mw=grid["gen_p_mw"], gen_q_mvar=res.gen_q_mvar)
        if hours is not None:
            graded["devices"] = hours
        return graded

    def _device_hours(self, obs: Observation, row, n_p: int, known: Mapping,
                      setpoints: Mapping) -> dict[str, dict[str, np.ndarray]]:
        """Every device's outputs of the hour for the candidates (see :meth:`add_plant`)."""
        if self.device_problems:
            raise ValueError("the hour model cannot run this plant's devices: "
                             + "; ".join(self.device_problems))
        unknown = sorted(set(setpoints) - {name for name, *_ in self.devices})
        if unknown:
            raise ValueError(f"devices: the plant has no device {', '.join(unknown)} (devices: "
                             f"{', '.join(n for n, *_ in self.devices) or 'none'})")
        out: dict[str, dict[str, np.ndarray]] = {}
        for name, comp, sources in self.devices:
            inp = {}
            for port, (kind, *where) in sources.items():
                if kind == "hour":
                    inp[port] = known[where[0]]
                elif kind == "obs":
                    inp[port] = row(getattr(obs, where[0]))
                elif kind == "last":
                    inp[port] = row(obs.device_inputs[where[0]][where[1]])
                elif kind == "device":
                    inp[port] = out[where[0]][where[1]]
                else:                     # the candidate's setpoint, as the stage sends it
                    given = setpoints.get(where[0], {}).get(where[1])
                    inp[port] = (np.full(n_p, np.nan) if given is None else
                                 np.broadcast_to(np.asarray(given, float), (n_p,)).copy())
            seen = {k: row(v) for k, v in obs.devices[name].items()}
            out[name] = comp.device_hour(seen, inp)
        return out

    def unit_output(self, obs: Observation, p_mw: np.ndarray, commit: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """What the units of every observation row put out this hour for requests ``p_mw``
        (B, n_gen): ``(p_mw, in_service)``, the stage's bounds and the thermal rules applied
        exactly as :meth:`evaluate` applies them."""
        p, _ = bound_setpoints(self.net, obs.p_lo_mw, obs.p_hi_mw, np.asarray(p_mw, float),
                               np.ones_like(np.asarray(p_mw, float)))
        p, in_service, *_ = self._units(obs, ALL_ROWS, p, obs.gen_available, commit, cost=False)
        return p, in_service

    def warm_start(self, obs: Observation) -> np.ndarray:
        """(B, n_bus) where every observation row's power flow starts this hour: the start the
        grid published (:func:`twin.plant.next_start`)."""
        return np.asarray(obs.v_start_pu)

    def _units(self, obs, s, p, available, commit, *, cost: bool = True):
        """Bounded setpoints ``p`` to what the power flow takes: every unit's output and
        service flag (:func:`twin.plant.dispatch`), the thermal fuel cost (None with
        ``cost=False``), and the thermal units' output and commitment."""
        th = self.index["thermal"]
        if not th.size:
            none = np.zeros((p.shape[0], 0))
            return dispatch(p, None, None, available, th) + (none, none, none > 0)
        on = np.asarray(obs.thermal_on, bool)[s]
        keep = on if commit is None else _as_bool(commit, on.shape)
        request = thermal_request(p[:, self._th_cols], keep, self.net.gens.p_max_mw[th])
        p_th, on_th = self.thermal_output(obs, s, request, keep)
        c_th = (metrics.thermal_cost(p_th, self.cost_a, self.cost_b, self.cost_c, on=on_th)
                if cost else None)
        gen_p, in_service = dispatch(p, p_th, on_th, available, self._th_cols)
        return gen_p, in_service, c_th, p_th, on_th

    def _quantiles(self, obs: Observation, rows) -> dict[str, np.ndarray]:
        """The renewables' forecast points of these observation rows, split by kind: what
        every candidate of a row shares. Derived once per observation and scenario: an
        optimizer asks for the same hour a hundred times."""
        key = rows if np.ndim(rows) == 0 else None
        hit = self._cache
        if key is not None and hit is not None and hit[0] is obs and hit[1] == key:
            return hit[2]
        sel = slice(int(rows), int(rows) + 1) if key is not None else np.asarray(rows)
        quant = np.asarray(obs.p_quantiles_mw)[sel]
        out = {"wind": quant[:, self.index["wind"]], "pv": quant[:, self.index["pv"]]}
        if key is not None:
            self._cache = (obs, key, out)
        return out
