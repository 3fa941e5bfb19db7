"""LinDistFlow sensitivities of a radial feeder, and the correction step that uses them.

On a tree rooted at the substation, LinDistFlow (Baran & Wu's DistFlow without
the loss terms) makes every bus voltage and branch flow linear in the units'
injections. With ``A[k, i] = 1`` where branch k (the one into bus k from its
parent) lies on the path from the substation to bus i, an injection increase
at bus j

- lowers the flow (P or Q) sent into every branch on its path by the same
  amount: ``dP_k / dp_j = -A[k, j]``;
- raises ``U_c = |V_c|^2`` by ``2 (R[c, j] dp_j + X[c, j] dq_j)``, where
  ``R = A^T diag(r) A`` and ``X = A^T diag(x) A`` sum the resistance and
  reactance of the path the two buses share (so ``dV ~ R dp + X dq`` near
  1 p.u.).

:func:`sensitivities` builds these matrices once per network (the path matrix
is the only tree walk); everything after is array products over the B
scenarios. They are first-order around whatever operating point the caller
has: :func:`correct` takes the AC power flow of the proposed action as that
point, so the linear model only has to be right about *changes*, and checks
its result with one more AC power flow.

:func:`correct` is the step a policy's action goes through before it reaches
the plant: it pulls a proposed ``(p, q)`` back inside the limits, with margins,
by a few projected Newton iterations on the sensitivities, and leaves an action
that is already inside them untouched.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from twin.arrays import row_sum
from twin.control import Observation
from twin.grid import Network
from twin.reactive import QSetpoints, q_window, v_setpoints

if TYPE_CHECKING:
    from twin.hour import HourModel

__all__ = ["Sensitivities", "sensitivities", "Limits", "Correction", "correct", "optimise",
           "rowmat", "observation_rows", "state_of", "check_params"]


def rowmat(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``x @ m`` for x (B, i), m (i, j), each row as its own product.

    A plain ``(B, i) @ (i, j)`` goes to one BLAS call whose blocking over B
    changes the last bit of a row with B; a stack of (1, i) products gives
    every row the bits it has alone (the twin's batched-equals-lone rule, see
    :mod:`twin.arrays`), and is no slower at these sizes.
    """
    return np.matmul(np.ascontiguousarray(x)[:, None, :], m)[:, 0, :]


@dataclass(frozen=True, eq=False)
class Sensitivities:
    """First-order responses of a radial feeder to the units' injections (built once per network).

    Voltages are those of the load buses (``load_bus``: every bus but the
    slack, the reward's N_L); flows those of the rated in-service branches
    (``branch``, rows of the network's branch table), as the flow sent from
    the parent end into the branch.
    """

    load_bus: np.ndarray
    """(N_L,) bus indices, as :attr:`twin.hour.HourModel.load_bus`."""
    vm_per_q: np.ndarray
    """(n_gen, N_L) p.u. of voltage per MVAr injected by each unit."""
    vm_per_p: np.ndarray
    """(n_gen, N_L) p.u. of voltage per MW injected by each unit."""
    branch: np.ndarray
    """(K,) rated in-service branch rows."""
    flow_per_unit: np.ndarray
    """(n_gen, K) MW (MVAr) less sent into each branch per MW (MVAr) a unit injects:
    1 where the unit is downstream of the branch (its share, for parallel branches)."""
    parent_is_from: np.ndarray
    """(K,) True where the branch's from bus is the parent end."""
    vm_lo_pu: np.ndarray
    vm_hi_pu: np.ndarray
    """(N_L,) voltage limits of the load buses, the limits of the units a bus holds included
    (one bus, one voltage: the controller stage clips a setpoint to its unit's limits)."""
    rate_mva: np.ndarray
    """(K,) ratings of the branches in :attr:`branch`."""
    path: np.ndarray
    """(n_bus, n_bus) 1 where the branch into bus k lies on the path to bus i (row k, column
    i; the slack's row and column are 0)."""


_CACHE: "weakref.WeakKeyDictionary[Network, Sensitivities]" = weakref.WeakKeyDictionary()


def sensitivities(net: Network) -> Sensitivities:
    """The :class:`Sensitivities` of ``net`` (a radial network), built on first use and kept."""
    got = _CACHE.get(net)
    if got is None:
        got = _CACHE[net] = _build(net)
    return got


def _build(net: Network) -> Sensitivities:
    topo = net.topology
    if not topo.is_radial:
        raise ValueError(f"sensitivities: LinDistFlow needs a radial feeder; {net.name} has "
                         f"{len(topo.loops)} loop(s) of in-service branches")
    n, slack, base = net.n_bus, net.slack, float(net.base_mva)
    parent = np.asarray(topo.parent, dtype=np.int64)
    path = np.zeros((n, n))
    r_eq, x_eq = np.zeros(n), np.zeros(n)
    for i in (int(b) for b in topo.order):          # root first: a parent before its children
        if i == slack:
            continue
        ks = list(topo.parent_branches[i])
        z_eq = 1.0 / np.sum(1.0 / (net.r_pu[ks] + 1j * net.x_pu[ks]))
        r_eq[i], x_eq[i] = z_eq.real, z_eq.imag
        path[:, i] = path[:, parent[i]]
        path[i, i] = 1.0
    shared_r = path.T @ (r_eq[:, None] * path)       # R[c, j]: resistance of the common path
    shared_x = path.T @ (x_eq[:, None] * path)
    gens = net.gens
    load_bus = np.setdiff1d(np.arange(n), [slack])
    gb = np.asarray(gens.bus, dtype=np.int64)
    vm_per_p = shared_r[np.ix_(gb, load_bus)] / base
    vm_per_q = shared_x[np.ix_(gb, load_bus)] / base
    # branches: the child end is the one whose parent is the other end
    rated = np.flatnonzero(np.asarray(net.in_service, bool) & np.isfinite(net.rate_mva))
    f, t = np.asarray(net.f_bus)[rated], np.asarray(net.t_bus)[rated]
    from_parent = parent[t] == f
    child = np.where(from_parent, t, f)
    y = np.abs(1.0 / (net.r_pu + 1j * net.x_pu))
    share = np.array([y[k] / sum(y[j] for j in topo.parent_branches[c])
                      for k, c in zip(rated, child)]) if rated.size else np.zeros(0)
    flow = path[np.ix_(child, gb)].T * share[None, :]
    lo = np.asarray(net.vm_min_pu, float).copy()
    hi = np.asarray(net.vm_max_pu, float).copy()
    np.maximum.at(lo, gb, gens.vm_min_pu)
    np.minimum.at(hi, gb, gens.vm_max_pu)
    out = Sensitivities(load_bus=load_bus, vm_per_q=vm_per_q, vm_per_p=vm_per_p,
                        branch=rated, flow_per_unit=flow, parent_is_from=from_parent,
                        vm_lo_pu=lo[load_bus], vm_hi_pu=hi[load_bus],
                        rate_mva=np.asarray(net.rate_mva, float)[rated], path=path)
    for a in vars(out).values():
        a.setflags(write=False)
    return out


# -- limits and the operating point ---------------------------------------------------------
@dataclass(frozen=True)
class Limits:
    """The margins a corrected (or a teacher's) action keeps inside the plant's limits.

    Every margin is a tightening: a solution that meets these sits that far inside
    what the reward penalises (Eq. reward_func), so that an imitation's small
    errors do not cross the limits.
    """

    vm_margin_pu: float = 0.005
    """Load-bus voltages inside [v_min + margin, v_max - margin]."""
    rating_margin: float = 0.03
    """Branch apparent power at most rating x (1 - margin)."""
    q_margin: float = 0.05
    """Each unit's q inside its window shrunk by this share of its width at each end."""
    accept: float = 0.5
    """An action inside the limits by this share of each margin (in [0, 1)) is left as it is."""

    def check(self, where: str = "correct") -> None:
        check_params(where, [("vm_margin_pu", self.vm_margin_pu, 0.0, 0.05),
                             ("rating_margin", self.rating_margin, 0.0, 0.5),
                             ("q_margin", self.q_margin, 0.0, 0.5),
                             ("accept", self.accept, 0.0, 1.0)])


@dataclass(frozen=True, eq=False)
class State:
    """An AC operating point seen through the sensitivities, per row (the linearisation point)."""

    vm_pu: np.ndarray
    """(B, N_L) load-bus voltages."""
    p_mw: np.ndarray
    q_mvar: np.ndarray
    """(B, K) flow at the more loaded end of each rated branch, as it leaves that end."""
    sign: np.ndarray
    """(B, K) +1 where that end is the child's (a downstream injection raises its flow), -1
    where it is the parent's."""
    converged: np.ndarray


def state_of(sens: Sensitivities, result) -> State:
    """The :class:`State` of a batched power-flow result."""
    k = sens.branch
    sf = np.asarray(result.p_from_mw)[:, k] + 1j * np.asarray(result.q_from_mvar)[:, k]
    st = np.asarray(result.p_to_mw)[:, k] + 1j * np.asarray(result.q_to_mvar)[:, k]
    use_from = np.abs(sf) >= np.abs(st)
    s = np.where(use_from, sf, st)
    parent_end = use_from == sens.parent_is_from[None, :]
    return State(vm_pu=np.ascontiguousarray(np.asarray(result.vm_pu)[:, sens.load_bus]),
                 p_mw=np.ascontiguousarray(s.real), q_mvar=np.ascontiguousarray(s.imag),
                 sign=np.where(parent_end, -1.0, 1.0),
                 converged=np.asarray(result.converged, bool))


def inside(sens: Sensitivities, st: State, limits: Limits, share: float) -> np.ndarray:
    """(B,) rows whose voltages and flows are inside the limits by ``share`` of the margins."""
    m_v = share * limits.vm_margin_pu
    v_ok = np.all((st.vm_pu >= sens.vm_lo_pu + m_v) & (st.vm_pu <= sens.vm_hi_pu - m_v), axis=1)
    s = np.hypot(st.p_mw, st.q_mvar)
    b_ok = np.all(s <= sens.rate_mva * (1.0 - share * limits.rating_margin), axis=1)
    return st.converged & v_ok & b_ok


def observation_rows(obs: Observation, rows: np.ndarray) -> Observation:
    """The observation of ``rows`` only (every array's leading axis indexed)."""
    return Observation(**{f: (np.asarray(v)[rows] if isinstance(v, np.ndarray) and v.ndim
                              else v) for f, v in vars(obs).items()})


# -- the projected Newton iterations -------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Problem:
    """One pass's programme over z = [q / q_scale (n_gen), p_ren / p_scale (n_ren)], per row.

    minimise  sum w_a (z - z_ref)^2 + sum w_c (z_ref - z) + w_v / N_L sum (V - 1)^2
              + rho sum (band excess / vm_margin)^2 + rho sum (rating excess / (margin rate))^2
    over the box [lo, hi]; V and the flows linear in z from the linearisation point ``z_lin``.
    """

    z_lin: np.ndarray
    z_ref: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    w_anchor: np.ndarray
    """(B, nz) weight of the squared distance to z_ref."""
    w_curtail: np.ndarray
    """(B, nz) cost per unit of z below z_ref (0 for the q block)."""
    w_vm: float
    rho: float


_MAX_STEP = 0.25
"""Largest move of one variable in one Newton step (units of its q width or p_max)."""


def _solve(sens: Sensitivities, st: State, prob: Problem, limits: Limits, maps, *,
           iterations: int, z0: np.ndarray) -> np.ndarray:
    """Projected Newton (Bertsekas) on the programme, Levenberg-Marquardt damped.

    Rows are independent, bit for bit: each row's products are its own (:func:`rowmat`,
    stacked matrix products over a fixed inner size), and a row that has converged is left
    out of the later iterations.
    """
    mv, mf, is_p = maps                   # (nz, N_L), (nz, K), (nz,) bool
    n_l = sens.vm_lo_pu.size
    vlo = sens.vm_lo_pu + limits.vm_margin_pu
    vhi = sens.vm_hi_pu - limits.vm_margin_pu
    s_cap = sens.rate_mva * (1.0 - limits.rating_margin)
    s_unit = np.maximum(limits.rating_margin, 0.01) * sens.rate_mva
    m_v = max(limits.vm_margin_pu, 1e-3)
    k_v, k_b = prob.rho / m_v ** 2, prob.rho / s_unit ** 2
    wa, wc, wv = prob.w_anchor, prob.w_curtail, prob.w_vm / max(n_l, 1)
    diag = (slice(None), np.arange(z0.shape[1]), np.arange(z0.shape[1]))
    is_p_f = is_p.astype(float)
    is_q_f = 1.0 - is_p_f
    mf_p, mf_q = np.ascontiguousarray((mf * is_p_f[:, None]).T), np.ascontiguousarray(
        (mf * is_q_f[:, None]).T)                                   # (K, nz) each
    mv_t = np.ascontiguousarray(mv.T)
    # the Hessian's part that no limit changes: the voltage objective (the anchor's is
    # each row's diagonal)
    h_fixed = 2.0 * wv * (mv @ mv_t)

    def model(z, r):
        dz = z - prob.z_lin[r]
        v = st.vm_pu[r] + rowmat(dz, mv)
        sign = st.sign[r]
        p = st.p_mw[r] + sign * rowmat(dz * is_p_f, mf)
        q = st.q_mvar[r] + sign * rowmat(dz * is_q_f, mf)
        s = np.hypot(p, q)
        over_v = np.maximum(v - vhi, 0.0) - np.maximum(vlo - v, 0.0)
        over_b = np.maximum(s - s_cap, 0.0)
        f = (row_sum(wa[r] * (z - prob.z_ref[r]) ** 2) + row_sum(wc[r] * (prob.z_ref[r] - z))
             + wv * row_sum((v - 1.0) ** 2) + k_v * row_sum(over_v ** 2)
             + row_sum(k_b * over_b ** 2))
        return [f, v, p, q, s, over_v, over_b]

    n_b, nz = z0.shape
    z = np.clip(z0, prob.lo, prob.hi)
    cur = model(z, np.arange(n_b))
    eye = np.eye(nz)
    mu = np.full(n_b, np.nan)            # each row's damping, from its first Hessian
    active = np.ones(n_b, dtype=bool)
    # limits violated at a rejected trial point: curvature for them in the next model
    seen_v = np.zeros(cur[1].shape, dtype=bool)
    seen_b = np.zeros(cur[4].shape, dtype=bool)
    for _ in range(iterations):
        r = np.flatnonzero(active)
        if not r.size:
            break
        f, v, p, q, s, over_v, over_b = (a[r] for a in cur)
        zr, sign = z[r], st.sign[r]
        # gradient
        r_v = 2.0 * wv * (v - 1.0) + 2.0 * k_v * over_v
        ds = np.where(over_b > 0, 2.0 * k_b * over_b / np.maximum(s, 1e-12), 0.0)
        g = (2.0 * wa[r] * (zr - prob.z_ref[r]) - wc[r] + rowmat(r_v, mv_t)
             + rowmat(ds * p * sign, mf_p) + rowmat(ds * q * sign, mf_q))
        # Gauss-Newton Hessian with the curvature of every limit active here or at the last
        # rejected trial: a Newton model that does not see an inactive limit walks through it
        hess = np.broadcast_to(h_fixed, (r.size, nz, nz)).copy()
        hess[diag] += 2.0 * wa[r]
        near_v = seen_v[r] | (over_v != 0)
        near_b = seen_b[r] | (over_b > 0)
        rv = np.flatnonzero(near_v.any(axis=1))
        if rv.size:
            hess[rv] += np.matmul(mv[None] * (2.0 * k_v * near_v[rv])[:, None, :], mv_t)
        rb = np.flatnonzero(near_b.any(axis=1))
        if rb.size:
            nb, sb = near_b[rb], sign[rb]
            cs = np.where(nb, sb * p[rb] / np.maximum(s[rb], 1e-12), 0.0)[:, :, None]
            sn = np.where(nb, sb * q[rb] / np.maximum(s[rb], 1e-12), 0.0)[:, :, None]
            jac = cs * mf_p + sn * mf_q                               # d|S_k|/dz (b, K, nz)
            # and |S|'s own curvature across the flow's direction where the hinge is active
            # (k_b is large: without it a step that turns the flow overshoots)
            perp = cs * mf_q - sn * mf_p
            w_j = 2.0 * k_b * nb
            w_p = 2.0 * k_b * over_b[rb] / np.maximum(s[rb], 1e-12)
            hess[rb] += (np.matmul((jac * w_j[:, :, None]).transpose(0, 2, 1), jac)
                         + np.matmul((perp * w_p[:, :, None]).transpose(0, 2, 1), perp))
        scale = row_sum(np.diagonal(hess, axis1=1, axis2=2)) / nz
        mu_r = np.where(np.isnan(mu[r]), 1e-6 * scale, mu[r])
        # the free variables (Bertsekas): not at a bound the gradient pushes against
        lo, hi = prob.lo[r], prob.hi[r]
        free = ~(((zr <= lo) & (g > 0)) | ((zr >= hi) & (g < 0)))
        ff = free.astype(float)
        # Levenberg-Marquardt damping: the reduced Hessian is near-singular where units
        # act alike, and an undamped step goes far out of the box, where its projection
        # no longer descends
        hess += (mu_r + 1e-12 * scale)[:, None, None] * eye
        hess *= ff[:, :, None] * ff[:, None, :]
        hess += eye * (1.0 - ff)[:, :, None]
        d = -np.linalg.solve(hess, (g * ff)[:, :, None])[:, :, 0]
        # a trust region in z: no variable moves by more than _MAX_STEP in one step
        d *= np.minimum(1.0, _MAX_STEP / np.maximum(np.max(np.abs(d), axis=1), 1e-300))[:, None]
        z_t = np.clip(zr + d, lo, hi)
        trial = model(z_t, r)
        ok = trial[0] < f - 1e-12 * (1.0 + np.abs(f))
        seen_v[r] = ~ok[:, None] & (trial[5] != 0)
        seen_b[r] = ~ok[:, None] & (trial[6] > 0)
        acc = r[ok]
        z[acc] = z_t[ok]
        for a, a_t in zip(cur, trial):
            a[acc] = a_t[ok]
        mu[r] = np.where(ok, mu_r / 10.0, mu_r * 10.0)
        active[r] = np.max(np.abs(z_t - zr), axis=1) > 1e-9
    return z


# -- the correction step ---------------------------------------------------------------------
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


def _maps(net: Network, sens: Sensitivities, renewable: np.ndarray):
    """The z-space maps: the q block scaled by each unit's q width, the p block by p_max."""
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
    return (mv, mf, is_p), q_scale, p_scale


def optimise(model: "HourModel", obs: Observation, p_mw: np.ndarray, q_mvar: np.ndarray,
             commit: np.ndarray | None, limits: Limits, *, w_vm: float, w_anchor: float,
             q_ref_mvar: np.ndarray | None, curtail: bool, w_curtail: float, rho: float,
             iterations: int, passes: int, only_outside: bool) -> Correction:
    """The passes shared by :func:`correct` (``w_vm = 0``, anchored at the proposal, rows
    inside the limits skipped) and the ``qsens`` controller (voltages toward 1.0 p.u.)."""
    net = model.net
    sens = sensitivities(net)
    ren = model.index["renewable"]
    maps, q_scale, p_scale = _maps(net, sens, ren)
    p_out, on = model.unit_output(obs, p_mw, commit)
    lo, hi = q_window(net, p_out)
    width = hi - lo
    a = limits.accept if only_outside else 1.0
    q_in = np.where(on, np.clip(np.asarray(q_mvar, float), lo + a * limits.q_margin * width,
                                hi - a * limits.q_margin * width), 0.0)
    qs = v_setpoints(model, obs, p_out, q_in, commit, units=(p_out, on))
    n_pf = p_out.shape[0]
    st = state_of(sens, qs.result)
    ok = inside(sens, st, limits, limits.accept)
    p_req = np.array(p_mw, dtype=float)
    p_req[:, ren] = p_out[:, ren]
    q_new = q_in.copy()
    changed = np.zeros(p_out.shape[0], dtype=bool)
    todo = np.flatnonzero(~ok) if only_outside else np.arange(p_out.shape[0])
    # the box: q in the window shrunk by the margin; renewables between their lower bound
    # and the proposal (curtailment only, never more than asked)
    q_lo = np.where(on, lo + limits.q_margin * width, 0.0) / q_scale
    q_hi = np.where(on, hi - limits.q_margin * width, 0.0) / q_scale
    p_lo = (np.minimum(obs.p_lo_mw[:, ren], p_out[:, ren]) if curtail else p_out[:, ren]) / p_scale
    p_hi = p_out[:, ren] / p_scale
    z_ref_q = (q_in if q_ref_mvar is None else np.asarray(q_ref_mvar, float)) / q_scale
    # curtailment costs w_curtail per unit of the accommodation ratio p / p_avail that it
    # takes (the reward's r_RER is a sum over units of exp(ratio): a MW off a unit with little
    # available costs more), and also its square: without curvature in p the Newton model
    # sees it as free, jumps to a deep curtailment and unwinds it one damped step at a time
    avail = np.asarray(obs.p_avail_mw, float)[:, ren]
    per_ratio = np.minimum(p_scale / np.maximum(avail, 1e-9), 1e3)     # ratio per unit of z
    n_b = p_out.shape[0]
    w_a = np.concatenate([np.full((n_b, net.n_gen), w_anchor),
                          max(w_anchor, 1.0) * per_ratio ** 2], axis=1)
    w_c = np.concatenate([np.zeros((n_b, net.n_gen)), w_curtail * per_ratio], axis=1)
    p_lo = np.where(avail > 1e-6, p_lo, p_hi)           # next to nothing available: not a choice
    for _ in range(passes):
        if not todo.size:
            break
        sub = observation_rows(obs, todo) if todo.size < p_out.shape[0] else obs
        z_lin = np.concatenate([q_new[todo] / q_scale, p_req[todo][:, ren] / p_scale], axis=1)
        prob = Problem(
            z_lin=z_lin,
            z_ref=np.concatenate([z_ref_q[todo], p_hi[todo]], axis=1),
            lo=np.concatenate([q_lo[todo], p_lo[todo]], axis=1),
            hi=np.concatenate([q_hi[todo], p_hi[todo]], axis=1),
            w_anchor=w_a[todo], w_curtail=w_c[todo], w_vm=w_vm, rho=rho)
        st_t = State(vm_pu=st.vm_pu[todo], p_mw=st.p_mw[todo], q_mvar=st.q_mvar[todo],
                     sign=st.sign[todo], converged=st.converged[todo])
        z = _solve(sens, st_t, prob, limits, maps, iterations=iterations, z0=z_lin)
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
            w_curtail: float = 1.0) -> Correction:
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
    """
    limits = limits or Limits()
    limits.check("correct")
    check_params("correct", [("iterations", iterations, range(1, 101)),
                             ("passes", passes, range(1, 6)), ("rho", rho, (0.0,), None),
                             ("w_curtail", w_curtail, 0.0, None)])
    return optimise(model, obs, p_mw, q_mvar, commit, limits, w_vm=0.0, w_anchor=1.0,
                    q_ref_mvar=None, curtail=curtail, w_curtail=w_curtail, rho=rho,
                    iterations=iterations, passes=passes, only_outside=True)


def check_params(where: str, rules) -> None:
    """One ``ValueError`` naming every bad parameter: ``rules`` are ``(name, value, lo, hi)``
    for a number in [lo, hi) (``hi=None``: >= lo; ``lo`` as ``(x,)``: > x) or
    ``(name, value, range)`` for an integer in the range."""
    bad = []
    for rule in rules:
        name, value = rule[:2]
        if len(rule) == 3:
            r = rule[2]
            ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)) \
                and value in r
            what = f"an integer in {r.start}..{r.stop - 1}"
        else:
            lo, hi = rule[2:]
            strict = isinstance(lo, tuple)
            lo = lo[0] if strict else lo
            ok = (isinstance(value, (int, float, np.integer, np.floating))
                  and not isinstance(value, (bool, np.bool_)) and bool(np.isfinite(value))
                  and (value > lo if strict else value >= lo) and (hi is None or value < hi))
            what = (f"a number {'>' if strict else '>='} {lo:g}" if hi is None
                    else f"a number in {'(' if strict else '['}{lo:g}, {hi:g})")
        if not ok:
            bad.append(f"{name} must be {what}, got {value!r}")
    if bad:
        raise ValueError(f"{where}: " + "; ".join(bad))
