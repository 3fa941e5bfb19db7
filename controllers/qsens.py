"""The ``qsens`` controller: reactive power by LinDistFlow sensitivities, held with margins.

Each hour, for all B scenarios at once:

1. Active power and thermal commitment are the ``nominal`` controller's
   (:class:`twin.controllers.nominal.NominalController`): renewables at their
   available power, thermal units on the residual load.
2. q: one AC power flow with every unit at q = 0 gives the operating point;
   a few projected Newton iterations on the feeder's LinDistFlow sensitivities
   (:mod:`twin.sensitivity`) then choose every unit's q inside its capability
   window shrunk by ``q_margin`` to bring the load-bus voltages toward 1.0 p.u.
   (Eq. voltage_flcutuation_editor_comment2), with the voltage band tightened by
   ``vm_margin_pu`` and the branch ratings by ``rating_margin`` as penalties.
   A renewable unit is curtailed only where a branch stays overloaded
   whatever the q.
3. One power flow of the result checks it (and gives the v setpoints that make
   every unit put out its q, :func:`twin.reactive.v_setpoints`); a scenario still
   outside the limits by half the margins gets one more pass, re-linearised there.

Why margins: this is the teacher the learning controller is cloned from, and a
teacher whose solutions sit on the limits (``lqp``) was measured to clone badly:
an imitation's small errors then cross them. Deterministic (no random draws); a
scenario's action does not depend on the others in the batch, bit for bit.
"""

from __future__ import annotations

import numpy as np

from twin.controllers.nominal import NominalController
from twin.control import Action, Controller, Observation
from twin.sensitivity import Limits, check_params, optimise, sensitivities

__all__ = ["ReactiveSensitivityController"]


class ReactiveSensitivityController(Controller):
    """Nominal p and commitment; q toward 1.0 p.u. by voltage sensitivities, with margins.

    Parameters
    ----------
    vm_margin_pu : float
        Tightening of the load-bus voltage band (default 0.005 p.u.).
    rating_margin : float
        Tightening of every branch rating, a share of it (default 0.03).
    q_margin : float
        Tightening of each unit's reactive window at each end, a share of its width
        (default 0.05).
    vm_weight : float
        Weight of ``sum (V - 1)^2 / N_L`` against the distance of each unit's q from 0
        in units of its window (weight ``q_weight``); default 1.0.
    q_weight : float
        Default 1e-5: q is nearly free, a tie-breaker toward using less of it (1e-4 left
        alpha_vol 1.3-1.5 times higher on 33-118 buses at the same SCORE; 1e-3 twice).
    rho : float
        Weight of the squared excess over the tightened limits, in units of the margins
        (default 100).
    curtail_weight : float
        Cost of curtailing a renewable unit by its whole available power (default 1.0; the
        reward loses e per unit of that ratio, Eq. reward_func), plus its square: far below
        ``rho``, so a unit is curtailed where a branch needs it, and only there.
    iterations : int
        Projected Newton iterations per pass (default 16; on 118 buses, 20 episodes, 8 gave
        0.1 % violated hours and a SCORE 0.03 % lower, 30 one 0.01 % higher).
    passes : int
        Passes at most (default 2); the second only for scenarios whose checked power flow
        is outside the limits by half the margins.
    reserve_margin : float
        Thermal commitment reserve, as ``nominal`` (default 0.1).
    """

    alias = "qsens"

    def __init__(self, net, *, vm_margin_pu: float = 0.005, rating_margin: float = 0.03,
                 q_margin: float = 0.05, vm_weight: float = 1.0, q_weight: float = 1e-5,
                 rho: float = 100.0, curtail_weight: float = 1.0, iterations: int = 16,
                 passes: int = 2, reserve_margin: float = 0.1) -> None:
        super().__init__(net)

        check_params("qsens", [
            ("vm_margin_pu", vm_margin_pu, 0.0, 0.05), ("rating_margin", rating_margin, 0.0, 0.5),
            ("q_margin", q_margin, 0.0, 0.5), ("vm_weight", vm_weight, 0.0, None),
            ("q_weight", q_weight, (0.0,), None), ("rho", rho, (0.0,), None),
            ("curtail_weight", curtail_weight, 0.0, None),
            ("iterations", iterations, range(1, 101)), ("passes", passes, range(1, 6)),
            ("reserve_margin", reserve_margin, 0.0, None)])
        if not net.topology.is_radial:
            raise ValueError(f"qsens: LinDistFlow sensitivities need a radial feeder; "
                             f"{net.name} has {len(net.topology.loops)} loop(s) of in-service "
                             "branches (open a branch of each loop, or use another controller)")
        self.limits = Limits(vm_margin_pu=float(vm_margin_pu), rating_margin=float(rating_margin),
                             q_margin=float(q_margin))
        self.vm_weight, self.q_weight = float(vm_weight), float(q_weight)
        self.rho, self.curtail_weight = float(rho), float(curtail_weight)
        self.iterations, self.passes = int(iterations), int(passes)
        self._nominal = NominalController(net, reserve_margin=float(reserve_margin))
        sensitivities(net)                     # built once, here rather than in the first hour
        self.last_q_mvar: np.ndarray | None = None
        """(B, n_gen) the reactive output chosen in the last hour (what a clone learns)."""

    def bind(self, model) -> None:
        super().bind(model)
        self._nominal.bind(model)

    def act(self, obs: Observation) -> Action:
        nominal = self._nominal.act(obs)
        zero = np.zeros_like(nominal.p_mw)
        out = optimise(self.model, obs, nominal.p_mw, zero, nominal.commit, self.limits,
                       w_vm=self.vm_weight, w_anchor=self.q_weight, q_ref_mvar=zero,
                       curtail=True, w_curtail=self.curtail_weight, rho=self.rho,
                       iterations=self.iterations, passes=self.passes, only_outside=False)
        self.last_q_mvar = out.q_mvar
        bad = np.flatnonzero(~np.asarray(out.setpoints.converged, bool))
        if bad.size:
            self.messages.append(f"scenarios {bad.tolist()}: the power flow of the chosen q "
                                 f"did not converge at hour {obs.t_h:g}; v = 1.0 p.u. there")
        return Action(p_mw=out.p_mw, vm_pu=out.vm_pu, commit=nominal.commit)
