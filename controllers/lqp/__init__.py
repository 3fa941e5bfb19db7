"""The ``lqp`` controller: linearised DistFlow (LinDistFlow) of the radial feeder, solved by HiGHS.

Each hour and scenario it solves one convex programme over every unit's
active and reactive power and every bus voltage, on a linear model of the
feeder (Baran & Wu's DistFlow with the losses held constant, the balances of
paper Eqs. cons_active_power_balance and cons_reactive_power_balance bus by
bus), minimising a piecewise-linear form of Eq. (optimization_obj) under the
limits of Eqs. (cons_load_voltage) to (cons_branch_flow), and sends the
optimum's active powers and the voltages at the units' buses as the setpoints
``[p, v]`` (Eq. action).

- :mod:`twin.controllers.lqp.config`: the options (:class:`LQPConfig`), constants
  and the import of HiGHS;
- :mod:`twin.controllers.lqp.feeder`: the tree, its branches, shunts and units,
  once per network;
- :mod:`twin.controllers.lqp.programme`: the LP's named column and row blocks, its
  matrix and fixed bounds, and what each hour changes;
- :mod:`twin.controllers.lqp.controller`: :class:`LinDistFlowController`, the
  passes, the HiGHS bases and the setpoints.

The model, the objective term by term, the constraints, the solver and the
measurements behind the defaults are in ``docs/lqp.md``.
"""

from twin.controllers.lqp.config import LQPConfig
from twin.controllers.lqp.controller import LinDistFlowController

__all__ = ["LinDistFlowController", "LQPConfig"]
