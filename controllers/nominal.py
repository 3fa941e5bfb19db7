"""The ``nominal`` controller, as the controllers package offers it.

It lives in :mod:`twin.nominal`: the twin itself needs it (the learning
environment's warm-up hours run it, :mod:`twin.env`), and twin builds on no
module of this package. The other built-in controllers take its commitment rule
from here.
"""

from twin.nominal import NominalController, commitment, residual_load

__all__ = ["NominalController", "commitment", "residual_load"]
