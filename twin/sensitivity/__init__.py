"""LinDistFlow sensitivities of a radial feeder, and the correction step that uses them to keep
an action inside the load-bus voltage band (Eq. cons_load_voltage), the branch ratings (Eq.
cons_branch_flow) and the units' q windows, with margins inside what Eq. reward_func penalises.

- :mod:`twin.sensitivity.lindistflow`: the sensitivities (:func:`sensitivities`, built once per
  network) and the operating point they are linearised around (:func:`state_of`);
- :mod:`twin.sensitivity.limits`: the margins an action keeps (:class:`Limits`) and the
  parameter checks;
- :mod:`twin.sensitivity.newton`: the projected Newton iterations of one pass;
- :mod:`twin.sensitivity.correction`: :func:`correct`, the step a policy's action goes through
  before it reaches the plant (:class:`Corrector`: the same, its parameters checked once), and :func:`optimise`, the passes it shares with ``qsens``.

The derivation and the reasoning behind the step: docs/sensitivity.md.
"""

from twin.sensitivity.correction import (Correction, Corrector, correct, observation_rows,
                                         optimise)
from twin.sensitivity.limits import Limits, check_params, inside
from twin.sensitivity.lindistflow import Sensitivities, State, rowmat, sensitivities, state_of
from twin.sensitivity.newton import Problem

__all__ = ["Sensitivities", "sensitivities", "Limits", "Correction", "Corrector", "correct",
           "optimise", "rowmat", "observation_rows", "state_of", "check_params", "State",
           "Problem", "inside"]
