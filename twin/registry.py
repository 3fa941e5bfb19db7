"""One way to turn a name from a scenario into a class: an alias or ``"module:Class"``.

Controllers (:func:`twin.control.resolve_controller`) and plant components
(:func:`twin.wiring.resolve_component`) are both named this way; both call
:func:`resolve`, so the two cannot drift in what they accept or in what their
errors say. The name is data from a file a user handed twin: it must look like a
dotted module path, a colon and a class name before anything is imported, and what
the import gives must be a subclass of the kind asked for.
"""

from __future__ import annotations

import difflib
import importlib
import re
from typing import Mapping

from twin.schema import show

__all__ = ["MODULE_CLASS", "resolve"]

MODULE_CLASS = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")
"""What a ``"module:Class"`` name may look like: dotted identifiers, a colon, an identifier."""


def resolve(name: str, aliases: Mapping[str, str], *, what: str, base: type,
            optional: Mapping[str, tuple[set[str], str]] | None = None,
            error: type[Exception] = ValueError,
            unavailable: type[Exception] = ValueError) -> type:
    """The class ``name`` stands for: ``aliases[name]`` or ``name`` itself as ``"module:Class"``.

    ``what`` names the kind in messages ("controller", "component model"); ``base`` is the
    class the result must derive from. ``optional`` maps aliases that need optional packages
    to (those packages, how to install them): an import that fails on one of them raises
    ``unavailable`` with that hint. Every other problem raises ``error``, saying what is
    known and the nearest name for an unknown alias.
    """
    target = aliases.get(name)
    if target is None and ":" not in name:
        near = difflib.get_close_matches(name, list(aliases), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise error(f"unknown {what} {name!r}{hint}; known: {', '.join(sorted(aliases))}, "
                    "or 'module:Class'")
    target = target or name
    if not MODULE_CLASS.fullmatch(target):
        raise error(f"{what} {show(name)} is not 'module:Class' (a dotted module name, a colon, "
                    "a class name)")
    module, _, cls = target.partition(":")
    try:
        obj = getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError) as exc:
        missing = getattr(exc, "name", None)
        if optional and name in optional and missing in optional[name][0]:
            raise unavailable(f"{what} {name!r} needs the package {missing!r}, which is not "
                              f"installed: {optional[name][1]}") from None
        raise error(f"{what} {name!r}: cannot import {module}:{cls} ({exc})") from None
    if not (isinstance(obj, type) and issubclass(obj, base)):
        raise error(f"{what} {name!r}: {module}:{cls} is not a "
                    f"{base.__module__}.{base.__qualname__} subclass")
    return obj
