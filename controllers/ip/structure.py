"""What the ``ip`` problem of one network keeps from hour to hour: index maps, layouts, sparsity.

:class:`Structure` names the blocks of the decision vector and of the
constraint vector (:mod:`twin.controllers.layout`), and computes once the sparsity
of the constraint Jacobian and of the Lagrangian's Hessian, both as named
blocks of nonzeros, so that :mod:`twin.controllers.ip.problem` fills values by
name. The rows are the balances of Eqs. (cons_active_power_balance) and
(cons_reactive_power_balance), the J_vol epigraph of Eq.
(voltage_flcutuation_editor_comment2), the branch ratings of Eq.
(cons_branch_flow) and the capability circles of Eqs.
(cons_gen_reactive_power_*); the epigraph lines of the mismatch costs, Eqs.
(wind_reserve_cost)-(solar-penalty-cost), change with the hour and follow
(:class:`twin.controllers.ip.hour.HourData`). ``docs/ip.md`` has the derivations.
"""

from __future__ import annotations

import numpy as np

from twin.controllers.layout import Layout, SparsePattern
from twin.grid import Network


class Structure:
    """The layouts and sparsity structures of one network's hour problem.

    Variables (``var``): ``va``, ``vm`` (non-slack buses), ``p`` (every unit),
    ``q`` (the reactive output of each generator bus's holding units,
    together), ``t`` (the mismatch-cost epigraph of each renewable unit),
    ``z`` (J_vol); elastic problems add ``ev`` (non-slack buses), ``eb``
    (rated branches), ``ec`` (inverter units), ``eq`` (generator buses).

    Rows (``con``, the rows every hour has): ``p_bal``, ``q_bal`` (non-slack
    buses), ``vol`` (``z^2 >= sum (1 - vm)^2 + eps``), ``br_from``, ``br_to``
    (rated branches), ``circle`` (inverter units); elastic: ``v_hi``,
    ``v_lo`` (load voltage above and below), ``q_hi``, ``q_lo`` (bus q above
    and below). The hour appends ``lines``.

    ``jac`` and ``hess`` are the layouts of the nonzeros: a block per kind of
    derivative (``p_va`` is dP/dva, ``br_from_eb`` the elastic slack of a
    branch row), in the order of ``jac_rows``/``jac_cols`` and of the
    Hessian contributions that :attr:`h_inv` sums into unique cells.
    """

    def __init__(self, net: Network, model, n_quantiles: int, *, elastic: bool = False) -> None:
        self.net, self.elastic = net, elastic
        self.base = float(net.base_mva)
        n, slack = net.n_bus, net.slack
        gens = net.gens
        self.n_gen = g = net.n_gen
        self.ns = ns = np.setdiff1d(np.arange(n), [slack])
        nn = ns.size
        pos = np.full(n, -1, dtype=np.int64)
        pos[ns] = np.arange(nn)
        self.pos = pos
        self.gbus, self.gb_of = np.unique(gens.bus, return_inverse=True)
        n_gb = self.gbus.size
        self.th = model.index["thermal"]
        self.ren = model.index["renewable"]
        n_r = self.ren.size
        self.q_n = int(n_quantiles)
        self.inv = np.flatnonzero(np.isfinite(gens.s_max_mva))
        n_i = self.inv.size
        self.br = np.flatnonzero(net.in_service & np.isfinite(net.rate_mva))
        n_br = self.br.size

        var = [("va", nn), ("vm", nn), ("p", g), ("q", n_gb), ("t", n_r), ("z", 1)]
        con = [("p_bal", nn), ("q_bal", nn), ("vol", 1), ("br_from", n_br), ("br_to", n_br),
               ("circle", n_i)]
        if elastic:
            var += [("ev", nn), ("eb", n_br), ("ec", n_i), ("eq", n_gb)]
            con += [("v_hi", nn), ("v_lo", nn), ("q_hi", n_gb), ("q_lo", n_gb)]
        self.var, self.con = Layout(*var), Layout(*con)
        # a bus's column of va / vm, -1 at the slack (its voltage is a constant)
        self.col_va = np.where(pos >= 0, self.var.va.at(pos), -1)
        self.col_vm = np.where(pos >= 0, self.var.vm.at(pos), -1)

        index = self._ybus_pattern(net)
        self._branches(net, index)
        # load buses of J_vol: a variable vm each (the slack, if listed, is a constant)
        load = np.asarray(model.load_bus, dtype=np.int64)
        self.load_var = self.col_vm[load[pos[load] >= 0]]
        self.vol_const = float((1.0 - net.slack_vm_pu) ** 2 * np.sum(pos[load] < 0))
        self._jacobian_pattern()
        self._hessian_pattern()

        # the objective's weights, Eq. (optimization_obj)
        self.c_vol = model.w_vol / max(model.n_load, 1)
        self.c_rer = model.w_rer / max(n_r, 1)
        self.c_gen = model.w_gen / max(self.th.size + n_r, 1)

    def _ybus_pattern(self, net: Network) -> dict[tuple[int, int], int]:
        """Ybus' pattern with the diagonal, as bus pairs (pr, pc); returns pair -> position."""
        y = net.ybus.tocsr()
        y.sum_duplicates()
        ycoo = y.tocoo()
        keep = (ycoo.data != 0) | (ycoo.row == ycoo.col)
        pairs = set(zip(ycoo.row[keep].tolist(), ycoo.col[keep].tolist()))
        pairs |= {(i, i) for i in range(net.n_bus)}
        pr, pc = (np.array(v, dtype=np.int64) for v in zip(*sorted(pairs)))
        self.ybus = y
        self.pr, self.pc = pr, pc
        self.py = np.asarray(y[pr, pc]).ravel().astype(complex)
        self.pdiag = pr == pc
        index = {(int(a), int(b)): k for k, (a, b) in enumerate(zip(pr, pc))}
        self.ptr = np.array([index[(int(b), int(a))] for a, b in zip(pr, pc)], dtype=np.int64)
        """The position of each pair's transpose (C = N + N^H in the Hessian)."""
        self.n_pair = pr.size
        return index

    def _branches(self, net: Network, index: dict[tuple[int, int], int]) -> None:
        """The rated branches' admittances, rating scale and Ybus pairs of their four terms."""
        yff, yft, ytf, ytt = net.branch_admittance
        br = self.br
        self.f, self.t = net.f_bus[br], net.t_bus[br]
        self.yff, self.yft, self.ytf, self.ytt = yff[br], yft[br], ytf[br], ytt[br]
        self.k_br = self.base ** 2 / net.rate_mva[br] ** 2
        self.kff = np.array([index[(int(a), int(a))] for a in self.f], dtype=np.int64)
        self.kft = np.array([index[(int(a), int(b))] for a, b in zip(self.f, self.t)],
                            dtype=np.int64)
        self.ktf = np.array([index[(int(b), int(a))] for a, b in zip(self.f, self.t)],
                            dtype=np.int64)
        self.ktt = np.array([index[(int(b), int(b))] for b in self.t], dtype=np.int64)
        # branch rows act on (va_f, va_t, vm_f, vm_t); the slack's columns are dropped
        self.c4 = np.stack([self.col_va[self.f], self.col_va[self.t], self.col_vm[self.f],
                            self.col_vm[self.t]], axis=1)
        self.b4_ok = self.c4 >= 0

    def _jacobian_pattern(self) -> None:
        """The constraint Jacobian's nonzeros of the rows every hour has (no cell twice)."""
        net, gens, var, con = self.net, self.net.gens, self.var, self.con
        pr, pc, pos = self.pr, self.pc, self.pos
        jac = SparsePattern()
        sel = (pr != net.slack) & (pc != net.slack)
        self.j_sel = np.flatnonzero(sel)
        jr, jc = pos[pr[sel]], pos[pc[sel]]
        jac.add("p_va", con.p_bal.at(jr), var.va.at(jc))
        jac.add("p_vm", con.p_bal.at(jr), var.vm.at(jc))
        jac.add("q_va", con.q_bal.at(jr), var.va.at(jc))
        jac.add("q_vm", con.q_bal.at(jr), var.vm.at(jc))
        ig = np.flatnonzero(pos[gens.bus] >= 0)          # generator injections: -1
        gb_ok = np.flatnonzero(pos[self.gbus] >= 0)
        jac.add("gen_p", con.p_bal.at(pos[gens.bus[ig]]), var.p.at(ig))
        jac.add("gen_q", con.q_bal.at(pos[self.gbus[gb_ok]]), var.q.at(gb_ok))
        jac.add("vol_vm", con.vol.start, self.load_var)   # z^2 >= sum (vm - 1)^2: 2 d, -2 z
        jac.add("vol_z", con.vol.start, var.z.start)
        n_br, n_i = self.br.size, self.inv.size
        for name in ("br_from", "br_to"):
            rr = np.broadcast_to(con[name].at(np.arange(n_br))[:, None], self.c4.shape)
            jac.add(name, rr[self.b4_ok], self.c4[self.b4_ok])
        ri = con.circle.at(np.arange(n_i))               # capability circles: (p_u, Q_b)
        jac.add("circle_p", ri, var.p.at(self.inv))
        jac.add("circle_q", ri, var.q.at(self.gb_of[self.inv]))
        if self.elastic:
            nbr, iv, ib = np.arange(n_br), np.arange(var.vm.size), np.arange(var.q.size)
            jac.add("br_from_eb", con.br_from.at(nbr), var.eb.at(nbr))
            jac.add("br_to_eb", con.br_to.at(nbr), var.eb.at(nbr))
            jac.add("circle_ec", con.circle.at(np.arange(n_i)), var.ec.at(np.arange(n_i)))
            for row in ("v_hi", "v_lo"):
                jac.add(f"{row}_vm", con[row].at(iv), var.vm.at(iv))
                jac.add(f"{row}_ev", con[row].at(iv), var.ev.at(iv))
            for row in ("q_hi", "q_lo"):
                jac.add(f"{row}_q", con[row].at(ib), var.q.at(ib))
                jac.add(f"{row}_eq", con[row].at(ib), var.eq.at(ib))
        self.jac = lay = jac.layout
        self.jac_rows, self.jac_cols = jac.rows, jac.cols
        # the constant entries; the others are computed at each point (or, q_hi_eq and
        # q_lo_eq, set each hour: the bus's q range)
        vals = np.zeros(lay.size)
        vals[lay.gen_p.slice] = vals[lay.gen_q.slice] = -1.0
        if self.elastic:
            for name in ("br_from_eb", "br_to_eb", "circle_ec", "v_hi_ev"):
                vals[lay[name].slice] = -1.0
            for name in ("v_hi_vm", "v_lo_vm", "v_lo_ev", "q_hi_q", "q_lo_q"):
                vals[lay[name].slice] = 1.0
        self.jac_fixed = vals

    def _hessian_pattern(self) -> None:
        """The Hessian's contributions, summed into unique lower-triangle cells by ``h_inv``."""
        var = self.var
        pr, pc, col_va, col_vm = self.pr, self.pc, self.col_va, self.col_vm
        hess = SparsePattern()
        sel = (pr != self.net.slack) & (pc != self.net.slack)
        low = sel & (pr >= pc)
        self.h_low = np.flatnonzero(low)
        self.h_all = np.flatnonzero(sel)
        hess.add("va_va", col_va[pr[low]], col_va[pc[low]])
        hess.add("vm_va", col_vm[pr[sel]], col_va[pc[sel]])
        hess.add("vm_vm", col_vm[pr[low]], col_vm[pc[low]])
        # branch Gauss-Newton blocks over (va_f, va_t, vm_f, vm_t)
        n_br = self.br.size
        a = np.broadcast_to(self.c4[:, :, None], (n_br, 4, 4))
        b = np.broadcast_to(self.c4[:, None, :], (n_br, 4, 4))
        eye = np.broadcast_to(np.eye(4, dtype=bool), (n_br, 4, 4))
        self.gn_mask = (a >= 0) & (b >= 0) & ((a > b) | eye)
        hess.add("branch_gn", a[self.gn_mask], b[self.gn_mask])
        # diagonals: the J_vol row (vm and z), fuel cost, capability circles
        for name, cols in (("vol_vm", self.load_var), ("vol_z", [var.z.start]),
                           ("fuel", var.p.at(self.th)), ("circle_p", var.p.at(self.inv)),
                           ("circle_q", var.q.at(self.gb_of[self.inv]))):
            hess.add(name, cols, cols)
        self.hess = hess.layout
        nx = var.size
        uniq, self.h_inv = np.unique(hess.rows * nx + hess.cols, return_inverse=True)
        self.hess_rows, self.hess_cols = uniq // nx, uniq % nx
        self.n_hess = uniq.size
