"""Reading the YAML files twin is given (scenarios, system files) as plain data, within limits.

``yaml.safe_load`` already builds nothing but dicts, lists and scalars; what
it allows besides is what a file from someone else can abuse:

- a key given twice keeps the last value without a word: refused here, with
  both lines;
- aliases share nodes, so a few hundred bytes can stand for billions of
  values (an "alias bomb") that any later walk, copy or message expands:
  refused once the document would expand to more than :data:`MAX_NODES`
  values, or refers to itself;
- nesting deeper than :data:`MAX_DEPTH` levels (no scenario needs more
  than four), and files larger than :data:`MAX_BYTES`;
- bytes that are not UTF-8, which Python reports as a ``UnicodeDecodeError``
  with a byte offset: reported here with the line and column.

Every refusal is a :class:`YamlError` naming the file and, where known, the line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from twin.errors import TwinError

MAX_BYTES = 1 << 20
"""Largest YAML file read (1 MiB); the shipped system files are a few kB."""
MAX_NODES = 100_000
"""Values a document may expand to, aliases counted as often as they are used."""
MAX_DEPTH = 64
"""Nesting levels of lists and mappings."""


class YamlError(TwinError, ValueError):
    """A YAML file that is not plain, bounded UTF-8 data; the message names the file and line."""

    def __init__(self, message: str, *, file: str | None = None, line: int | None = None,
                 column: int | None = None, syntax: bool = False) -> None:
        self.file, self.line, self.column, self.problem = file, line, column, message
        self.syntax = syntax
        """True where the text is not YAML at all (else: too large, not UTF-8, unreadable)."""
        where = ", ".join(x for x in (file, f"line {line}" if line else None,
                                      f"column {column}" if line and column else None) if x)
        super().__init__(f"{where}: {message}" if where else message)


def read_text(path: str | Path, *, max_bytes: int = MAX_BYTES, what: str = "file") -> str:
    """The text of ``path``: at most ``max_bytes`` bytes, decoded as UTF-8 (else a clear error)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise YamlError(f"cannot read the {what}: {exc.strerror or exc}", file=str(path)) from None
    if len(data) > max_bytes:
        raise YamlError(f"the {what} is larger than {max_bytes // 1024} KiB; twin reads "
                        f"{what}s up to that size", file=str(path))
    return decode_utf8(data, str(path))


def decode_utf8(data: bytes, source: str) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise YamlError(f"byte 0x{data[exc.start]:02x} is not UTF-8 text; save the file as "
                        "UTF-8", file=source, line=line, column=column) from None


def load_yaml(path: str | Path, *, max_bytes: int = MAX_BYTES) -> Any:
    """Read and parse a YAML file within the limits above."""
    return parse_yaml(read_text(path, max_bytes=max_bytes, what="YAML file"), source=str(path))


def parse_yaml(text: str, *, source: str | None = None) -> Any:
    """Parse YAML text into plain data (dicts, lists, scalars) within the limits above."""
    if len(text) > MAX_BYTES:
        raise YamlError(f"the YAML text is longer than {MAX_BYTES // 1024} KiB", file=source)
    loader = None
    try:
        loader = _Loader(text)
        return loader.get_single_data()
    except yaml.reader.ReaderError as exc:
        line = text.count("\n", 0, exc.position) + 1
        column = exc.position - (text.rfind("\n", 0, exc.position) + 1) + 1
        raise YamlError(f"control character #x{exc.character:04x} is not allowed in YAML",
                        file=source, line=line, column=column, syntax=True) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        problem = exc.problem or exc.context or "malformed"
        raise YamlError(problem, file=source, line=mark.line + 1 if mark else None,
                        column=mark.column + 1 if mark else None, syntax=True) from None
    except yaml.YAMLError as exc:
        raise YamlError(str(exc), file=source, syntax=True) from None
    except (ValueError, OverflowError, RecursionError) as exc:
        # e.g. an integer of more digits than Python converts
        raise YamlError(str(exc), file=source, syntax=True) from None
    finally:
        if loader is not None:
            loader.dispose()


class _Loader(yaml.SafeLoader):
    """``SafeLoader`` with duplicate keys refused and the depth and expansion bounded."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise yaml.composer.ComposerError(
                    None, None, f"nested more than {MAX_DEPTH} levels deep", mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_document(self):
        node = super().compose_document()
        _check_expansion(node)
        return node

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:
                    continue          # unhashable: the base class says so, with the line
                if first is not None:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"key {_short(key)} given twice (first at line {first}); "
                        "YAML would keep only the last one", key_node.start_mark)
                seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


def _short(value: Any, n: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= n else text[:n - 3] + "..."


def _children(node) -> list:
    if isinstance(node, yaml.SequenceNode):
        return node.value
    if isinstance(node, yaml.MappingNode):
        return [x for pair in node.value for x in pair]
    return []


def _check_expansion(root) -> None:
    """Refuse a document whose aliases expand it beyond :data:`MAX_NODES` values, or into itself.

    Sizes are counted once per distinct node (memoised), so the check itself is linear
    in the file however large the expansion would be.
    """
    if root is None:
        return
    size: dict[int, int] = {}
    active: set[int] = set()
    stack = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            active.discard(key)
            size[key] = 1 + sum(size[id(c)] for c in _children(node))
            if size[key] > MAX_NODES:
                raise yaml.composer.ComposerError(
                    None, None, f"the document expands to more than {MAX_NODES} values "
                    "(aliases counted each time they are used)", node.start_mark)
            continue
        if key in size:
            continue
        if key in active:
            raise yaml.composer.ComposerError(None, None, "an alias refers to the node that "
                                              "contains it", node.start_mark)
        active.add(key)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node) if id(c) not in size)
