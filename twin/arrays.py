"""Reductions that give the same bits for a row alone or inside a batch.

numpy sums a C-contiguous row pairwise, but an array made by fancy indexing
(``x[:, idx]``) may come out column-major, and its rows are then summed in a
different order: row b of a batch would differ from the same row alone in the
last bit. Every float reduction over units or buses that feeds the
simulation goes through :func:`row_sum`, so that a batched run equals
separate runs bit for bit.

Where a kernel must reduce without numpy's temporaries, :func:`pairwise_sum` adds a row in
numpy's own order (compiled with numba, cached on disk as the power flow's kernels are), so
the kernel gives numpy's bits.
"""

from __future__ import annotations

import numba
import numpy as np


def row_sum(x) -> np.ndarray:
    """Sum along the last axis, of a C-contiguous copy (``np.add.reduce``: what
    ``ndarray.sum`` runs, without its Python wrapper)."""
    return np.add.reduce(np.ascontiguousarray(x), axis=-1)


def columns(idx) -> np.ndarray | slice:
    """The indices ``idx`` as a slice where they are a contiguous ascending run (a network's
    units of one kind usually are), else as they are: ``x[:, columns(idx)]`` has the values
    of ``x[:, idx]`` and is a view, without fancy indexing's copy and its cost on the hour's
    paths. Reduce it with :func:`row_sum` (a view's rows are not contiguous)."""
    a = np.asarray(idx, dtype=np.int64).reshape(-1)
    if a.size and np.array_equal(a, np.arange(a[0], a[0] + a.size)):
        return slice(int(a[0]), int(a[0]) + a.size)
    return a


def shaped(x, shape: tuple[int, ...], dtype=None) -> np.ndarray:
    """``x`` as an array of ``dtype`` broadcast to ``shape`` (a read-only view): ``x``
    itself where it has that shape already. The same values as ``np.broadcast_to``, without
    its cost (microseconds a call) on the hour's paths, where inputs mostly fit."""
    a = np.asarray(x, dtype=dtype)
    return a if a.shape == shape else np.broadcast_to(a, shape)


# -- numpy's pairwise summation, compiled --------------------------------------------------------
_PW_BLOCK = 128
"""numpy's PW_BLOCKSIZE: a row up to this long is summed with 8 interleaved accumulators."""


@numba.njit(cache=True)
def _block_sum(x: np.ndarray, start: int, n: int) -> float:  # pragma: no cover (compiled)
    """numpy's pairwise sum of a row of at most :data:`_PW_BLOCK` values (the tree's leaf)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += x[start + i]
        return res
    r0, r1, r2, r3 = x[start], x[start + 1], x[start + 2], x[start + 3]
    r4, r5, r6, r7 = x[start + 4], x[start + 5], x[start + 6], x[start + 7]
    i = 8
    while i < n - n % 8:
        j = start + i
        r0 += x[j]
        r1 += x[j + 1]
        r2 += x[j + 2]
        r3 += x[j + 3]
        r4 += x[j + 4]
        r5 += x[j + 5]
        r6 += x[j + 6]
        r7 += x[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += x[start + i]
        i += 1
    return res


@numba.njit(cache=True)
def pairwise_sum(x: np.ndarray, start: int, n: int) -> float:  # pragma: no cover (compiled)
    """The sum of ``x[start:start + n]`` in exactly the order ``np.add.reduce`` takes over a
    contiguous row (numpy's ``pairwise_sum``): under 8 values one after another; up to
    :data:`_PW_BLOCK` in 8 interleaved accumulators combined as
    ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)), then the tail one by one; above that
    the sums of the two halves (the first rounded down to a multiple of 8) added.

    The halving runs on an explicit stack, not by recursion: numba's cache does not
    keep recursive functions."""
    if n <= _PW_BLOCK:
        return _block_sum(x, start, n)
    # frames of the halving tree, depth-first: a frame's segment, and the left half's sum
    # once it is known (``left_done``)
    seg_start = np.empty(64, np.int64)
    seg_n = np.empty(64, np.int64)
    left_sum = np.empty(64)
    left_done = np.zeros(64, np.bool_)
    top = 0
    seg_start[0], seg_n[0] = start, n
    while True:
        m = seg_n[top]
        if m > _PW_BLOCK:                     # split: descend into the left half
            half = m // 2
            half -= half % 8
            left_done[top] = False
            seg_start[top + 1], seg_n[top + 1] = seg_start[top], half
            top += 1
            continue
        value = _block_sum(x, seg_start[top], m)
        top -= 1
        while top >= 0 and left_done[top]:   # a right half: finish its parent
            value = left_sum[top] + value
            top -= 1
        if top < 0:
            return value
        left_sum[top], left_done[top] = value, True   # a left half: now the right one
        half = seg_n[top] // 2
        half -= half % 8
        seg_start[top + 1] = seg_start[top] + half
        seg_n[top + 1] = seg_n[top] - half
        top += 1


@numba.njit(cache=True)
def mismatch_rows(p, w, c_reserve, c_penalty, reserve, penalty):  # pragma: no cover (compiled)
    """The rows of :func:`twin.metrics.mismatch_costs`: ``reserve[i] = c_reserve *
    mean(max(p[i] - w[i], 0))`` and ``penalty[i] = c_penalty * mean(max(w[i] - p[i], 0))``
    over the Q points of row ``w[i]``, into ``reserve`` and ``penalty``.

    The numbers numpy gives for those expressions, bit for bit: the same differences,
    ``np.maximum``'s NaN and its +0.0 for a tie, the mean as :func:`pairwise_sum` divided by
    Q; in one pass over the rows, without numpy's (.., Q) temporaries, which at B = 100 cost
    more than any other part of the hour's metrics. It lives beside :func:`pairwise_sum`
    because numba's cache of a function is renewed when its own file changes, not when a
    function it calls from another file does."""
    q = w.shape[1]
    over = np.empty(q)
    under = np.empty(q)
    for i in range(w.shape[0]):
        for k in range(q):
            gap = p[i] - w[i, k]
            over[k] = gap if gap > 0.0 or gap != gap else 0.0      # np.maximum(gap, 0.0)
            under[k] = -gap if -gap > 0.0 or gap != gap else 0.0
        reserve[i] = c_reserve * (pairwise_sum(over, 0, q) / q)
        penalty[i] = c_penalty * (pairwise_sum(under, 0, q) / q)
