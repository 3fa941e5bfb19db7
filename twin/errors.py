"""Exceptions shared by the whole package, one per phase (STYLE principle 6).

Configuration and data errors are raised while a network or scenario is built;
nothing of the numerics raises: a diverging power flow is a recorded result.
"""

from __future__ import annotations


class TwinError(Exception):
    """Base class of every error twin raises on purpose."""


class CaseError(TwinError, ValueError):
    """A network data file (MATPOWER case or system YAML) is malformed or inconsistent.

    The message names the file, the table and the row (1-based, as a user counts
    them in the file) where the problem is, and says what was expected.
    """

    def __init__(self, message: str, *, file: str | None = None,
                 table: str | None = None, row: int | None = None,
                 line: int | None = None) -> None:
        self.file = file
        self.table = table
        self.row = row
        self.line = line
        where = []
        if file is not None:
            where.append(str(file))
        if table is not None:
            where.append(f"table {table}")
        if row is not None:
            where.append(f"row {row}")
        if line is not None:
            where.append(f"line {line}")
        prefix = ", ".join(where)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class TopologyError(CaseError):
    """The network's graph does not suit the request: an island, or a loop given to a radial method."""


class RunError(TwinError, RuntimeError):
    """A run stopped; what was computed up to then has been written."""
