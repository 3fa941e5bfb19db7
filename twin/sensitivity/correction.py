"""The correction step a policy's action goes through before it reaches the plant, and the passes
it shares with the ``qsens`` controller.

:func:`correct` takes the AC power flow of the proposed action as the operating point, pulls
the action back inside the limits, with margins, by a few projected Newton iterations on the
LinDistFlow sensitivities (:mod:`twin.sensitivity.newton`), checks the result with one more AC
power flow, and leaves an action that is already inside them untouched.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from twin.control import Observation
from twin.grid import Network
from twin.reactive import QSetpoints, q_window, v_setpoints
from twin.sensitivity.limits import Limits, check_params, inside
from twin.sensitivity.lindistflow import Sensitivities, State, sensitivities, state_of
from twin.sensitivity.newton import Problem, _solve

if TYPE_CHECKING:
    from twin.hour import HourModel


def observation_rows(obs: Observation, rows: np.ndarray) -> Observation:
    """The observation of ``rows`` only (every array's leading axis indexed)."""
    return Observation(**{f: (np.asarray(v)[rows] if isinstance(v, np.ndarray) and v.ndim
                              else v) for f, v in vars(obs).items()})


@dataclass(frozen=True, eq=False)
class Correction:
    """What :func:`correct` made of a proposed action."""

    p_mw: np.ndarray
    """(B, n_gen) active requests: the proposal's, renewables held inside the hour's bounds and
    curtailed where a branch needed it (the units' actual output: ``setpoints.p_mw``)."""
    q_mvar: np.ndarray
    """(B, n_gen) reactive output (0 for units out of service)."""
    setpoints: QSetpoints
    """The v setpoints that give ``q_mvar`` and the power flow of the final action."""
    changed: np.ndarray
    """(B,) rows the step changed (the others were inside the limits by ``accept`` x margins)."""
    inside: np.ndarray
    """(B,) rows whose final action is inside the limits by ``accept`` x the margins."""
    n_power_flows: int
    """Rows solved, all passes together (B for an action left as it was)."""

    @property
    def vm_pu(self) -> np.ndarray:
        return self.setpoints.vm_pu


_MAPS: "weakref.WeakKeyDictionary[Network, tuple]" = weakref.WeakKeyDictionary()


def _maps(net: Network, sens: Sensitivities, renewable: np.ndarray):
    """The z-space maps: the q block scaled by each unit's q width, the p block by p_max.
    They depend on the network alone: built on a network's first pass and kept."""
    key = renewable.tobytes()
    got = _MAPS.get(net)
    if got is None or got[0] != key:
        got = (key, _build_maps(net, sens, renewable))
        _MAPS[net] = got
    return got[1]


def _build_maps(net: Network, sens: Sensitivities, renewable: np.ndarray):
    gens = net.gens
    lo0, hi0 = q_window(net, np.zeros(net.n_gen))
    q_scale = np.maximum(hi0 - lo0, 1e-6)
    p_scale = np.maximum(np.asarray(gens.p_max_mw, float)[renewable], 1e-6)
    mv = np.concatenate([sens.vm_per_q * q_scale[:, None],
                         sens.vm_per_p[renewable] * p_scale[:, None]])
    # per unit of injection, the flow leaving a branch's child end rises (the State's sign
    # turns it into the change at the end it measures)
    mf = np.concatenate([sens.flow_per_unit * q_scale[:, None],
                          sens.flow_per_unit[renewable] * p_scale[:, None]])
    is_p = np.concatenate([np.zeros(net.n_gen, bool), np.ones(renewable.size, bool)])
    for a in (mv, mf, is_p, q_scale, p_scale):
        a.setflags(write=False)
    return (mv, mf, is_p), q_scale, p_scale


def optimise(model: "HourModel", obs: Observation, p_mw: np.ndarray, q_mvar: np.ndarray,
             commit: np.ndarray | None, limits: Limits, *, w_vm: float, w_anchor: float,
             q_ref_mvar: np.ndarray | None, curtail: bool, w_curtail: float, rho: float,
             iterations: int, passes: int, only_outside: bool,
             units: tuple[np.ndarray, np.ndarray] | None = None,
             window: tuple[np.ndarray, np.ndarray] | None = None) -> Correction:
    """The passes shared by :func:`correct` (``w_vm = 0``, anchored at the proposal, rows
    inside the limits skipped) and the ``qsens`` controller (voltages toward 1.0 p.u.).
    ``units``: ``model.unit_output(obs, p_mw, commit)`` where the caller has it already;
    ``window``: ``q_window(net, units[0])`` likewise."""
    net = model.net
    sens = sensitivities(net)
    ren = model.index["renewable"]
    p_out, on = model.unit_output(obs, p_mw, commit) if units is None else units
    lo, hi = q_window(net, p_out) if window is None or units is None else window
    width = hi - lo
    a = limits.accept if only_outside else 1.0
    q_in = np.where(on, np.clip(np.asarray(q_mvar, float), lo + a * limits.q_margin * width,
                                hi - a * limits.q_margin * width), 0.0)
    qs = v_setpoints(model, obs, p_out, q_in, commit, units=(p_out, on), window=(lo, hi))
    st = state_of(sens, qs.result)
    ok = inside(sens, st, limits, limits.accept)
    p_req = np.array(p_mw, dtype=float)
    p_req[:, ren] = p_out[:, ren]
    n_b = p_out.shape[0]
    todo = np.flatnonzero(~ok) if only_outside else np.arange(n_b)
    first = Correction(p_mw=p_req, q_mvar=q_in, setpoints=qs, changed=np.zeros(n_b, dtype=bool),
                       inside=ok, n_power_flows=n_b)
    if not todo.size:                      # every row inside: the proposal's power flow is final
        return first
    box = _Box(model, obs, p_out, on, (lo, hi), limits, q_ref_mvar=q_ref_mvar, curtail=curtail,
               w_anchor=w_anchor, w_curtail=w_curtail)
    return _passes(model, obs, commit, limits, first, st, todo, box, w_vm=w_vm, rho=rho,
                   iterations=iterations, passes=passes)


class _Box:
    """The programme's bounds, anchor and weights in z space for every row (one pass's
    :class:`~twin.sensitivity.newton.Problem` takes its rows' part), of the units' output
    ``p_out``, service flags ``on`` and q ``window`` at that output."""

    def __init__(self, model: "HourModel", obs: Observation, p_out: np.ndarray, on: np.ndarray,
                 window: tuple[np.ndarray, np.ndarray], limits: Limits, *,
                 q_ref_mvar: np.ndarray | None, curtail: bool, w_anchor: float,
                 w_curtail: float) -> None:
        net = model.net
        ren = model.index["renewable"]
        self.maps, self.q_scale, self.p_scale = _maps(net, sensitivities(net), ren)
        q_scale, p_scale = self.q_scale, self.p_scale
        self.p_out, self.on = p_out, on
        lo, hi = window
        width = hi - lo
        # the box: q in the window shrunk by the margin; renewables between their lower bound
        # and the proposal (curtailment only, never more than asked)
        self.q_lo = np.where(on, lo + limits.q_margin * width, 0.0) / q_scale
        self.q_hi = np.where(on, hi - limits.q_margin * width, 0.0) / q_scale
        p_lo = (np.minimum(obs.p_lo_mw[:, ren], p_out[:, ren]) if curtail
                else p_out[:, ren]) / p_scale
        self.p_hi = p_out[:, ren] / p_scale
        self.q_ref = None if q_ref_mvar is None else np.asarray(q_ref_mvar, float) / q_scale
        # curtailment costs w_curtail per unit of the accommodation ratio p / p_avail that it
        # takes (the reward's r_RER is a sum over units of exp(ratio): a MW off a unit with
        # little available costs more), and also its square: without curvature in p the
        # Newton model sees it as free, jumps to a deep curtailment and unwinds it one damped
        # step at a time
        avail = np.asarray(obs.p_avail_mw, float)[:, ren]
        per_ratio = np.minimum(p_scale / np.maximum(avail, 1e-9), 1e3)   # ratio per unit of z
        n_b = p_out.shape[0]
        self.w_a = np.concatenate([np.full((n_b, net.n_gen), w_anchor),
                                   max(w_anchor, 1.0) * per_ratio ** 2], axis=1)
        self.w_c = np.concatenate([np.zeros((n_b, net.n_gen)), w_curtail * per_ratio], axis=1)
        # next to nothing available: not a choice
        self.p_lo = np.where(avail > 1e-6, p_lo, self.p_hi)


def _passes(model: "HourModel", obs: Observation, commit: np.ndarray | None, limits: Limits,
            first: Correction, st: State, todo: np.ndarray, box: _Box, *, w_vm: float,
            rho: float, iterations: int, passes: int) -> Correction:
    """The Newton passes of :func:`optimise` for the rows ``todo``, from the proposal's
    power flow ``first`` (its operating point ``st``)."""
    net = model.net
    sens = sensitivities(net)
    ren = model.index["renewable"]
    q_scale, p_scale = box.q_scale, box.p_scale
    p_out, on = box.p_out, box.on
    p_req, q_new, ok, qs = first.p_mw, first.q_mvar.copy(), first.inside, first.setpoints
    z_ref_q = q_new / q_scale if box.q_ref is None else box.q_ref
    changed = np.zeros(p_out.shape[0], dtype=bool)
    n_pf = first.n_power_flows
    for _ in range(passes):
        if not todo.size:
            break
        sub = observation_rows(obs, todo) if todo.size < p_out.shape[0] else obs
        z_lin = np.concatenate([q_new[todo] / q_scale, p_req[todo][:, ren] / p_scale], axis=1)
        prob = Problem(
            z_lin=z_lin,
            z_ref=np.concatenate([z_ref_q[todo], box.p_hi[todo]], axis=1),
            lo=np.concatenate([box.q_lo[todo], box.p_lo[todo]], axis=1),
            hi=np.concatenate([box.q_hi[todo], box.p_hi[todo]], axis=1),
            w_anchor=box.w_a[todo], w_curtail=box.w_c[todo], w_vm=w_vm, rho=rho)
        st_t = State(vm_pu=st.vm_pu[todo], p_mw=st.p_mw[todo], q_mvar=st.q_mvar[todo],
                     sign=st.sign[todo], converged=st.converged[todo])
        z = _solve(sens, st_t, prob, limits, box.maps, iterations=iterations, z0=z_lin)
        q_t = np.where(on[todo], z[:, :net.n_gen] * q_scale, 0.0)
        p_t = p_req[todo]
        p_t[:, ren] = np.minimum(z[:, net.n_gen:] * p_scale, p_out[todo][:, ren])
        qs_t = v_setpoints(model, sub, p_t, q_t, None if commit is None
                           else np.asarray(commit)[todo] if np.ndim(commit) == 2 else commit)
        n_pf += todo.size
        p_req[todo], q_new[todo] = p_t, qs_t.q_mvar
        changed[todo] = True
        qs = _merge(qs, qs_t, todo)
        st_new = state_of(sens, qs_t.result)
        st = _merge_state(st, st_new, todo)
        ok_t = inside(sens, st_new, limits, limits.accept)
        ok[todo] = ok_t
        todo = todo[~ok_t]
    return Correction(p_mw=p_req, q_mvar=q_new, setpoints=qs, changed=changed, inside=ok,
                      n_power_flows=n_pf)


def _merge(qs: QSetpoints, part: QSetpoints, rows: np.ndarray) -> QSetpoints:
    if rows.size == qs.vm_pu.shape[0]:
        return part
    out = {k: np.array(getattr(qs, k)) for k in ("vm_pu", "p_mw", "q_mvar", "in_service")}
    for k in out:
        out[k][rows] = getattr(part, k)
    return QSetpoints(out["vm_pu"], out["p_mw"], out["q_mvar"], out["in_service"],
                      _MergedResult(qs.result, part.result, rows))


class _MergedResult:
    """A batched power-flow result whose ``rows`` come from a second solve: its array
    attributes (``vm_pu``, ``converged``, flows, ...) read row by row from the solve that
    gave the row's final action."""

    def __init__(self, base, part, rows) -> None:
        self._base, self._part, self._rows = base, part, rows

    def __getattr__(self, name):
        a = np.array(getattr(self._base, name))
        a[self._rows] = getattr(self._part, name)
        return a


def _merge_state(st: State, part: State, rows: np.ndarray) -> State:
    out = {k: np.array(getattr(st, k)) for k in ("vm_pu", "p_mw", "q_mvar", "sign", "converged")}
    for k in out:
        out[k][rows] = getattr(part, k)
    return State(**out)


def correct(model: "HourModel", obs: Observation, p_mw: np.ndarray, q_mvar: np.ndarray,
            commit: np.ndarray | None = None, *, limits: Limits | None = None,
            curtail: bool = True, iterations: int = 8, passes: int = 2, rho: float = 100.0,
            w_curtail: float = 1.0, units: tuple[np.ndarray, np.ndarray] | None = None
            ) -> Correction:
    """Pull a proposed action ``(p_mw, q_mvar)`` (B, n_gen) back inside the limits, with margins.

    1. q is held inside each unit's window (:func:`twin.reactive.q_window`) shrunk by
       ``accept x q_margin``, and one AC power flow (:func:`twin.reactive.v_setpoints`)
       gives the proposal's operating point. A row whose load-bus voltages and branch
       flows are inside the limits by ``accept x`` the margins is done: its action is the
       proposal's, and its v setpoints come from that power flow.
    2. Each other row: up to ``iterations`` projected Newton iterations on the LinDistFlow
       sensitivities around that operating point, minimising the squared distance to
       the proposal (in units of each unit's q width), ``w_curtail`` per unit of
       renewable curtailment (a share of the unit's available power) and its square, and
       ``rho`` x the squared excess over the tightened limits (in units of the margins):
       q moves first, and a renewable is curtailed only where a branch stays overloaded
       without it (``curtail=False``: never).
    3. One AC power flow of the result (the check); rows still outside by ``accept x``
       the margins get another pass, re-linearised at that power flow (``passes`` in all).

    Costs one batched power flow for an action inside the limits, one more per pass for
    the rows that are not. ``limits``: :class:`Limits` (default margins 0.005 p.u.,
    3 % of the rating, 5 % of the q window). The sensitivities need a radial feeder.
    ``units``: ``model.unit_output(obs, p_mw, commit)`` where the caller has it already.
    A caller that corrects every hour holds a :class:`Corrector` instead: the same step,
    its parameters checked once.
    """
    step = Corrector(limits or Limits(), curtail=curtail, iterations=iterations, passes=passes,
                     rho=rho, w_curtail=w_curtail)
    return step(model, obs, p_mw, q_mvar, commit, units=units)


@dataclass(frozen=True)
class Corrector:
    """:func:`correct` with its parameters (the same, with the same defaults) checked once, at
    construction: ``Corrector(limits)(model, obs, p_mw, q_mvar, commit, units=...)`` is
    ``correct(model, obs, p_mw, q_mvar, commit, limits=limits, units=...)``."""

    limits: Limits = field(default_factory=Limits)
    curtail: bool = True
    iterations: int = 8
    passes: int = 2
    rho: float = 100.0
    w_curtail: float = 1.0

    def __post_init__(self) -> None:
        self.limits.check("correct")
        check_params("correct", [("iterations", self.iterations, range(1, 101)),
                                 ("passes", self.passes, range(1, 6)),
                                 ("rho", self.rho, (0.0,), None),
                                 ("w_curtail", self.w_curtail, 0.0, None)])

    def __call__(self, model: "HourModel", obs: Observation, p_mw: np.ndarray,
                 q_mvar: np.ndarray, commit: np.ndarray | None = None, *,
                 units: tuple[np.ndarray, np.ndarray] | None = None,
                 window: tuple[np.ndarray, np.ndarray] | None = None) -> Correction:
        """The step (:func:`correct`); ``units`` and ``window`` (``q_window`` at ``units[0]``):
        what the caller has computed already."""
        return optimise(model, obs, p_mw, q_mvar, commit, self.limits, w_vm=0.0, w_anchor=1.0,
                        q_ref_mvar=None, curtail=self.curtail, w_curtail=self.w_curtail,
                        rho=self.rho, iterations=self.iterations, passes=self.passes,
                        only_outside=True, units=units, window=window)
