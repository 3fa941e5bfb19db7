"""Reader for MATPOWER case files (``.m``), conversion block included.

MATPOWER's radial distribution cases (case33bw, case69, case85, case118zh,
case141) state branch impedances in ohms and loads in kW (case141: kVA at a
power factor) and end with a few MATLAB statements that convert them to p.u.
and MW. A plain matrix parser that skips those statements yields loads 1000x
too large. This reader therefore runs that block too, through a small
evaluator that understands the statements these files use and rejects, with
file and line, any statement it does not understand, so a case is never read
half-converted.

Only the data tables are read (``baseMVA``, ``bus``, ``gen``, ``branch``,
``gencost``); other fields (names, areas, user fields) are skipped.
"""

from __future__ import annotations

import ast
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from twin.errors import CaseError

# MATPOWER column indices (0-based), named as in idx_bus / idx_brch / idx_gen.
BUS_COLUMNS = ("BUS_I", "BUS_TYPE", "PD", "QD", "GS", "BS", "BUS_AREA", "VM", "VA",
               "BASE_KV", "ZONE", "VMAX", "VMIN")
BRANCH_COLUMNS = ("F_BUS", "T_BUS", "BR_R", "BR_X", "BR_B", "RATE_A", "RATE_B", "RATE_C",
                  "TAP", "SHIFT", "BR_STATUS", "ANGMIN", "ANGMAX")
GEN_COLUMNS = ("GEN_BUS", "PG", "QG", "QMAX", "QMIN", "VG", "MBASE", "GEN_STATUS",
               "PMAX", "PMIN")
MAX_BYTES = 4 << 20
"""Largest case file read (4 MiB: read in about a second; the radial cases are below 100 kB)."""
_MIN_COLUMNS = {"bus": 13, "branch": 11, "gen": 10, "gencost": 4}
_BUS_TYPE_NAMES = {"PQ": 1, "PV": 2, "REF": 3, "NONE": 4}
_INDEX = {name: i for cols in (BUS_COLUMNS, BRANCH_COLUMNS, GEN_COLUMNS)
          for i, name in enumerate(cols)}


@dataclass(frozen=True)
class MatpowerCase:
    """The tables of a MATPOWER case after its conversion block, in MATPOWER units (MW, MVAr, p.u.)."""

    name: str
    path: str
    base_mva: float
    bus: np.ndarray
    gen: np.ndarray
    branch: np.ndarray
    gencost: np.ndarray | None
    conversions: tuple[str, ...]
    """The conversion statements that were applied, as written in the file."""


def read_matpower(path: str | Path) -> MatpowerCase:
    """Read a MATPOWER ``.m`` case file and apply its trailing conversion statements.

    Raises :class:`~twin.errors.CaseError` naming the file, table, row and line
    for a malformed, truncated or unsupported file.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_BYTES + 1)
    except OSError as exc:
        raise CaseError(f"cannot read case file: {exc.strerror or exc}", file=str(path)) from None
    if len(data) > MAX_BYTES:
        raise CaseError(f"the case file is larger than {MAX_BYTES >> 20} MiB; twin reads case "
                        "files up to that size (the radial cases are below 100 kB)",
                        file=str(path))
    # bytes that are not UTF-8 can only sit in comments and names twin skips: replaced
    text = data.decode("utf-8", errors="replace")
    return parse_matpower(text, name=path.stem, path=str(path))


def parse_matpower(text: str, *, name: str = "case", path: str = "<string>") -> MatpowerCase:
    """Parse the text of a MATPOWER case file (see :func:`read_matpower`)."""
    statements = _statements(text, path)
    tables: dict[str, np.ndarray] = {}
    scalars: dict[str, float] = {}
    conversions: list[str] = []
    evaluator = _Evaluator(tables, scalars, path)
    for stmt, line in statements:
        m = re.fullmatch(r"mpc\.(\w+)\s*=\s*(.*)", stmt, flags=re.S)
        if m and m.group(1) in _MIN_COLUMNS and m.group(2).lstrip().startswith("["):
            tables[m.group(1)] = _matrix(m.group(2), m.group(1), path, line)
        elif m and m.group(1) == "baseMVA":
            scalars["baseMVA"] = evaluator.scalar(m.group(2), line)
        elif m:
            pass  # other mpc fields (version, bus_name, areas, user data): not used by twin
        elif re.match(r"function\b", stmt):
            pass
        elif re.fullmatch(r"\[[\w\s,]*\]\s*=\s*idx_(bus|brch|gen|cost)", stmt):
            pass  # column-index definitions: known to the reader already
        else:
            if "mpc." in stmt and any(t not in tables for t in ("bus", "branch")):
                raise CaseError(f"statement before the bus and branch tables: {_brief(stmt)}",
                                file=path, line=line)
            evaluator.execute(stmt, line)
            conversions.append(stmt)

    if "baseMVA" not in scalars:
        raise CaseError("no 'mpc.baseMVA = ...;' statement", file=path)
    for table in ("bus", "gen", "branch"):
        if table not in tables:
            raise CaseError(f"no 'mpc.{table} = [...];' table (truncated file?)", file=path)
    base_mva = scalars["baseMVA"]
    if not (base_mva > 0 and math.isfinite(base_mva)):
        raise CaseError(f"baseMVA must be a positive number, got {base_mva}", file=path)
    return MatpowerCase(name=name, path=path, base_mva=float(base_mva), bus=tables["bus"],
                        gen=tables["gen"], branch=tables["branch"],
                        gencost=tables.get("gencost"), conversions=tuple(conversions))


def _statements(text: str, path: str) -> list[tuple[str, int]]:
    """Split MATLAB text into statements (comments and continuations removed), with start lines.

    A bracketed matrix is one statement; inside it a line break separates rows as ``;`` does.
    """
    out: list[tuple[str, int]] = []
    buf: list[str] = []
    depth = 0
    start = 1
    started = False  # the statement in buf has a non-blank character

    def flush() -> None:
        nonlocal started
        stmt = "".join(buf).strip()
        if stmt:
            out.append((stmt, start))
        buf.clear()
        started = False

    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = _strip_comment(raw).rstrip()
        cont = line.endswith("...")
        if cont:
            line = line[:-3]
        for ch in line:
            if not started and not ch.isspace():
                if depth == 0:
                    start = lineno
                started = True
            if ch in "[{(":
                depth += 1
            elif ch in "]})":
                depth -= 1
            if ch == ";" and depth == 0:
                flush()
            else:
                buf.append(ch)
        if depth > 0:
            buf.append(" " if cont else ";")
        elif not cont:
            flush()
        else:
            buf.append(" ")
    if depth != 0 or "".join(buf).strip():
        pending = "".join(buf).strip()
        m = re.match(r"mpc\.(\w+)", pending)
        raise CaseError("file ends inside this statement: an unclosed '[' or '(' (truncated file?)",
                        file=path, table=m.group(1) if m else None, line=start)
    return out


def _strip_comment(line: str) -> str:
    in_str = False
    for i, ch in enumerate(line):
        if ch == "'":
            # a quote after an identifier or bracket is a transpose, not a string
            prev = line[i - 1] if i else " "
            if not in_str and (prev.isalnum() or prev in ")]_'"):
                continue
            in_str = not in_str
        elif ch == "%" and not in_str:
            return line[:i]
    return line


_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:Inf|inf|NaN|nan)")


def _matrix(body: str, table: str, path: str, line: int) -> np.ndarray:
    body = body.strip()
    if not (body.startswith("[") and body.endswith("]")):
        raise CaseError("expected a matrix '[ ... ]'", file=path, table=table, line=line)
    rows: list[list[float]] = []
    for raw in body[1:-1].split(";"):
        raw = raw.strip()
        if not raw:
            continue
        tokens = [t for t in re.split(r"[\s,]+", raw) if t]
        values = []
        for tok in tokens:
            if not _NUMBER.fullmatch(tok):
                raise CaseError(f"not a number: {tok!r}", file=path, table=table,
                                row=len(rows) + 1, line=line)
            values.append(float(tok))
        rows.append(values)
    if not rows:
        raise CaseError("table is empty", file=path, table=table, line=line)
    width = len(rows[0])
    for i, r in enumerate(rows, start=1):
        if len(r) != width:
            raise CaseError(f"has {len(r)} columns where row 1 has {width} (truncated row?)",
                            file=path, table=table, row=i, line=line)
    if width < _MIN_COLUMNS[table]:
        raise CaseError(f"has {width} columns; MATPOWER needs at least {_MIN_COLUMNS[table]}",
                        file=path, table=table, line=line)
    return np.array(rows, dtype=float)


class _Evaluator:
    """Runs the conversion statements of a case file on its tables, without ``eval``.

    Understands assignments ``NAME = expr`` and ``mpc.TABLE(:, COLS) = expr``
    where expr uses numbers, + - * / ^, parentheses, sin/cos/tan/asin/acos/
    atan/sqrt/abs, MATPOWER column names, earlier names, ``mpc.baseMVA`` and
    ``mpc.TABLE(rows, COLS)`` with rows ``:`` or an integer.
    """

    _FUNCS = {"sin": np.sin, "cos": np.cos, "tan": np.tan, "asin": np.arcsin,
              "acos": np.arccos, "atan": np.arctan, "sqrt": np.sqrt, "abs": np.abs}

    def __init__(self, tables: dict[str, np.ndarray], scalars: dict[str, float],
                 path: str) -> None:
        self.tables = tables
        self.vars: dict[str, object] = {}
        self.scalars = scalars
        self.path = path

    def scalar(self, expr: str, line: int) -> float:
        value = self._eval(expr, line)
        if np.ndim(value) != 0:
            raise CaseError(f"expected a number, got {_brief(expr)}", file=self.path, line=line)
        return float(value)

    def execute(self, stmt: str, line: int) -> None:
        m = re.fullmatch(r"mpc\.(\w+)\s*\(\s*:\s*,\s*(.+?)\s*\)\s*=\s*(.+)", stmt, flags=re.S)
        if m:
            table, cols_src, expr = m.groups()
            cols = self._columns(table, cols_src, line)
            value = np.asarray(self._eval(expr, line), dtype=float)
            target = self.tables[table]
            if value.ndim == 1 and value.shape[0] == target.shape[0]:
                value = value[:, None]
            try:
                target[:, cols] = np.broadcast_to(value, target[:, cols].shape)
            except ValueError:
                raise CaseError(f"shape mismatch in {_brief(stmt)}", file=self.path,
                                line=line) from None
            return
        m = re.fullmatch(r"([A-Za-z_]\w*)\s*=\s*(.+)", stmt, flags=re.S)
        if m and m.group(1) not in _INDEX:
            self.vars[m.group(1)] = self._eval(m.group(2), line)
            return
        raise CaseError(f"unsupported MATLAB statement (twin reads only the conversion "
                        f"statements MATPOWER's radial cases use): {_brief(stmt)}",
                        file=self.path, line=line)

    def _columns(self, table: str, src: str, line: int) -> list[int]:
        if table not in self.tables:
            raise CaseError(f"unknown table mpc.{table}", file=self.path, line=line)
        names = [t for t in re.split(r"[\s,\[\]]+", src) if t]
        cols = []
        for n in names:
            if n in _INDEX:
                cols.append(_INDEX[n])
            elif re.fullmatch(r"\d+", n):
                cols.append(int(n) - 1)
            else:
                raise CaseError(f"unknown column {n!r} of mpc.{table}", file=self.path,
                                line=line)
        ncol = self.tables[table].shape[1]
        for c in cols:
            if not 0 <= c < ncol:
                raise CaseError(f"column {c + 1} outside mpc.{table} ({ncol} columns)",
                                file=self.path, line=line)
        return cols

    def _eval(self, expr: str, line: int):
        """Evaluate one MATLAB expression by walking its syntax tree.

        Table references are replaced by placeholder names first; the rest is parsed
        by :mod:`ast` and only numbers, names bound here, ``+ - * / ^``, unary signs
        and calls of the functions in ``_FUNCS`` are evaluated. Any other node kind
        (attributes, subscripts, comprehensions, lambdas, strings, ...) is refused, so
        nothing in a case file can reach Python beyond that arithmetic.
        """
        if len(expr) > _MAX_EXPRESSION:
            raise CaseError(f"expression of {len(expr)} characters (at most {_MAX_EXPRESSION})",
                            file=self.path, line=line)
        refs: dict[str, object] = {}

        def bind(value: object) -> str:
            key = f"_ref{len(refs)}_"
            refs[key] = value
            return key

        def table_ref(m: re.Match) -> str:
            table, rows, cols = m.group(1), m.group(2).strip(), m.group(3)
            idx = self._columns(table, cols, line)
            if rows == ":":
                return bind(self.tables[table][:, idx].copy())
            if re.fullmatch(r"\d+", rows):
                r = int(rows) - 1
                if not 0 <= r < self.tables[table].shape[0]:
                    raise CaseError(f"row {rows} outside mpc.{table}", file=self.path,
                                    line=line)
                return bind(self.tables[table][r, idx].copy())
            raise CaseError(f"unsupported row index {rows!r}", file=self.path, line=line)

        py = re.sub(r"mpc\.(\w+)\s*\(\s*([^,()]+)\s*,\s*(\[[^\]]*\]|[^()]+?)\s*\)", table_ref, expr)
        py = re.sub(r"mpc\.baseMVA\b", lambda _: bind(self.scalars.get("baseMVA", math.nan)), py)
        py = py.replace(".^", "^").replace(".*", "*").replace("./", "/").replace("^", "**")
        if "mpc." in py:
            raise CaseError(f"unsupported expression {_brief(expr)}: only mpc.baseMVA and "
                            f"mpc.TABLE(rows, COLS) may be referenced", file=self.path, line=line)
        names = {**self.vars, **_INDEX, **_BUS_TYPE_NAMES, "pi": math.pi, "Inf": math.inf,
                 "inf": math.inf, **refs}
        try:
            tree = ast.parse(py.strip(), mode="eval")
        except (SyntaxError, ValueError, RecursionError, MemoryError):
            raise CaseError(f"cannot parse expression {_brief(expr)}", file=self.path,
                            line=line) from None
        try:
            with np.errstate(all="ignore"):
                return _Walk(names, self._FUNCS, expr).value(tree.body, 0)
        except _Refused as exc:
            raise CaseError(f"{exc} in {_brief(expr)}", file=self.path, line=line) from None
        except (ArithmeticError, ValueError, TypeError) as exc:
            raise CaseError(f"cannot evaluate {_brief(expr)}: {exc}", file=self.path,
                            line=line) from None


_MAX_EXPRESSION = 10_000
_MAX_DEPTH = 64


class _Refused(Exception):
    """A syntax-tree node outside the arithmetic a case file's conversion block may use."""


class _Walk:
    """Evaluates an :mod:`ast` expression tree of numbers, bound names, arithmetic and calls."""

    _BINARY = {ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply,
               ast.Div: np.divide, ast.Pow: np.power}
    _UNARY = {ast.UAdd: np.positive, ast.USub: np.negative}

    def __init__(self, names: dict[str, object], funcs: Mapping[str, Callable[[np.ndarray], Any]],
                 expr: str) -> None:
        self.names = names
        self.funcs = funcs
        self.expr = expr

    def value(self, node: ast.AST, depth: int):
        if depth > _MAX_DEPTH:
            raise _Refused(f"nested more than {_MAX_DEPTH} levels deep")
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise _Refused(f"{node.value!r} is not a number")
            return float(node.value)
        if isinstance(node, ast.Name):
            if node.id not in self.names:
                raise _Refused(f"unknown name {node.id!r}")
            return self.names[node.id]
        if isinstance(node, ast.BinOp) and type(node.op) in self._BINARY:
            left = np.asarray(self.value(node.left, depth + 1), dtype=float)
            right = np.asarray(self.value(node.right, depth + 1), dtype=float)
            return self._BINARY[type(node.op)](left, right)
        if isinstance(node, ast.UnaryOp) and type(node.op) in self._UNARY:
            operand = np.asarray(self.value(node.operand, depth + 1), dtype=float)
            return self._UNARY[type(node.op)](operand)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            if node.func.id not in self.funcs:
                raise _Refused(f"unknown name {node.func.id!r}")
            if node.keywords or len(node.args) != 1:
                raise _Refused(f"{node.func.id} takes one argument")
            arg = np.asarray(self.value(node.args[0], depth + 1), dtype=float)
            return self.funcs[node.func.id](arg)
        raise _Refused(f"unsupported {_describe(node)} (only numbers, names, + - * / ^, "
                       f"parentheses and {'/'.join(self.funcs)} are allowed)")


def _brief(text: str, n: int = 100) -> str:
    """A statement as a message quotes it: cut to ``n`` characters (the line number finds the rest)."""
    text = " ".join(text.split())
    return repr(text if len(text) <= n else text[:n - 3] + "...")


def _describe(node: ast.AST) -> str:
    if isinstance(node, ast.Attribute):
        return f"attribute access '.{node.attr}'"
    if isinstance(node, ast.Call):
        return "call"
    return f"{type(node).__name__} expression"
