"""The grid core: network data, the modified test systems and the AC power flow.

>>> from twin.grid import load_case, solve
>>> net = load_case("ieee118")          # or "case118zh", or a path to a .m / system .yaml
>>> res = solve(net)
>>> res.converged, round(float(res.vm_pu.min()), 3)   # doctest: +SKIP
"""

from twin.grid.cases import SHIPPED_CASES
from twin.grid.graph import (adjacency, chebyshev_polynomials, laplacian, normalized_laplacian,
                             scaled_laplacian)
from twin.grid.network import Generators, Network, Topology
from twin.grid.powerflow import solve, solve_batch
from twin.grid.results import PowerFlowResult
from twin.grid.systems import SHIPPED_SYSTEMS, load_case, load_system

__all__ = [
    "SHIPPED_CASES", "SHIPPED_SYSTEMS", "Generators", "Network", "PowerFlowResult", "Topology",
    "adjacency", "chebyshev_polynomials", "laplacian", "load_case", "load_system",
    "normalized_laplacian", "scaled_laplacian", "solve", "solve_batch",
]
