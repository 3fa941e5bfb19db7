"""The ``ip`` controller's options and constants, and the one place IPOPT is imported.

:class:`IPConfig` is the controller's parameters, checked and frozen; its
:meth:`IPConfig.ipopt` are the options of every IPOPT solve. The
margins below keep the point IPOPT returns strictly inside the limits the
twin checks on its own power flow (see ``docs/ip.md``, *Formulation*).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from twin.control import ControllerUnavailable

INSTALL_HINT = ("install IPOPT and cyipopt: apt-get install coinor-libipopt-dev liblapack-dev "
                "libblas-dev libmumps-seq-dev pkg-config, then pip install cyipopt "
                "(or pip install -e \".[ip]\")")

INF = 1e20
"""IPOPT's infinity (anything >= 1e19 is unbounded)."""
EPS_VOL = 1e-12
"""Inside the square root of J_vol: differentiable at vm = 1, and 1e-6 at most off the twin's."""
VM_MARGIN = 1e-6
"""p.u. kept from the voltage limits of buses whose voltage the twin's power flow computes."""
Q_MARGIN = 1e-5
"""MVAr kept from the units' reactive limits (the twin allows 1e-6 MVAr beyond)."""
S_MARGIN = 1e-6
"""Fraction of rating^2 (and of S^2 on capability circles) kept free."""
VM_WIDE = (0.5, 1.5)
"""Voltage bounds of the elastic problem where the load limits are softened."""

SUCCESS, ACCEPTABLE = 0, 1
NO_ROOM = -11
"""The status of an hour whose bounds are inconsistent (IPOPT's Invalid_Problem_Definition)."""
SOFT_CLASSES = ("voltage", "branch", "q")
ELASTIC_VARIANTS = ((("branch",), ("voltage",), ("q",)),
                    (("voltage", "branch"), ("branch", "q"), ("voltage", "q")),
                    (SOFT_CLASSES,))
"""The elastic problems the fallback tries, by the number of classes they soften: the reward
counts violated classes, not their size, and an elastic optimum spreads its violation over
every class it may, so the fewest classes that make the hour feasible are searched for."""
WARM_STARTS = ("observation", "primal", "primal-dual")


def import_cyipopt():
    """cyipopt, or ControllerUnavailable saying how to install it (never another method)."""
    try:
        import cyipopt
    except (ImportError, OSError) as exc:
        raise ControllerUnavailable(f"controller 'ip' needs IPOPT through cyipopt ({exc}); "
                                    f"{INSTALL_HINT}") from None
    return cyipopt


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


@dataclass(frozen=True)
class IPConfig:
    """The ``ip`` controller's parameters (the controller's docstring says what each does).

    The defaults are the controller's keyword defaults; a bad value raises
    ``ValueError`` naming the parameter.
    """

    hessian: str = "exact"
    """``"exact"`` second derivatives or IPOPT's ``"limited-memory"`` approximation."""
    tol: float = 1e-6
    """IPOPT's ``tol``."""
    max_iter: int = 100
    """IPOPT iterations per solve at most."""
    reserve_margin: float = 0.1
    """Commitment reserve over the residual load (:func:`twin.controllers.nominal.commitment`)."""
    print_level: int = 0
    """IPOPT's output level, 0 (silent) to 12."""
    linear_solver: str = "mumps"
    """IPOPT's linear solver (MUMPS is ordered with QAMD)."""
    mu_strategy: str = "adaptive"
    """IPOPT's barrier parameter update, ``"adaptive"`` or ``"monotone"``."""
    warm_start: str = "observation"
    """Where each hour starts: one of :data:`WARM_STARTS`."""
    elastic_penalty: float = 1e3
    """Weight of the softened limits of the fallback problem."""
    ipopt_options: Mapping[str, Any] = field(default_factory=dict)
    """Further IPOPT options, applied last."""

    def __post_init__(self) -> None:
        hessian, tol, max_iter = self.hessian, self.tol, self.max_iter
        if hessian not in ("exact", "limited-memory"):
            raise ValueError(f"ip: hessian must be 'exact' or 'limited-memory', got {hessian!r}")
        if not (_number(tol) and 0 < tol < 1):
            raise ValueError(f"ip: tol must be a number in (0, 1), got {tol!r}")
        if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"ip: max_iter must be an integer >= 1, got {max_iter!r}")
        rm = self.reserve_margin
        if not (_number(rm) and math.isfinite(rm) and rm >= 0):
            raise ValueError(f"ip: reserve_margin must be a number >= 0, got {rm!r}")
        pl = self.print_level
        if isinstance(pl, bool) or not isinstance(pl, int) or not 0 <= pl <= 12:
            raise ValueError(f"ip: print_level must be an integer in 0..12, got {pl!r}")
        if not isinstance(self.linear_solver, str) or not self.linear_solver:
            raise ValueError(f"ip: linear_solver must be a solver name, got "
                             f"{self.linear_solver!r}")
        if self.mu_strategy not in ("adaptive", "monotone"):
            raise ValueError(f"ip: mu_strategy must be 'adaptive' or 'monotone', got "
                             f"{self.mu_strategy!r}")
        if self.warm_start not in WARM_STARTS:
            raise ValueError(f"ip: warm_start must be one of {', '.join(WARM_STARTS)}, got "
                             f"{self.warm_start!r}")
        ep = self.elastic_penalty
        if not (_number(ep) and math.isfinite(ep) and ep > 0):
            raise ValueError(f"ip: elastic_penalty must be a number > 0, got {ep!r}")
        extra = dict(self.ipopt_options or {})
        for k, val in extra.items():
            if not isinstance(k, str) or isinstance(val, bool) \
                    or not isinstance(val, (str, int, float)):
                raise ValueError(f"ip: ipopt_options must map option names to numbers or "
                                 f"strings, got {k!r}: {val!r}")
        object.__setattr__(self, "ipopt_options", extra)
        object.__setattr__(self, "tol", float(tol))
        object.__setattr__(self, "reserve_margin", float(rm))
        object.__setattr__(self, "elastic_penalty", float(ep))

    def ipopt(self, warm: bool) -> dict[str, Any]:
        """IPOPT's options for one solve; ``warm``: started from a solution and its multipliers."""
        opts = {"tol": self.tol, "max_iter": self.max_iter, "print_level": self.print_level,
                "sb": "yes", "linear_solver": self.linear_solver,
                "mu_strategy": self.mu_strategy, "honor_original_bounds": "yes",
                **({"mumps_pivot_order": 6} if self.linear_solver == "mumps" else {}),
                "constr_viol_tol": 1e-8, "acceptable_constr_viol_tol": 1e-6,
                "bound_relax_factor": 0.0,
                "hessian_approximation": ("exact" if self.hessian == "exact"
                                          else "limited-memory")}
        if warm:
            opts.update(warm_start_init_point="yes", warm_start_bound_push=1e-6,
                        warm_start_slack_bound_push=1e-6, warm_start_mult_bound_push=1e-6,
                        mu_init=1e-5)
        opts.update(self.ipopt_options)
        return opts
