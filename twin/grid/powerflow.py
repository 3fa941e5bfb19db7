"""AC power flow: :func:`solve` for one operating point, :func:`solve_batch` for B at once.

The slack (substation) bus holds its voltage magnitude and angle 0. A
generator with ``voltage_control`` holds its bus voltage at its setpoint (a PV
bus, the paper's action [p, v]); one without injects a set (p, q) (a PQ bus).
Loads are constant power.

A point that does not converge (too heavily loaded, singular, diverging) is a
result with ``converged == False`` and its last finite state, never an
exception and never a NaN.

Both calls take the same arguments; in :func:`solve_batch` each may carry a
leading batch axis (B rows) or be shared by all rows. The batched call is one
call of a compiled kernel over all rows, on all cores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from twin.errors import TopologyError
from twin.grid import _newton, _radial
from twin.grid.network import Network, describe_loop

METHODS = ("auto", "radial", "newton")
STATUS_NAMES = {_radial.CONVERGED: "converged", _radial.MAX_ITER: "max_iter",
                _radial.SINGULAR: "singular", _radial.DIVERGED: "diverged"}


def solve(net: Network, *, p_load_mw=None, q_load_mvar=None, gen_p_mw=None, gen_vm_pu=None,
          gen_q_mvar=None, gen_in_service=None, voltage_control=None, slack_vm_pu=None,
          v_init=None, method: str = "auto", tol_mva: float = 1e-8,
          max_iter: int = 20, enforce_q_limits: bool = False) -> "PowerFlowResult":
    """Solve the AC power flow of ``net`` at one operating point.

    Parameters
    ----------
    p_load_mw, q_load_mvar : array (n_bus,), optional
        Bus loads; default the case's loads.
    gen_p_mw, gen_vm_pu, gen_q_mvar : array (n_gen,), optional
        Generator active power, voltage setpoint (voltage-controlling units)
        and reactive power (the others); default the network's setpoints.
    gen_in_service : bool array (n_gen,), optional
        Units out of service inject nothing and hold no voltage.
    voltage_control : bool array (n_gen,), optional
        Which units hold their bus voltage (PV) instead of a set q (PQ).
    slack_vm_pu : float, optional
        Substation voltage; default the case's.
    v_init : complex array (n_bus,), optional
        Initial guess (a warm start); default a flat start.
    method : {"auto", "radial", "newton"}
        ``radial``: Newton factored along the tree (radial networks only, fastest);
        ``newton``: sparse Newton on the admittance matrix (any topology);
        ``auto``: ``radial`` where the network is radial.
    tol_mva : float
        Largest allowed power mismatch at any bus, MW and MVAr (as pandapower's
        ``tolerance_mva``); 1e-8 MVA is 1e-10 p.u. at 100 MVA.
    max_iter : int
        Newton iterations at most; a point that needs more is not converged.
    enforce_q_limits : bool
        Off (the default): every voltage-controlling unit holds its setpoint whatever
        reactive power that takes, and ``gen_q_violation`` reports the units beyond
        their limits (the paper's constraint, penalised by the reward). On: a unit
        that would exceed its limits is held at the limit as a PQ unit and its bus
        voltage floats (MATPOWER's ``enforce_q_lims``); ``gen_q_limited`` says which.
    """
    return solve_batch(net, p_load_mw=p_load_mw, q_load_mvar=q_load_mvar, gen_p_mw=gen_p_mw,
                       gen_vm_pu=gen_vm_pu, gen_q_mvar=gen_q_mvar,
                       gen_in_service=gen_in_service, voltage_control=voltage_control,
                       slack_vm_pu=slack_vm_pu, v_init=v_init, method=method, tol_mva=tol_mva,
                       max_iter=max_iter, enforce_q_limits=enforce_q_limits, _single=True)


def solve_batch(net: Network, *, p_load_mw=None, q_load_mvar=None, gen_p_mw=None,
                gen_vm_pu=None, gen_q_mvar=None, gen_in_service=None, voltage_control=None,
                slack_vm_pu=None, v_init=None, method: str = "auto", tol_mva: float = 1e-8,
                max_iter: int = 20, enforce_q_limits: bool = False,
                batch_size: int | None = None, _single: bool = False) -> "PowerFlowResult":
    """Solve B operating points at once; arguments as :func:`solve` with an optional leading axis B.

    Every row equals the single solve of the same inputs (the same kernel runs
    each row). ``batch_size`` sets B when no argument has a batch axis.
    """
    n, g = net.n_bus, net.n_gen
    gens = net.gens
    if _single:
        rows = 1
    else:
        rows = batch_size or 1
        for a, width in ((p_load_mw, n), (q_load_mvar, n), (gen_p_mw, g), (gen_vm_pu, g),
                         (gen_q_mvar, g), (gen_in_service, g), (voltage_control, g),
                         (v_init, n)):
            if a is not None and np.ndim(a) == 2:
                rows = max(rows, np.shape(a)[0])
        if slack_vm_pu is not None and np.ndim(slack_vm_pu) == 1:
            rows = max(rows, np.shape(slack_vm_pu)[0])

    def arg(a, default, width, name, dtype=float):
        if a is None:
            return np.broadcast_to(default, (rows, width))
        a = np.asarray(a, dtype=dtype)
        if a.shape[-1:] != (width,) or a.ndim > 2 or (a.ndim == 2 and a.shape[0] not in (1, rows)):
            raise ValueError(f"{name}: expected shape ({width},) or (B, {width}), got {a.shape}")
        return np.broadcast_to(a, (rows, width))

    p_load = arg(p_load_mw, net.p_load_mw, n, "p_load_mw")
    q_load = arg(q_load_mvar, net.q_load_mvar, n, "q_load_mvar")
    gp = arg(gen_p_mw, gens.p_set_mw, g, "gen_p_mw")
    gv = arg(gen_vm_pu, gens.vm_set_pu, g, "gen_vm_pu")
    gq = arg(gen_q_mvar, gens.q_set_mvar, g, "gen_q_mvar")
    active = arg(gen_in_service, True, g, "gen_in_service", bool)
    vctl = arg(voltage_control, gens.voltage_control, g, "voltage_control", bool)
    if slack_vm_pu is None:
        slack_vm = np.full(rows, net.slack_vm_pu)
    else:
        slack_vm = np.broadcast_to(np.asarray(slack_vm_pu, dtype=float), (rows,))

    if net._shared_gen_buses:
        _check_shared_setpoints(net, gv, active & vctl)
    if v_init is None:
        v0 = np.empty((0, n), dtype=complex)
    else:
        v0 = arg(v_init, 1.0, n, "v_init", complex)
    method = _resolve_method(net, method)
    tol = float(tol_mva) / net.base_mva
    rows_in = (p_load, q_load, gp, gq, gv, active, vctl, slack_vm, v0)
    v, status, iters, worst = _run(net, method, rows_in, tol, int(max_iter))
    limited = np.zeros((rows, g), dtype=bool)
    if enforce_q_limits and g:
        gq, vctl, limited = _enforce_q_limits(net, method, rows_in, tol, int(max_iter), v,
                                              status, iters, worst)
    return PowerFlowResult(net=net, batched=not _single, _v=v, _status=status, _iters=iters,
                           _mismatch=worst, _p_load=p_load, _q_load=q_load,
                           _gen_p=gp * active, _gen_q_set=gq, _gen_on=active,
                           _gen_pv=active & vctl, _gen_limited=limited, method=method)


def _run(net: Network, method: str, rows_in: tuple, tol: float, max_iter: int):
    """One call of the chosen kernel on every row of ``rows_in``."""
    # contiguous copies: one compiled specialisation of each kernel serves every call
    p_load, q_load, gp, gq, gv, active, vctl, slack_vm, v0 = (np.ascontiguousarray(a)
                                                             for a in rows_in)
    rows, n = p_load.shape
    inputs = (net.slack, float(net.base_mva), np.ascontiguousarray(net.gens.bus, np.int64),
              p_load, q_load, gp, gq, gv, active, vctl, slack_vm, v0)
    v = np.empty((rows, n), dtype=complex)
    status = np.empty(rows, dtype=np.int64)
    iters = np.empty(rows, dtype=np.int64)
    worst = np.empty(rows)
    if method == "radial":
        order, parent, y_diag, y_cp, y_pc = net._radial_arrays
        if rows < 16:
            _radial._solve_rows(0, rows, order, parent, y_diag, y_cp, y_pc, *inputs, tol,
                                max_iter, v, status, iters, worst)
        else:
            chunks = np.linspace(0, rows, 8 * numba.get_num_threads() + 1).astype(np.int64)
            _radial.solve_rows_parallel(chunks, order, parent, y_diag, y_cp, y_pc, *inputs,
                                        tol, max_iter, v, status, iters, worst)
    else:
        s_spec = np.empty((rows, n), dtype=complex)
        is_pv = np.empty((rows, n), dtype=bool)
        vm = np.empty((rows, n))
        va = np.empty((rows, n))
        _radial.assemble_rows(*inputs, s_spec, is_pv, vm, va)
        _newton.solve_batch(net.ybus, net.slack, s_spec, is_pv, vm, va, tol, max_iter,
                            status, iters, worst)
        v[:] = vm * np.exp(1j * va)
    return v, status, iters, worst


def _enforce_q_limits(net, method, rows_in, tol, max_iter, v, status, iters, worst,
                      max_rounds: int = 10):
    """Switch voltage-holding units that exceed their reactive limits to PQ at the limit.

    MATPOWER's ``enforce_q_lims`` scheme: solve, switch every violating unit of a
    converged row to a fixed q at the limit it crossed (its bus voltage then floats),
    re-solve those rows from their last voltages, until no unit violates. A switched
    unit stays switched. Updates ``v``, ``status``, ``iters`` (summed over rounds) and
    ``worst`` in place; returns the new (q setpoints, voltage control, switched) arrays.
    """
    p_load, q_load, gp, gq, gv, active, vctl, slack_vm, v0 = rows_in
    gq = np.array(gq, dtype=float)
    vctl = np.array(vctl, dtype=bool)
    limited = np.zeros(vctl.shape, dtype=bool)
    gens = net.gens
    q_lo, q_hi = gens.q_limits_mvar(gp * active)
    tol_mvar = 1e-6
    for _ in range(max_rounds):
        probe = PowerFlowResult(net=net, batched=True, _v=v, _status=status, _iters=iters,
                                _mismatch=worst, _p_load=p_load, _q_load=q_load,
                                _gen_p=gp * active, _gen_q_set=gq, _gen_on=active,
                                _gen_pv=active & vctl, _gen_limited=limited, method=method)
        q = probe._gen_q
        pv = active & vctl & (status == _radial.CONVERGED)[:, None]
        over = pv & (q > q_hi + tol_mvar)
        under = pv & (q < q_lo - tol_mvar)
        hit = over | under
        rows = np.flatnonzero(hit.any(axis=1))
        if not rows.size:
            break
        gq[hit] = np.where(over, q_hi, q_lo)[hit]
        vctl[hit] = False
        limited |= hit
        sub = tuple(a[rows] for a in (p_load, q_load, gp, gq, gv, active, vctl, slack_vm)) + (
            v[rows],)
        v2, s2, i2, w2 = _run(net, method, sub, tol, max_iter)
        v[rows], status[rows], worst[rows] = v2, s2, w2
        iters[rows] += i2
    return gq, vctl, limited


def _resolve_method(net: Network, method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"method {method!r} is not one of {', '.join(METHODS)}")
    topo = net.topology
    if method == "auto":
        return "radial" if topo.is_radial else "newton"
    if method == "radial" and not topo.is_radial:
        loops = "; ".join(describe_loop(net, lp) for lp in topo.loops[:3])
        raise TopologyError(f"method 'radial' needs a radial network, but {len(topo.loops)} "
                            f"in-service branch(es) close a loop: {loops}. Open a branch of "
                            "each loop (status 0) or use method='newton'",
                            file=net.source, table="branch", row=topo.loops[0][0] + 1)
    return method


def _check_shared_setpoints(net, gv, pv_gen) -> None:
    cg = net._gen_incidence
    n_pv = pv_gen.astype(float) @ cg
    with np.errstate(invalid="ignore", divide="ignore"):
        vset = ((gv * pv_gen) @ cg) / n_pv
    sq = ((gv ** 2) * pv_gen) @ cg
    with np.errstate(invalid="ignore", divide="ignore"):
        spread = sq / n_pv - vset ** 2
    bad = np.argwhere((n_pv > 1) & (spread > 1e-12))
    if bad.size:
        bus = int(bad[0][1])
        names = [net.gens.name[k] for k in np.flatnonzero(net.gens.bus == bus)]
        raise ValueError(f"generators {', '.join(names)} on bus {int(net.bus_id[bus])} hold "
                         "different voltage setpoints; one bus has one voltage")


@dataclass(frozen=True, eq=False)
class PowerFlowResult:
    """The solved state of one operating point (or of B, with a leading axis on every array).

    Voltages and the convergence record are computed by the solve; branch
    flows, losses, slack and generator reactive power are derived from them
    on first access.
    """

    net: Network
    batched: bool
    _v: np.ndarray
    """Complex bus voltages, p.u. (B, n_bus)."""
    _status: np.ndarray
    _iters: np.ndarray
    _mismatch: np.ndarray
    _p_load: np.ndarray
    _q_load: np.ndarray
    _gen_p: np.ndarray
    _gen_q_set: np.ndarray
    _gen_on: np.ndarray
    _gen_pv: np.ndarray
    """Units that held their bus voltage in the solved state (B, n_gen)."""
    _gen_limited: np.ndarray
    """Units switched to PQ at a reactive limit by ``enforce_q_limits`` (B, n_gen)."""
    method: str

    def _out(self, a):
        return a if self.batched else a[0]

    # -- the solved operating point -------------------------------------------
    @property
    def v(self):
        """Complex bus voltages, p.u."""
        return self._out(self._v)

    @property
    def status(self):
        return self._out(self._status)

    @property
    def iterations(self):
        return self._out(self._iters)

    @property
    def p_load_mw(self):
        return self._out(self._p_load)

    @property
    def q_load_mvar(self):
        return self._out(self._q_load)

    @property
    def gen_p_mw(self):
        """Active output of each unit (0 when out of service)."""
        return self._out(self._gen_p)

    @property
    def gen_in_service(self):
        return self._out(self._gen_on)

    @property
    def gen_pv(self):
        """Units that held their bus voltage in the solved state."""
        return self._out(self._gen_pv)

    @property
    def gen_q_limited(self):
        """Units switched to PQ at a reactive limit by ``enforce_q_limits``."""
        return self._out(self._gen_limited)

    # -- convergence --------------------------------------------------------
    @property
    def converged(self):
        """True where the largest mismatch fell below the tolerance."""
        return self._out(self._status == _radial.CONVERGED)

    @property
    def status_name(self):
        names = np.array([STATUS_NAMES[int(s)] for s in self._status])
        return self._out(names)

    @property
    def n_iter(self):
        return self._out(self._iters)

    @property
    def mismatch_mva(self):
        """Largest remaining power mismatch of any bus, MVA (or MW / MVAr)."""
        return self._out(self._mismatch * self.net.base_mva)

    # -- buses ----------------------------------------------------------------
    @property
    def vm_pu(self):
        return self._out(np.abs(self._v))

    @property
    def va_rad(self):
        return self._out(np.angle(self._v))

    @property
    def va_deg(self):
        return self._out(np.degrees(np.angle(self._v)))

    @cached_property
    def _s_inj(self) -> np.ndarray:
        """Complex power injected into the network at each bus, MVA (B, n)."""
        cur = (self.net.ybus @ self._v.T).T
        return self._v * np.conj(cur) * self.net.base_mva

    @property
    def p_inj_mw(self):
        return self._out(self._s_inj.real)

    @property
    def q_inj_mvar(self):
        return self._out(self._s_inj.imag)

    @property
    def slack_p_mw(self):
        """Active power imported from the upstream grid at the slack bus."""
        k = self.net.slack
        return self._out(self._s_inj[:, k].real + self._p_load[:, k])

    @property
    def slack_q_mvar(self):
        k = self.net.slack
        return self._out(self._s_inj[:, k].imag + self._q_load[:, k])

    @property
    def vm_violation(self):
        """Load buses (all but the slack) outside their voltage limits, bool (B, n)."""
        vm = np.abs(self._v)
        bad = (vm < self.net.vm_min_pu - 1e-9) | (vm > self.net.vm_max_pu + 1e-9)
        bad[:, self.net.slack] = False
        return self._out(bad)

    # -- branches ---------------------------------------------------------------
    @cached_property
    def _s_branch(self) -> tuple[np.ndarray, np.ndarray]:
        net = self.net
        yff, yft, ytf, ytt = net.branch_admittance
        vf = self._v[:, net.f_bus]
        vt = self._v[:, net.t_bus]
        sf = vf * np.conj(yff * vf + yft * vt) * net.base_mva
        st = vt * np.conj(ytf * vf + ytt * vt) * net.base_mva
        return sf, st

    @property
    def p_from_mw(self):
        return self._out(self._s_branch[0].real)

    @property
    def q_from_mvar(self):
        return self._out(self._s_branch[0].imag)

    @property
    def p_to_mw(self):
        return self._out(self._s_branch[1].real)

    @property
    def q_to_mvar(self):
        return self._out(self._s_branch[1].imag)

    @property
    def s_from_mva(self):
        return self._out(np.abs(self._s_branch[0]))

    @property
    def s_to_mva(self):
        return self._out(np.abs(self._s_branch[1]))

    def _current_ka(self, s, bus):
        net = self.net
        vm = np.abs(self._v[:, bus])
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.abs(s) / (math.sqrt(3.0) * vm * net.base_kv[bus])

    @property
    def i_from_ka(self):
        return self._out(self._current_ka(self._s_branch[0], self.net.f_bus))

    @property
    def i_to_ka(self):
        return self._out(self._current_ka(self._s_branch[1], self.net.t_bus))

    @property
    def loading_percent(self):
        """Larger end's apparent power over the rating, percent (0 where unrated)."""
        s = np.maximum(np.abs(self._s_branch[0]), np.abs(self._s_branch[1]))
        return self._out(100.0 * s / self.net.rate_mva)

    @property
    def branch_overload(self):
        s = np.maximum(np.abs(self._s_branch[0]), np.abs(self._s_branch[1]))
        return self._out(s > self.net.rate_mva * (1 + 1e-9))

    @property
    def branch_p_loss_mw(self):
        sf, st = self._s_branch
        return self._out((sf + st).real)

    @property
    def branch_q_loss_mvar(self):
        sf, st = self._s_branch
        return self._out((sf + st).imag)

    @property
    def p_loss_mw(self):
        """Active losses of all branches, MW (Eq. active_power_loss)."""
        sf, st = self._s_branch
        return self._out((sf + st).real.sum(axis=1))

    @property
    def q_loss_mvar(self):
        """Reactive losses of all branches, MVAr (Eq. reactive_power_loss, charging included)."""
        sf, st = self._s_branch
        return self._out((sf + st).imag.sum(axis=1))

    @property
    def p_shunt_mw(self):
        vm2 = np.abs(self._v) ** 2
        return self._out(vm2 @ self.net.gs_mw)

    @property
    def balance_error_mw(self):
        """slack + generation - load - losses - shunt consumption (Eq. cons_active_power_balance)."""
        res = (np.atleast_1d(self.slack_p_mw) + self._gen_p.sum(axis=1)
               - self._p_load.sum(axis=1) - np.atleast_1d(self.p_loss_mw)
               - np.atleast_1d(self.p_shunt_mw))
        return self._out(res) if self.batched else res[0]

    # -- generators -------------------------------------------------------------
    @cached_property
    def _gen_q(self) -> np.ndarray:
        """Reactive output of every unit (B, n_gen): set for PQ units, solved for PV units.

        Where several voltage-controlling units share a bus, each takes its lower
        limit plus a share of the rest in proportion to its reactive range
        (MATPOWER's and pandapower's rule); equal shares where a range is not finite.
        """
        net = self.net
        cg = net._gen_incidence
        gens = net.gens
        pv = self._gen_pv
        q_fixed = self._gen_q_set * (self._gen_on & ~pv)
        q_bus = self._s_inj.imag + self._q_load - q_fixed @ cg  # to be shared by PV units
        span = gens.q_max_mvar - gens.q_min_mvar
        finite = bool(np.all(np.isfinite(span)))
        q_min = np.where(pv, gens.q_min_mvar if finite else 0.0, 0.0)
        w = pv * (np.maximum(span, 1e-9) if finite else 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            share = np.where(pv, w / ((w @ cg) @ cg.T), 0.0)
        rest = q_bus - q_min @ cg
        return q_fixed + q_min + share * (rest @ cg.T)

    @property
    def gen_q_mvar(self):
        return self._out(self._gen_q)

    @property
    def gen_q_limits_mvar(self):
        """(q_min, q_max) of each unit at its active output."""
        lo, hi = self.net.gens.q_limits_mvar(self._gen_p)
        return self._out(lo), self._out(hi)

    @property
    def gen_q_violation(self):
        """Units whose reactive output is outside their limits (in service only)."""
        lo, hi = self.net.gens.q_limits_mvar(self._gen_p)
        q = self._gen_q
        bad = ((q < lo - 1e-6) | (q > hi + 1e-6)) & self._gen_on
        return self._out(bad)

    # -- tables -----------------------------------------------------------------
    def bus_table(self):
        """Bus results as a DataFrame (single result), MATPOWER-like columns."""
        import pandas as pd

        self._require_single("bus_table")
        net = self.net
        return pd.DataFrame({
            "bus": net.bus_id, "vm_pu": self.vm_pu, "va_deg": self.va_deg,
            "p_load_mw": self._p_load[0], "q_load_mvar": self._q_load[0],
            "p_inj_mw": self.p_inj_mw, "q_inj_mvar": self.q_inj_mvar,
            "vm_min_pu": net.vm_min_pu, "vm_max_pu": net.vm_max_pu,
            "vm_violation": self.vm_violation,
        })

    def branch_table(self):
        """Branch results as a DataFrame (single result); open branches carry zeros."""
        import pandas as pd

        self._require_single("branch_table")
        net = self.net
        return pd.DataFrame({
            "from_bus": net.bus_id[net.f_bus], "to_bus": net.bus_id[net.t_bus],
            "in_service": net.in_service,
            "p_from_mw": self.p_from_mw, "q_from_mvar": self.q_from_mvar,
            "p_to_mw": self.p_to_mw, "q_to_mvar": self.q_to_mvar,
            "s_from_mva": self.s_from_mva, "s_to_mva": self.s_to_mva,
            "i_from_ka": self.i_from_ka, "i_to_ka": self.i_to_ka,
            "p_loss_mw": self.branch_p_loss_mw, "q_loss_mvar": self.branch_q_loss_mvar,
            "rate_mva": net.rate_mva, "loading_percent": self.loading_percent,
        })

    def gen_table(self):
        import pandas as pd

        self._require_single("gen_table")
        g = self.net.gens
        lo, hi = self.gen_q_limits_mvar
        return pd.DataFrame({
            "name": g.name, "kind": g.kind, "bus": self.net.bus_id[g.bus],
            "in_service": self._gen_on[0], "voltage_control": self._gen_pv[0],
            "p_mw": self._gen_p[0], "q_mvar": self.gen_q_mvar,
            "q_min_mvar": lo, "q_max_mvar": hi, "vm_pu": self.vm_pu[g.bus],
            "q_violation": self.gen_q_violation, "q_limited": self._gen_limited[0],
        })

    def _require_single(self, what: str) -> None:
        if self.batched:
            raise ValueError(f"{what}() is for a single result; index a batch with result[b]")

    def __getitem__(self, b: int) -> "PowerFlowResult":
        """Row ``b`` of a batched result, as a single result."""
        if not self.batched:
            raise TypeError("a single power-flow result has no rows to index")
        sl = slice(b, b + 1) if b != -1 else slice(-1, None)
        return PowerFlowResult(
            net=self.net, batched=False, _v=self._v[sl], _status=self._status[sl],
            _iters=self._iters[sl], _mismatch=self._mismatch[sl],
            _p_load=self._p_load[sl], _q_load=self._q_load[sl],
            _gen_p=self._gen_p[sl], _gen_q_set=self._gen_q_set[sl],
            _gen_on=self._gen_on[sl], _gen_pv=self._gen_pv[sl],
            _gen_limited=self._gen_limited[sl], method=self.method)

    def __len__(self) -> int:
        return self._v.shape[0]
