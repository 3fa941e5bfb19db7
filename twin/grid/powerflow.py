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

import numba
import numpy as np

from twin.errors import TopologyError
from twin.grid import _newton, _radial
from twin.grid.network import Network, describe_loop
from twin.grid.results import STATUS_NAMES, PowerFlowResult  # noqa: F401 - re-exported

PARALLEL_ROWS = 64
"""From this many rows on, the radial kernel splits a batch over numba's threads."""

METHODS = ("auto", "radial", "newton")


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

    A call that gives the loads, the units' setpoints and service and the start, and leaves
    the rest to the network (the grid's hour, the hour model's candidates), goes through the
    network's :class:`PreparedRows` for its number of rows and options, made once.
    """
    hourly = (p_load_mw, q_load_mvar, gen_p_mw, gen_vm_pu, gen_in_service, v_init)
    if (gen_q_mvar is None and voltage_control is None and slack_vm_pu is None
            and batch_size is None and not _single and all(a is not None for a in hourly)):
        arrays = [np.asarray(a) for a in hourly]
        rows = max(a.shape[0] if a.ndim == 2 else 1 for a in arrays)
        return _prepared(net, rows, method, tol_mva, max_iter, enforce_q_limits).solve(
            p_load_mw=arrays[0], q_load_mvar=arrays[1], gen_p_mw=arrays[2],
            gen_vm_pu=arrays[3], gen_in_service=arrays[4], v_init=arrays[5])
    n, g = net.n_bus, net.n_gen
    given = (p_load_mw, q_load_mvar, gen_p_mw, gen_vm_pu, gen_q_mvar, gen_in_service,
             voltage_control, v_init)
    if _single:
        rows = 1
    else:
        rows = batch_size or 1
        for a in given:
            if a is not None and np.ndim(a) == 2:
                rows = max(rows, np.shape(a)[0])
        if slack_vm_pu is not None and np.ndim(slack_vm_pu) == 1:
            rows = max(rows, np.shape(slack_vm_pu)[0])
    own = _network_rows(net, rows)

    def arg(a, name, width, dtype=float):
        if a is None:
            return own[name]                  # the network's own, laid out once
        return _laid_out(a, name, width, rows, dtype, _single)

    p_load = arg(p_load_mw, "p_load_mw", n)
    q_load = arg(q_load_mvar, "q_load_mvar", n)
    gp = arg(gen_p_mw, "gen_p_mw", g)
    gv = arg(gen_vm_pu, "gen_vm_pu", g)
    gq = arg(gen_q_mvar, "gen_q_mvar", g)
    active = arg(gen_in_service, "gen_in_service", g, bool)
    vctl = arg(voltage_control, "voltage_control", g, bool)
    if slack_vm_pu is None:
        slack_vm = own["slack_vm_pu"]
    else:
        slack_vm = np.broadcast_to(np.asarray(slack_vm_pu, dtype=float), (rows,))
        if not np.all((slack_vm > 0) & np.isfinite(slack_vm)):
            raise ValueError(f"slack_vm_pu: must be positive and finite, got {slack_vm_pu}")

    if net._shared_gen_buses:
        _check_shared_setpoints(net, gv, active & vctl)
    v0 = own["flat"] if v_init is None else arg(v_init, "v_init", n, complex)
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


def _laid_out(a, name: str, width: int, rows: int, dtype=float, single: bool = False,
              finite: bool = True) -> np.ndarray:
    """A given argument checked (shape, finite numbers) and laid out as (rows, width): a view,
    no copy (a plain indexing view where it is enough: np.broadcast_to costs microseconds).
    ``finite`` False: its numbers are left to the caller (:func:`_check_finite`)."""
    a = np.asarray(a, dtype=dtype)
    laid = a.shape == (rows, width)          # mostly: then only its numbers are to check
    if not laid and (a.shape[-1:] != (width,) or a.ndim > 2
                     or (a.ndim == 2 and a.shape[0] not in (1, rows))):
        want = f"({width},)" if single else f"({width},) or (B, {width})"
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    if finite and dtype is not bool:
        _check_finite(a, name)
    if laid:
        return a
    if rows == 1:
        return a.reshape(1, -1)
    return np.broadcast_to(a, (rows, a.shape[-1]))


def _check_finite(a: np.ndarray, name: str) -> None:
    """Refuse ``a`` where it holds a NaN or an infinity, naming the first one's row and column."""
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(np.atleast_2d(a)))[0]
        raise ValueError(f"{name}: not a finite number at row {bad[0]}, column {bad[1]}")


@numba.njit(cache=True)
def _all_finite(p_load, q_load, gen_p, gen_v, v_init):  # pragma: no cover (compiled)
    """Whether every number of the hour's rows is finite (a complex one: both parts): the
    checks of :func:`_check_finite` on the five arrays in one call. A count without a branch
    (``abs(x) < inf`` is False for a NaN too): a few times faster than stopping at the first."""
    n_bad = 0
    for a in (p_load, q_load, gen_p, gen_v):
        flat = a.reshape(-1)
        for i in range(flat.size):
            n_bad += not (abs(flat[i]) < np.inf)
    parts = v_init.reshape(-1).view(np.float64)      # each number's real, then imaginary part
    for i in range(parts.size):
        n_bad += not (abs(parts[i]) < np.inf)
    return n_bad == 0


def prepare_kernels() -> None:
    """Load (or compile) :func:`_all_finite` on the arguments :meth:`PreparedRows.solve`
    hands it (read-only C arrays), before any hour."""
    f = np.zeros((1, 1))
    z = np.zeros((1, 1), complex)
    f.setflags(write=False)
    z.setflags(write=False)
    _all_finite(f, f, f, f, z)


class PreparedRows:
    """:func:`solve_batch` of ``rows`` operating points of ``net`` with fixed options, for a
    caller that solves them hour after hour with new loads, unit setpoints and starts (the
    grid's hour): the method is resolved, the tolerance converted and the network's own
    reactive setpoints, voltage control and slack voltage laid out once; :meth:`solve`
    checks and lays out only what it is given. Its result is ``solve_batch``'s for the same
    arguments, bit for bit (the same arrays reach the same kernel)."""

    def __init__(self, net: Network, rows: int, *, method: str = "auto", tol_mva: float = 1e-8,
                 max_iter: int = 20, enforce_q_limits: bool = False) -> None:
        self.net = net
        self.rows = int(rows)
        self.method = _resolve_method(net, method)
        self.tol_pu = float(tol_mva) / net.base_mva
        self.max_iter = int(max_iter)
        self.enforce_q_limits = bool(enforce_q_limits)
        self._own = _network_rows(net, self.rows)
        self._no_control: np.ndarray | None = None          # solve_pq's, made on its first call

    def solve(self, *, p_load_mw, q_load_mvar, gen_p_mw, gen_vm_pu, gen_in_service,
              v_init) -> PowerFlowResult:
        """``solve_batch(net, p_load_mw=..., ..., v_init=..., <the options>)`` of (rows, ·)
        arrays (or any shape ``solve_batch`` takes)."""
        return self._solve(p_load_mw, q_load_mvar, gen_p_mw, (gen_vm_pu, "gen_vm_pu"),
                           gen_in_service, v_init, held_q=False)

    def solve_pq(self, *, p_load_mw, q_load_mvar, gen_p_mw, gen_q_mvar, gen_in_service,
                 v_init) -> PowerFlowResult:
        """``solve_batch(net, ..., gen_q_mvar=..., voltage_control=<False for every unit>,
        <the options>)``: every unit puts out its ``gen_q_mvar`` and no unit holds a voltage
        (the slack's is the network's), bit for bit (the same arrays reach the same kernel)."""
        return self._solve(p_load_mw, q_load_mvar, gen_p_mw, (gen_q_mvar, "gen_q_mvar"),
                           gen_in_service, v_init, held_q=True)

    def _solve(self, p_load_mw, q_load_mvar, gen_p_mw, setpoint: tuple, gen_in_service, v_init,
               *, held_q: bool) -> PowerFlowResult:
        """:meth:`solve` (``setpoint`` the units' voltages) or :meth:`solve_pq` (their q)."""
        net, rows, own = self.net, self.rows, self._own
        n, g = net.n_bus, net.n_gen
        p_load = _laid_out(p_load_mw, "p_load_mw", n, rows, finite=False)
        q_load = _laid_out(q_load_mvar, "q_load_mvar", n, rows, finite=False)
        gp = _laid_out(gen_p_mw, "gen_p_mw", g, rows, finite=False)
        given = _laid_out(setpoint[0], setpoint[1], g, rows, finite=False)
        active = _laid_out(gen_in_service, "gen_in_service", g, rows, bool)
        v0 = _laid_out(v_init, "v_init", n, rows, complex, finite=False)
        # the kernels' read-only C views (what _run would make of them), checked in one call;
        # the arrays themselves go into the result
        checked = (p_load, q_load, gp, given, v0)
        ro = [_read_only(a) for a in checked]
        if not _all_finite(*ro):
            for a, name in zip(checked, ("p_load_mw", "q_load_mvar", "gen_p_mw", setpoint[1],
                                         "v_init")):
                _check_finite(a, name)
        if held_q:
            if self._no_control is None:
                self._no_control = _read_only(np.zeros((rows, g), dtype=bool))
            gq, gv, control = ro[3], own["gen_vm_pu"], self._no_control
        else:
            gq, gv, control = own["gen_q_mvar"], ro[3], own["voltage_control"]
        rows_in = (ro[0], ro[1], ro[2], gq, gv, _read_only(active), control,
                   own["slack_vm_pu"], ro[4])
        v, status, iters, worst, gq, vctl, limited = solve_laid_out(
            net, self.method, rows_in, tol_pu=self.tol_pu, max_iter=self.max_iter,
            enforce_q_limits=self.enforce_q_limits, ready=True)
        if gq is ro[3]:                   # a q given and kept: the result holds it as given
            gq = given
        return PowerFlowResult(net=net, batched=True, _v=v, _status=status, _iters=iters,
                               _mismatch=worst, _p_load=p_load, _q_load=q_load,
                               _gen_p=gp * active, _gen_q_set=gq, _gen_on=active,
                               _gen_pv=active & vctl, _gen_limited=limited, method=self.method)


def prepared_rows(net: Network, rows: int, *, method: str = "auto", tol_mva: float = 1e-8,
                  max_iter: int = 20, enforce_q_limits: bool = False) -> PreparedRows:
    """The network's :class:`PreparedRows` for ``rows`` operating points and these options,
    made on first use and kept (for a caller that solves the same kind of rows every hour)."""
    return _prepared(net, rows, method, tol_mva, max_iter, enforce_q_limits)


def _prepared(net: Network, rows: int, method: str, tol_mva: float, max_iter: int,
              enforce_q_limits: bool) -> PreparedRows:
    """The network's :class:`PreparedRows` for ``rows`` and these options (made once)."""
    key = (rows, method, tol_mva, max_iter, enforce_q_limits)
    kept = net._prepared_rows
    flow = kept.get(key)
    if flow is None:
        flow = PreparedRows(net, rows, method=method, tol_mva=tol_mva, max_iter=max_iter,
                            enforce_q_limits=enforce_q_limits)
        if len(kept) > 32:                       # a bound: an optimizer's populations vary
            kept.clear()
        kept[key] = flow
    return flow


def _network_rows(net: Network, rows: int) -> dict[str, np.ndarray]:
    """The network's own value of every argument :func:`solve_batch` may be given, laid out
    for ``rows`` rows as it lays out a given one, made once per network and number of rows:
    contiguous, so that the kernels take them without a copy, and read-only (a result hands
    them out as its loads and setpoints)."""
    cache = net._solver_rows
    got = cache.get(rows)
    if got is None:
        gens = net.gens

        def laid(a, dtype=float):
            return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=dtype),
                                                        (rows, np.shape(a)[-1])))
        got = {"p_load_mw": laid(net.p_load_mw), "q_load_mvar": laid(net.q_load_mvar),
               "gen_p_mw": laid(gens.p_set_mw), "gen_vm_pu": laid(gens.vm_set_pu),
               "gen_q_mvar": laid(gens.q_set_mvar),
               "gen_in_service": laid(np.ones(net.n_gen, dtype=bool), bool),
               "voltage_control": laid(gens.voltage_control, bool),
               "slack_vm_pu": np.full(rows, net.slack_vm_pu),
               "flat": np.empty((0, net.n_bus), dtype=complex)}
        for a in got.values():
            a.setflags(write=False)
        if len(cache) > 16:                    # a bound: any number of rows may come
            cache.clear()
        cache[rows] = got
    return got


def solve_laid_out(net: Network, method: str, rows_in: tuple, *, tol_pu: float, max_iter: int,
                   enforce_q_limits: bool = False, ready: bool = False
                   ) -> tuple[np.ndarray, ...]:
    """What :func:`solve_batch` runs once it has checked and laid out its arguments.

    For a caller that lays out many calls' arguments once (:class:`twin.grid.screen.PreparedBatch`):
    ``rows_in`` is ``(p_load, q_load, gen_p, gen_q, gen_vm, gen_in_service, voltage_control,
    slack_vm, v_init)``, (B, n_bus) and (B, n_gen) arrays, ``slack_vm`` (B,) and ``v_init``
    (B, n_bus) or (0, n_bus) for a flat start, every value as ``solve_batch`` would have
    made it (nothing is checked here but the setpoints of units sharing a bus); ``method``
    resolved (``radial`` or ``newton``), ``tol_pu`` in per unit of the base power.

    Returns ``(v, status, iterations, mismatch_pu, gen_q, voltage_control, q_limited)``: the
    solved state and the units' reactive setpoints and control after ``enforce_q_limits``
    (those given, and no unit limited, without it), the same bits as ``solve_batch``.
    ``ready``: every array of ``rows_in`` is read-only and C-contiguous already (what the
    kernels take), so none is to be made so.
    """
    p_load, q_load, gp, gq, gv, active, vctl, slack_vm, v0 = rows_in
    if net._shared_gen_buses:
        _check_shared_setpoints(net, gv, active & vctl)
    v, status, iters, worst = _run(net, method, rows_in, tol_pu, int(max_iter), ready)
    limited = np.zeros(gp.shape, dtype=bool)
    if enforce_q_limits and net.n_gen:
        gq, vctl, limited = _enforce_q_limits(net, method, rows_in, tol_pu, int(max_iter), v,
                                              status, iters, worst)
    return v, status, iters, worst, gq, vctl, limited


def _run(net: Network, method: str, rows_in: tuple, tol: float, max_iter: int,
         ready: bool = False):
    """One call of the chosen kernel on every row of ``rows_in`` (``ready``: read-only C
    arrays already)."""
    # contiguous and read-only: one compiled specialisation of each kernel serves every call
    # (numba compiles a read-only array apart from a writable one, and the rows come as both:
    # the hour's own, the network's defaults)
    p_load, q_load, gp, gq, gv, active, vctl, slack_vm, v0 = (
        rows_in if ready else [_read_only(a) for a in rows_in])
    rows, n = p_load.shape
    inputs = (net.slack, float(net.base_mva), net._gen_bus_int64,
              p_load, q_load, gp, gq, gv, active, vctl, slack_vm, v0)
    v = np.empty((rows, n), dtype=complex)
    status = np.empty(rows, dtype=np.int64)
    iters = np.empty(rows, dtype=np.int64)
    worst = np.empty(rows)
    if method == "radial":
        order, parent, y_diag, y_cp, y_pc = net._radial_arrays
        # a parallel region waits for its slowest thread: for a few dozen rows (an
        # optimizer's population) the gain on an idle machine is small and the loss on a
        # busy one large (a thread queued behind another process stalls every call)
        if rows < PARALLEL_ROWS:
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


def _read_only(a: np.ndarray) -> np.ndarray:
    """``a`` contiguous, as a read-only view where it is writable (no copy)."""
    a = np.ascontiguousarray(a)
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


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
