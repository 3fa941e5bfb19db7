"""The ``ip`` controller: each hour, an AC optimal power flow solved by IPOPT (interior point).

Every hour and scenario the controller solves the hour's term of paper Eq.
(optimization_obj) subject to Eqs. (cons_active_power_balance) to
(cons_branch_flow) as one smooth nonlinear program, with IPOPT through
cyipopt, and returns each unit's solved ``p`` and the solved voltage at its
bus as the unit's ``v`` setpoint (the twin's PV bus then holds it).

- :mod:`twin.controllers.ip.config`: the options (:class:`IPConfig`), margins and
  the import of cyipopt;
- :mod:`twin.controllers.ip.structure`: what one network's problem keeps from hour
  to hour: the named blocks of variables, rows and nonzeros;
- :mod:`twin.controllers.ip.hour`: one hour's bounds, coefficients and lines;
- :mod:`twin.controllers.ip.problem`: :class:`HourNLP`, IPOPT's callbacks;
- :mod:`twin.controllers.ip.controller`: :class:`InteriorPointController`, the
  commitment, the solves and the fallback.

The formulation, the derivatives, the starting points, the fallback and the
measurements behind the options are in ``docs/ip.md``.
"""

from twin.controllers.ip.config import INSTALL_HINT, IPConfig
from twin.controllers.ip.controller import InteriorPointController
from twin.controllers.ip.problem import HourNLP

__all__ = ["InteriorPointController", "HourNLP", "INSTALL_HINT", "IPConfig"]
