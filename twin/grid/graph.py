"""Graph views of a network for the learning controllers (paper Sec. III-A).

The distribution network is the undirected graph G = (V, E, A) of its buses
and in-service branches. These are dense numpy arrays over all buses, in the
network's bus order; they depend only on the topology, so a model computes
them once (the Chebyshev polynomials included) and never inside ``forward``.
"""

from __future__ import annotations

import numpy as np

from twin.grid.network import Network


def adjacency(net: Network, *, weighted: bool = False) -> np.ndarray:
    """Symmetric adjacency matrix A (n_bus x n_bus) over in-service branches.

    ``weighted=True`` uses the magnitude of each branch's series admittance
    (p.u.) instead of 1, parallel branches summed.
    """
    a = np.zeros((net.n_bus, net.n_bus))
    on = np.flatnonzero(net.in_service)
    f, t = net.f_bus[on], net.t_bus[on]
    w = np.abs(1.0 / (net.r_pu[on] + 1j * net.x_pu[on])) if weighted else np.ones(on.size)
    np.add.at(a, (f, t), w)
    np.add.at(a, (t, f), w)
    if not weighted:
        a = np.minimum(a, 1.0)
    return a


def laplacian(net: Network, *, weighted: bool = False) -> np.ndarray:
    """Combinatorial Laplacian L = D - A."""
    a = adjacency(net, weighted=weighted)
    return np.diag(a.sum(axis=1)) - a


def normalized_laplacian(net: Network, *, weighted: bool = False) -> np.ndarray:
    """Symmetric normalized Laplacian I - D^-1/2 A D^-1/2 (eigenvalues in [0, 2])."""
    a = adjacency(net, weighted=weighted)
    deg = a.sum(axis=1)
    inv_sqrt = np.where(deg > 0, 1.0 / np.sqrt(np.where(deg > 0, deg, 1.0)), 0.0)
    return np.eye(net.n_bus) - inv_sqrt[:, None] * a * inv_sqrt[None, :]


def scaled_laplacian(net: Network, *, weighted: bool = False) -> np.ndarray:
    """Scaled Laplacian 2 L / lambda_max - I, eigenvalues in [-1, 1]: the argument of the
    Chebyshev polynomials in Eq. spatial_graph_conv_rewrite."""
    lap = normalized_laplacian(net, weighted=weighted)
    lam_max = float(np.linalg.eigvalsh(lap)[-1])
    return 2.0 * lap / lam_max - np.eye(net.n_bus)


def chebyshev_polynomials(l_tilde: np.ndarray, k: int) -> np.ndarray:
    """T_0 .. T_{k-1} of a scaled Laplacian, shape (k, n, n): T_0 = I, T_1 = L~,
    T_j = 2 L~ T_{j-1} - T_{j-2}."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n = l_tilde.shape[0]
    out = np.empty((k, n, n))
    out[0] = np.eye(n)
    if k > 1:
        out[1] = l_tilde
    for j in range(2, k):
        out[j] = 2.0 * l_tilde @ out[j - 1] - out[j - 2]
    return out
