"""Reductions that give the same bits for a row alone or inside a batch.

numpy sums a C-contiguous row pairwise, but an array made by fancy indexing
(``x[:, idx]``) may come out column-major, and its rows are then summed in a
different order: row b of a batch would differ from the same row alone in the
last bit. Every float reduction over units or buses that feeds the
simulation goes through :func:`row_sum`, so that a batched run equals
separate runs bit for bit.
"""

from __future__ import annotations

import numpy as np


def row_sum(x) -> np.ndarray:
    """Sum along the last axis, of a C-contiguous copy (``np.add.reduce``: what
    ``ndarray.sum`` runs, without its Python wrapper)."""
    return np.add.reduce(np.ascontiguousarray(x), axis=-1)


def shaped(x, shape: tuple[int, ...], dtype=None) -> np.ndarray:
    """``x`` as an array of ``dtype`` broadcast to ``shape`` (a read-only view): ``x``
    itself where it has that shape already. The same values as ``np.broadcast_to``, without
    its cost (microseconds a call) on the hour's paths, where inputs mostly fit."""
    a = np.asarray(x, dtype=dtype)
    return a if a.shape == shape else np.broadcast_to(a, shape)
