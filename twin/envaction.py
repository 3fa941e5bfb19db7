"""What the learning environment's action sets: :class:`ExternalController`, the controller
:class:`twin.env.TwinEnv` builds its twin with, which acts with the normalised action it is handed.

How an action in [-1, 1]^(2 n_gen) maps onto the units is in :mod:`twin.env`'s docstring
(Action); :meth:`ExternalController.normalise` is the inverse map.
"""

from __future__ import annotations

import numpy as np

from twin.control import Action, Controller, Observation
from twin.nominal import NominalController
from twin.reactive import q_window, v_setpoints
from twin.sensitivity import Corrector, Limits

__all__ = ["ACTION_MODES", "check_action_mode", "ExternalController"]


ACTION_MODES = ("q", "v")
"""What the second n_gen action entries set: each unit's reactive output, or its voltage."""


def check_action_mode(mode: str) -> str:
    if mode not in ACTION_MODES:
        raise ValueError(f"action_mode must be one of {', '.join(map(repr, ACTION_MODES))}, "
                         f"got {mode!r}")
    return mode


class ExternalController(Controller):
    """The environment's controller: acts with the normalised action it was given.

    ``pending`` is the (B, 2 n_gen) action in [-1, 1] for the coming hour; with
    none pending it acts as ``nominal`` (the history before an episode).
    ``action_mode`` says what the second half of the entries sets (module docstring).
    """

    alias = "external"
    _corrector: Corrector | None

    def __init__(self, net, *, reserve_margin: float = 0.1, action_mode: str = "q",
                 correction=None) -> None:
        super().__init__(net)
        self.nominal = NominalController(net, reserve_margin=reserve_margin)
        self.action_mode = check_action_mode(action_mode)
        if correction is not None and self.action_mode != "q":
            raise ValueError("the correction step works on q actions (action_mode 'q')")
        self.correction = correction
        self.pending: np.ndarray | None = None
        self.nominal_log: list[np.ndarray] = []
        """The normalised actions (B, 2 n_gen) ``nominal`` took in the hours without one pending
        (in q mode its q entries are NaN: ``nominal`` sets voltages, its q is the grid's)."""
        self.last_q_mvar: np.ndarray | None = None
        """(B, n_gen) in q mode, the reactive output the last action asked of each unit."""

    @property
    def correction(self) -> Limits | None:
        """:class:`twin.sensitivity.Limits` of the correction step every q action goes
        through (:func:`twin.sensitivity.correct`), or None: the action as it is."""
        return self._corrector.limits if self._corrector is not None else None

    @correction.setter
    def correction(self, limits: Limits | None) -> None:
        # checked here, once, not in every hour's step
        self._corrector = None if limits is None else Corrector(limits)

    def normalise(self, obs: Observation, action: Action, q_mvar: np.ndarray | None = None
                  ) -> np.ndarray:
        """The inverse map: ``action``'s p and, by mode, v or q (``q_mvar``, the units' reactive
        output, held against each unit's window at ``action.p_mw``; NaN if not given) as entries
        in [-1, 1]. NaN where a window is a point, as a renewable unit's with nothing
        available: any action gives that output."""
        gens = self.net.gens
        p = np.asarray(action.p_mw, float)
        width_p = obs.p_hi_mw - obs.p_lo_mw
        with np.errstate(invalid="ignore", divide="ignore"):
            a_p = np.where(width_p > 1e-9, 2.0 * (p - obs.p_lo_mw) / width_p - 1.0, np.nan)
            if self.action_mode == "v":
                width = np.broadcast_to(gens.vm_max_pu - gens.vm_min_pu, width_p.shape)
                a_2 = np.where(width > 1e-9, 2.0 * (action.vm_pu - gens.vm_min_pu) / width - 1.0,
                               np.nan)
            elif q_mvar is None:
                a_2 = np.full_like(a_p, np.nan)
            else:
                lo, hi = q_window(self.net, p)
                a_2 = np.where(hi - lo > 1e-9, 2.0 * (np.asarray(q_mvar, float) - lo)
                               / (hi - lo) - 1.0, np.nan)
        return np.clip(np.concatenate([a_p, a_2], axis=-1), -1.0, 1.0)

    def act(self, obs: Observation) -> Action:
        base = self.nominal.act(obs)
        if self.pending is None:
            self.nominal_log.append(self.normalise(obs, base))
            return base
        return self.from_normalised(obs, self.pending, base.commit)

    def from_normalised(self, obs: Observation, a: np.ndarray, commit: np.ndarray | None
                        ) -> Action:
        """The setpoints of the normalised action ``a`` (B, 2 n_gen) for this hour."""
        a = np.clip(np.asarray(a, dtype=float), -1.0, 1.0)
        g = self.net.n_gen
        gens = self.net.gens
        u_p, u_2 = (a[:, :g] + 1.0) / 2.0, (a[:, g:] + 1.0) / 2.0
        p = obs.p_lo_mw + u_p * (obs.p_hi_mw - obs.p_lo_mw)
        if self.action_mode == "v":
            v = gens.vm_min_pu + u_2 * (gens.vm_max_pu - gens.vm_min_pu)
            return Action(p_mw=p, vm_pu=v, commit=commit)
        p_out, on = self.model.unit_output(obs, p, commit)
        lo, hi = q_window(self.net, p_out)
        q = lo + u_2 * (hi - lo)
        if self._corrector is not None:
            fixed = self._corrector(self.model, obs, p, q, commit, units=(p_out, on),
                                    window=(lo, hi))
            self.last_q_mvar = fixed.q_mvar
            return Action(p_mw=fixed.p_mw, vm_pu=fixed.vm_pu, commit=commit)
        held = v_setpoints(self.model, obs, p, q, commit, units=(p_out, on))
        self.last_q_mvar = held.q_mvar
        return Action(p_mw=p, vm_pu=held.vm_pu, commit=commit)
