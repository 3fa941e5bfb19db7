"""Named blocks of a flat vector: where an optimisation problem keeps each kind of variable and row.

A solver sees one vector of variables and one of constraint rows (and, for a
sparse Jacobian or Hessian, one of nonzero values). The code that fills bounds,
costs, rows, derivatives and reads the results back needs to know where each
kind of entry sits. Rather than offsets added up by hand
(``o_q = o_p + n_gen``), a :class:`Layout` lists the blocks once, in order,
with their sizes, and every user asks it by name::

    var = Layout(("va", nn), ("vm", nn), ("p", n_gen), ("z", 1))
    x[var.vm.slice]              # the block's part of x
    var.p.at(units)              # positions in x of some of the block's elements
    var.z.start                  # a block of one
    x[var.span("va", "vm")]      # consecutive blocks together
    var.pack(vm=m, p=p)          # consecutive blocks' values, in order, sizes checked

:class:`SparsePattern` does the same for the nonzeros of a sparse matrix: each
block of (row, column) entries is added under a name, and the layout of the
blocks says where its values go in the value vector. ``describe()`` lists a
layout for a reader or a debugger.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterator

import numpy as np


@dataclass(frozen=True)
class Block:
    """``size`` consecutive entries of a vector, from ``start``."""

    name: str
    start: int
    size: int
    stop: int = field(init=False)
    slice: slice = field(init=False)
    """``slice(start, stop)``: the block's part of the vector."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "stop", self.start + self.size)
        object.__setattr__(self, "slice", slice(self.start, self.stop))

    def at(self, i):
        """Positions in the vector of the block's elements ``i`` (an index or an index array)."""
        return self.start + np.asarray(i)


class Layout:
    """Blocks one after another, each an attribute by its name (``layout.p``: a :class:`Block`)."""

    def __init__(self, *blocks: tuple[str, int]) -> None:
        self.blocks: dict[str, Block] = {}
        start = 0
        for name, size in blocks:
            if name in self.blocks or name in ("blocks", "size") or hasattr(type(self), name):
                raise ValueError(f"layout: block name {name!r} is taken")
            if int(size) < 0:
                raise ValueError(f"layout: block {name!r} has size {size} < 0")
            self.blocks[name] = block = Block(name, start, int(size))
            setattr(self, name, block)
            start = block.stop
        self.size = start
        """Entries of the whole vector."""

    if TYPE_CHECKING:
        # the blocks are attributes set by name in __init__: a type checker is told so here,
        # and only here (at run time an unknown name is an AttributeError as for any object)
        def __getattr__(self, name: str) -> Block: ...

    def __getitem__(self, name: str) -> Block:
        return self.blocks[name]

    def __contains__(self, name: str) -> bool:
        return name in self.blocks

    def __iter__(self) -> Iterator[Block]:
        return iter(self.blocks.values())

    def span(self, first: str, last: str) -> slice:
        """The blocks from ``first`` to ``last`` (both included) as one slice."""
        a, b = self.blocks[first], self.blocks[last]
        if b.stop < a.start:
            raise ValueError(f"layout: block {last!r} comes before {first!r}")
        return slice(a.start, b.stop)

    def extend(self, *blocks: tuple[str, int]) -> "Layout":
        """A new layout: these blocks and then ``blocks``."""
        return Layout(*((b.name, b.size) for b in self), *blocks)

    def pack(self, **parts) -> np.ndarray:
        """The values of consecutive blocks, concatenated in the layout's order.

        ``parts`` maps block names to values, one per entry of the block; the
        blocks named must follow one another (the result fills
        ``span(first, last)``).
        """
        extra = sorted(set(parts) - set(self.blocks))
        names = [b.name for b in self if b.name in parts]
        if extra or not names:
            raise ValueError(f"layout.pack: unknown blocks {extra}; known: "
                             f"{', '.join(self.blocks)}")
        run = list(self.blocks)
        i = run.index(names[0])
        if run[i:i + len(names)] != names:
            raise ValueError(f"layout.pack: blocks {names} do not follow one another")
        arrays = [np.ravel(np.asarray(parts[n], dtype=float)) for n in names]
        for n, a in zip(names, arrays):
            if a.size != self.blocks[n].size:
                raise ValueError(f"layout.pack: block {n!r} has {self.blocks[n].size} "
                                 f"entries, got {a.size}")
        return np.concatenate(arrays)

    def describe(self) -> str:
        """One line per block: name, positions, size."""
        return "\n".join(f"{b.name:>12}  [{b.start}:{b.stop}]  {b.size}" for b in self)

    def __repr__(self) -> str:
        return f"Layout({', '.join(f'{b.name}={b.size}' for b in self)}; size {self.size})"


class SparsePattern:
    """The nonzeros of a sparse matrix, added block by block under names.

    ``rows`` and ``cols`` are the entries in the order added; :attr:`layout`
    says where each block's values sit in the value vector.
    """

    def __init__(self) -> None:
        self._names: list[tuple[str, int]] = []
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []

    def add(self, name: str, rows, cols) -> None:
        """Entries ``(rows[k], cols[k])``; a scalar row or column is repeated for every entry."""
        r, c = np.broadcast_arrays(np.asarray(rows, dtype=np.int64),
                                   np.asarray(cols, dtype=np.int64))
        self._names.append((name, r.size))
        self._rows.append(r.ravel())
        self._cols.append(c.ravel())

    @property
    def layout(self) -> Layout:
        return Layout(*self._names)

    @property
    def rows(self) -> np.ndarray:
        return np.concatenate(self._rows) if self._rows else np.zeros(0, dtype=np.int64)

    @property
    def cols(self) -> np.ndarray:
        return np.concatenate(self._cols) if self._cols else np.zeros(0, dtype=np.int64)
