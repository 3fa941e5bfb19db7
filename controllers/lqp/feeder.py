"""The radial feeder as the ``lqp`` model sees it: the tree, its branches, shunts and units.

:class:`Feeder` holds, once per network, the data of Baran & Wu's DistFlow
equations of the tree rooted at the substation (paper Eqs.
cons_active_power_balance and cons_reactive_power_balance bus by bus, and the
voltage drop along each branch): per non-slack bus ``c`` the equivalent series
impedance of the branches to its parent, the taps that scale U, the line
charging at both ends and the rating of the group (Eq. cons_branch_flow); the
shunts; the units' buses, their voltage limits (Eqs. cons_gen_voltage_*) and
how the units holding one bus share its reactive power as the twin does. It
also gives the series losses that the loss correction holds constant (Eqs.
active_power_loss, reactive_power_loss). See ``docs/lqp.md``, *The model*.
"""

from __future__ import annotations

import numpy as np

from twin.controllers.lqp.config import INF
from twin.grid import Network


class Feeder:
    """Per non-slack bus in tree order (``child``): the branch to its parent, in p.u.

    ``r_eq``, ``x_eq``: the parallel group's series impedance; ``a_c``,
    ``a_u``: the factors ``1/t^2`` of U on the child and parent side (a tap);
    ``tau_c``, ``tau_u``: the complex taps of the series element; ``bch_u``,
    ``bch_c``: line charging at the two ends; ``g_loss``, ``b_loss``: series
    losses per unit of ``|dV|^2``; ``rate_eq``: the group's rating.
    """

    def __init__(self, net: Network) -> None:
        topo = net.topology
        n, slack = net.n_bus, net.slack
        self.net = net
        self.base = base = float(net.base_mva)
        self.child = np.array([int(i) for i in topo.order if int(i) != slack], dtype=np.int64)
        m = self.child.size
        self.pos = np.full(n, -1, dtype=np.int64)
        self.pos[self.child] = np.arange(m)
        self.parent = np.asarray(topo.parent, dtype=np.int64)
        self.r_eq, self.x_eq = np.zeros(m), np.zeros(m)
        self.a_c, self.a_u = np.ones(m), np.ones(m)
        self.rate_eq = np.full(m, INF)
        self.g_loss, self.b_loss = np.zeros(m), np.zeros(m)
        self.bch_u, self.bch_c = np.zeros(m), np.zeros(m)   # line charging at the two ends
        self.tau_u = np.ones(m, dtype=complex)   # series element between V_u/tau_u, V_c/tau_c
        self.tau_c = np.ones(m, dtype=complex)
        for i, c in enumerate(self.child):
            self._branch_group(i, c, list(topo.parent_branches[c]))
        on = np.flatnonzero(net.in_service)
        # line charging (b/2 at each end, 1/t^2 on the from side) and shunts, p.u. per unit U
        charge = np.zeros(n)
        np.add.at(charge, net.f_bus[on], 0.5 * net.b_pu[on] / net.tap[on] ** 2)
        np.add.at(charge, net.t_bus[on], 0.5 * net.b_pu[on])
        self.q_per_u = net.bs_mvar / base + charge
        self.p_per_u = net.gs_mw / base
        self._units(net)

    def _branch_group(self, i: int, c: int, ks: list[int]) -> None:
        """The branches ``ks`` between bus ``c`` and its parent, as one equivalent branch."""
        net = self.net
        y = 1.0 / (net.r_pu[ks] + 1j * net.x_pu[ks])
        y_eq = y.sum()
        z_eq = 1.0 / y_eq
        self.r_eq[i], self.x_eq[i] = z_eq.real, z_eq.imag
        # series losses of the parallel group per unit of |dV|^2: sum r |y|^2, sum x |y|^2
        self.g_loss[i] = float(np.sum(net.r_pu[ks] * np.abs(y) ** 2))
        self.b_loss[i] = float(np.sum(net.x_pu[ks] * np.abs(y) ** 2))
        k0 = ks[0]
        tap = net.tap[k0] * np.exp(1j * net.shift_rad[k0])
        if int(net.f_bus[k0]) == int(self.parent[c]):
            self.a_u[i], self.tau_u[i] = 1.0 / net.tap[k0] ** 2, tap
        else:
            self.a_c[i], self.tau_c[i] = 1.0 / net.tap[k0] ** 2, tap
        for k in ks:      # b/2 at each end (on the from side through the tap), at |V| = 1
            from_parent = int(net.f_bus[k]) == int(self.parent[c])
            b_f, b_t = 0.5 * net.b_pu[k] / net.tap[k] ** 2, 0.5 * net.b_pu[k]
            self.bch_u[i] += b_f if from_parent else b_t
            self.bch_c[i] += b_t if from_parent else b_f
        # parallel branches share the flow in proportion to their admittances
        self.rate_eq[i] = float(np.min(net.rate_mva[ks] * abs(y_eq) / np.abs(y))) / self.base

    def _units(self, net: Network) -> None:
        """The units' buses and kinds, voltage limits per bus, and the q-sharing pairs."""
        gens = net.gens
        n = net.n_bus
        kind = np.array(gens.kind)
        self.n_gen = net.n_gen
        self.gen_bus = np.asarray(gens.bus, dtype=np.int64)
        self.renewable = np.concatenate([np.flatnonzero(kind == "wind"),
                                         np.flatnonzero(kind == "pv")])
        self.renewable_all = np.flatnonzero(kind != "thermal")   # nominal's residual
        self.inverter = np.flatnonzero(np.isfinite(gens.s_max_mva))
        # voltage limits of the units of each bus (their intersection: one bus, one voltage)
        g_lo, g_hi = np.zeros(n), np.full(n, INF)
        np.maximum.at(g_lo, self.gen_bus, gens.vm_min_pu)
        np.minimum.at(g_hi, self.gen_bus, gens.vm_max_pu)
        ok = g_lo <= g_hi
        self.bus_vm_lo = np.where(ok, g_lo, 0.0)
        self.bus_vm_hi = np.where(ok, g_hi, INF)
        # q shared by the voltage-holding units of a bus as twin attributes it: each takes
        # q_min + (its range / the bus's total range) x the rest, i.e. (q - q_min) / range is
        # equal across them (equal q where some unit of the network has an unbounded range)
        span = gens.q_max_mvar - gens.q_min_mvar
        finite = bool(np.all(np.isfinite(span)))
        self.share_w = 1.0 / np.maximum(span, 1e-9) if finite else np.ones(self.n_gen)
        self.share_q0 = np.asarray(gens.q_min_mvar, float) if finite else np.zeros(self.n_gen)
        pairs = []
        self.units_at_shared_bus = []
        for bus in np.unique(self.gen_bus):
            at = np.flatnonzero(self.gen_bus == bus)
            if at.size > 1:
                self.units_at_shared_bus.append(at)
            pairs += [(int(at[i]), int(at[k])) for i in range(at.size)
                      for k in range(i + 1, at.size)]
        self.share_pairs = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        self.share_row_of = {pr: j for j, pr in enumerate(pairs)}

    def losses_at_voltages(self, v: np.ndarray):
        """Series losses ``(L^P, L^Q, D)`` of every branch at complex bus voltages ``v``, p.u."""
        dv = v[self.parent[self.child]] / self.tau_u - v[self.child] / self.tau_c
        dv2 = np.abs(dv) ** 2
        return dv2 * self.g_loss, dv2 * self.b_loss, dv2

    def losses_at_flows(self, pf: np.ndarray, qf: np.ndarray, u: np.ndarray):
        """Series losses at the flows into each child ``(pf, qf)`` and squared voltages ``u``:
        ``l = (P^2 + Q^2) / U`` at the sending end, p.u."""
        u_send = self.a_u * u[self.parent[self.child]]
        dv2 = (self.r_eq ** 2 + self.x_eq ** 2) * (pf ** 2 + qf ** 2) / np.maximum(u_send, 0.25)
        return dv2 * self.g_loss, dv2 * self.b_loss, dv2
