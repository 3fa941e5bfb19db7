"""The result of a power flow: the solved voltages and everything derived from them.

:class:`PowerFlowResult` holds what the solve computed (complex voltages, the
convergence record, the operating point it was given); branch flows, losses,
slack and unit reactive power are derived from those on first access. A
single solve's arrays have no batch axis; a batched result's have a leading
axis B, and ``result[b]`` is row b as a single result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Iterable

import numpy as np

from twin.arrays import owned, row_sum
from twin.grid import _radial
from twin.grid._derived import _flow_rows, _outside, _unit_rows
from twin.grid.network import Network

STATUS_NAMES = {_radial.CONVERGED: "converged", _radial.MAX_ITER: "max_iter",
                _radial.SINGULAR: "singular", _radial.DIVERGED: "diverged"}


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
        return self._out(_vm_violation(self.net, np.abs(self._v)))

    # -- branches ---------------------------------------------------------------
    @cached_property
    def _s_branch(self) -> tuple[np.ndarray, np.ndarray]:
        return _branch_powers(self.net, self._v)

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
        return self._out(100.0 * _s_larger_end(*self._s_branch) / self.net.rate_mva)

    @property
    def branch_overload(self):
        return self._out(_s_larger_end(*self._s_branch) > self.net._rate_limit_mva)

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
        return self._out(row_sum((sf + st).real))

    @property
    def q_loss_mvar(self):
        """Reactive losses of all branches, MVAr (Eq. reactive_power_loss, charging included)."""
        sf, st = self._s_branch
        return self._out(row_sum((sf + st).imag))

    @property
    def p_shunt_mw(self):
        vm2 = np.abs(self._v) ** 2
        return self._out(row_sum(vm2 * self.net.gs_mw))

    @property
    def balance_error_mw(self):
        """slack + generation - load - losses - shunt consumption (Eq. cons_active_power_balance)."""
        k = self.net.slack
        slack_p = self._s_inj[:, k].real + self._p_load[:, k]
        sf, st = self._s_branch
        return self._out(_balance_error(self, slack_p, row_sum((sf + st).real),
                                        np.abs(self._v)))

    # -- generators -------------------------------------------------------------
    @cached_property
    def _gen_q(self) -> np.ndarray:
        """Reactive output of every unit (B, n_gen): set for PQ units, solved for PV units.

        Where several voltage-controlling units share a bus, each takes its lower
        limit plus a share of the rest in proportion to its reactive range
        (MATPOWER's and pandapower's rule); equal shares where a range is not finite.
        """
        net = self.net
        if not net._shared_gen_buses:
            b = net.gens.bus
            return _gen_q_alone(self, self._s_inj.imag[:, b], self._q_load[:, b])
        cg = net._gen_incidence
        gens = net.gens
        pv = self._gen_pv
        q_fixed = self._gen_q_set * (self._gen_on & ~pv)
        span = gens.q_max_mvar - gens.q_min_mvar
        finite = net._gen_q_span_finite
        q_min = np.where(pv, gens.q_min_mvar if finite else 0.0, 0.0)
        q_bus = self._s_inj.imag + self._q_load - q_fixed @ cg  # to be shared by PV units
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
        return self._out(_gen_q_violation(self, self._gen_q))

    # -- the grid's outputs in one pass ----------------------------------------------
    def derive(self, names: Iterable[str], keys: Iterable[str] | None = None
               ) -> dict[str, np.ndarray]:
        """The attributes ``names`` (batched results), each as its property gives it, bit for
        bit, computed in one pass: what two of them share (the voltage magnitudes, the
        branch flows, the injections at the slack and the units' buses) is computed once, and
        only what ``names`` need. An attribute outside the grid's ports (:data:`DERIVED`) is
        read through its property. ``keys``: what the returned dict calls each of ``names``,
        in their order (default: the names themselves)."""
        if not self.batched:
            raise ValueError("derive() is for a batched result; a single one has its properties")
        names = tuple(names)
        return _derive(self, names, names if keys is None else tuple(keys))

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


# -- the derived quantities, each written once: the properties and derive() both run these ----
def _vm_violation(net: Network, vm: np.ndarray) -> np.ndarray:
    low, high = net._vm_limits_pu                 # the slack's are -inf and inf: never outside
    return (vm < low) | (vm > high)


def _branch_powers(net: Network, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Complex power into each branch at its from and its to end, MVA (B, n_branch) each."""
    yff, yft, ytf, ytt = net.branch_admittance
    vf = v[:, net.f_bus]
    vt = v[:, net.t_bus]
    sf = vf * np.conj(yff * vf + yft * vt) * net.base_mva
    st = vt * np.conj(ytf * vf + ytt * vt) * net.base_mva
    return sf, st


def _s_larger_end(sf: np.ndarray, st: np.ndarray) -> np.ndarray:
    return np.maximum(np.abs(sf), np.abs(st))


def _balance_error(res: PowerFlowResult, slack_p: np.ndarray, p_loss: np.ndarray,
                   vm: np.ndarray) -> np.ndarray:
    err = slack_p + row_sum(res._gen_p) - row_sum(res._p_load) - p_loss
    if res.net._has_shunt_conductance:
        # without one the shunts' sum is +0.0 and subtracting it changes no bit: skipped
        err = err - row_sum(vm ** 2 * res.net.gs_mw)
    return err


def _gen_q_alone(res: PowerFlowResult, q_inj: np.ndarray, q_load: np.ndarray) -> np.ndarray:
    """Every unit's reactive output where each is alone at its bus, from the reactive
    injection ``q_inj`` and load ``q_load`` at the units' buses (B, n_gen): the sharing rule
    of :attr:`PowerFlowResult._gen_q` with shares of 1 (the incidence products pick the unit's
    own bus), the same arithmetic in the same order on the units' columns, so the same bits."""
    q_fixed, q_min, q_set, pv_1 = _q_terms(res)
    rest = (q_inj + q_load) - q_fixed - q_min
    return q_set + pv_1 * rest


def _q_terms(res: PowerFlowResult) -> tuple[np.ndarray, ...]:
    """The terms of :func:`_gen_q_alone` that do not depend on the solved state: the fixed q
    of PQ units, the lower limits of PV units, their sum and the PV units' weights; kept per
    network for each pattern of units in service and setpoints (the same hour after hour
    until a unit is committed, trips or is repaired)."""
    net, pv, on, q_set_mvar = res.net, res._gen_pv, res._gen_on, res._gen_q_set
    key = (pv.shape, pv.tobytes(), on.tobytes(), q_set_mvar.tobytes())
    kept = net._q_terms_kept
    got = kept.get(key)
    if got is None:
        q_fixed = q_set_mvar * (on & ~pv)
        q_min = np.where(pv, net.gens.q_min_mvar if net._gen_q_span_finite else 0.0, 0.0)
        # C order whatever the inputs' (one argument type of the compiled pass, _unit_rows)
        got = tuple(np.ascontiguousarray(a) for a in (q_fixed, q_min, q_fixed + q_min,
                                                      np.where(pv, 1.0, 0.0)))
        for a in got:
            a.setflags(write=False)
        if len(kept) > 64:                   # a bound: any pattern of units may come
            kept.clear()
        kept[key] = got
    return got


def _unit_part(res: PowerFlowResult, s_rows: np.ndarray, p_loss: np.ndarray | None
               ) -> tuple[np.ndarray, ...]:
    """The units' and the slack's results where each unit is alone at its bus, from
    ``s_rows`` (the injections at the slack, then at each unit's bus; (B, 1 + n_gen)) and the
    losses ``p_loss`` (None: not asked for; the balance is then meaningless), in one compiled
    pass (:func:`twin.grid._derived._unit_rows`), the same bits: :func:`_gen_q_alone`, :func:`_gen_q_violation`,
    the slack's active and reactive power and :func:`_balance_error` without shunts."""
    net = res.net
    q_fixed, q_min, q_set, pv_1 = _q_terms(res)
    bus, s_max_sq, q_lo, q_hi = net._unit_pass
    b = s_rows.shape[0]
    return _unit_rows(np.ascontiguousarray(s_rows),   # (a batch's voltages may come in F order)
                      owned(res._p_load, np.float64), owned(res._q_load, np.float64), bus,
                      net.slack, q_fixed, q_min, q_set, pv_1, owned(res._gen_p, np.float64),
                      owned(res._gen_on, np.bool_), s_max_sq, q_lo, q_hi,
                      np.zeros(b) if p_loss is None else p_loss)


def _gen_q_violation(res: PowerFlowResult, q: np.ndarray) -> np.ndarray:
    lo, hi = res.net.gens.q_limits_mvar(res._gen_p)
    return ((q < lo - 1e-6) | (q > hi + 1e-6)) & res._gen_on


DERIVED = frozenset({"vm_pu", "va_rad", "converged", "n_iter", "p_loss_mw", "q_loss_mvar",
                     "slack_p_mw", "slack_q_mvar", "balance_error_mw", "gen_p_mw", "gen_q_mvar",
                     "gen_q_violation", "vm_violation", "p_from_mw", "q_from_mvar",
                     "loading_percent", "branch_overload"})
"""The attributes :meth:`PowerFlowResult.derive` computes in its pass (the grid's ports)."""

_NEEDS_VM = {"vm_pu", "vm_violation", "balance_error_mw"}
_NEEDS_BRANCH = {"p_from_mw", "q_from_mvar", "loading_percent", "branch_overload",
                 "p_loss_mw", "q_loss_mvar", "balance_error_mw"}
_NEEDS_LOSS = {"p_loss_mw", "q_loss_mvar", "balance_error_mw"}
_NEEDS_LARGER_END = {"loading_percent", "branch_overload"}
_NEEDS_INJ = {"slack_p_mw", "slack_q_mvar", "balance_error_mw", "gen_q_mvar", "gen_q_violation"}


def _derive(res: PowerFlowResult, names: tuple[str, ...], keys: tuple[str, ...]
            ) -> dict[str, np.ndarray]:
    net, v = res.net, res._v
    want = set(names)
    got: dict[str, np.ndarray] = {}
    k = net.slack
    if want & _NEEDS_VM:
        got["vm_pu"] = vm = np.abs(v)
    if want & _NEEDS_BRANCH:
        sf, st = _branch_powers(net, v)
        got["p_from_mw"], got["q_from_mvar"] = sf.real, sf.imag
        if want & (_NEEDS_LARGER_END | _NEEDS_LOSS):
            # the magnitudes are complex arithmetic (numpy's); the rest is real, compiled
            # (the larger end's included: np.maximum's choice)
            rate, limit = net._branch_limits
            c = np.ascontiguousarray          # (a batch's voltages may come in F order)
            (got["loading_percent"], got["branch_overload"], got["p_loss_mw"],
             got["q_loss_mvar"]) = _flow_rows(c(sf), c(st), c(np.abs(sf)), c(np.abs(st)),
                                              rate, limit)
    if want & _NEEDS_INJ:
        if net._shared_gen_buses:
            s_slack = res._s_inj[:, k]
            got["gen_q_mvar"] = q = res._gen_q
            got["slack_p_mw"] = slack_p = s_slack.real + res._p_load[:, k]
            got["slack_q_mvar"] = s_slack.imag + res._q_load[:, k]
            if "gen_q_violation" in want:
                got["gen_q_violation"] = _gen_q_violation(res, q)
            if "balance_error_mw" in want:
                got["balance_error_mw"] = _balance_error(res, slack_p, got["p_loss_mw"], vm)
        else:
            # the injections at the slack and the units' buses alone: the admittance matrix's
            # rows of those buses give each the sum of the full product's row, in its order
            rows, y_rows = net._injection_rows
            s_rows = v[:, rows] * np.conj((y_rows @ v.T).T) * net.base_mva
            (got["gen_q_mvar"], got["gen_q_violation"], got["slack_p_mw"],
             got["slack_q_mvar"], balance) = _unit_part(res, s_rows, got.get("p_loss_mw"))
            if "balance_error_mw" in want:
                got["balance_error_mw"] = (balance if not net._has_shunt_conductance else
                                           _balance_error(res, got["slack_p_mw"],
                                                          got["p_loss_mw"], vm))
    if "vm_violation" in want:
        low, high = net._vm_limits_pu
        got["vm_violation"] = _outside(np.ascontiguousarray(vm), low, high)
    if "va_rad" in want:
        got["va_rad"] = np.arctan2(v.imag, v.real)         # np.angle's arithmetic, without its checks
    if "converged" in want:
        got["converged"] = res._status == _radial.CONVERGED
    got["n_iter"] = res._iters
    got["gen_p_mw"] = res._gen_p
    if len(keys) != len(names):
        raise ValueError(f"derive(): {len(keys)} keys for {len(names)} names")
    return {k: got[n] if n in DERIVED else getattr(res, n) for k, n in zip(keys, names)}
