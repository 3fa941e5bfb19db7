"""The checks of a scenario beyond its schema: keyword arguments, and what it refers to.

The one-value checks (``at_least``, ``within``, ``plain_name``, ...) are named
in the field declarations of :mod:`twin.schema`; :func:`check_keywords`
checks a component's or controller's parameters against its constructor.
:func:`twin.scenario.parse_scenario` checks keys, types and ranges, then
calls :func:`check_references` with what it found valid, so that one
message lists every problem (STYLE principle 5):

- the controller: its name resolves (an alias, or ``module:Class``), its
  packages are installed (else the install command), its parameters are
  keyword arguments of its constructor with the type of their defaults;
- the network loads (every problem of a system file or case file);
- each fault names a unit of that network;
- and the twin is built once from the valid part of the scenario (the
  invalid keys at their defaults), so that what the components' and the
  controller's constructors find wrong is reported in the same pass.

``comparison`` controllers are not checked here: they matter to
``python -m twin.compare`` only, which checks them with :func:`check_controller`.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import math
from typing import Any, Mapping

from twin.build import build
from twin.control import ControllerNameError, ControllerUnavailable, resolve_controller
from twin.errors import TwinError
from twin.grid import load_case
from twin.registry import MODULE_CLASS
from twin.schema import ControllerSpec, FaultSpec, Scenario, ScenarioError, show, unknown_key


def check_keywords(path: str, cls: type, params: Mapping, problems: list[str],
                   skip=frozenset()) -> None:
    """``params`` against the keyword arguments of ``cls``: known names, the type of each default.

    A constructor with ``**kwargs`` hands them on to its base class, whose arguments count too.
    A default whose annotation allows several types (``int | str``) is not type-checked.
    """
    kinds = (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    allowed: dict[str, inspect.Parameter] = {}
    for klass in cls.__mro__:
        init = vars(klass).get("__init__")
        if init is None or klass is object:
            continue
        sig = inspect.signature(init)
        allowed.update({n: p for n, p in sig.parameters.items() if n != "self"
                        and n not in skip and p.kind in kinds and n not in allowed})
        if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values()):
            break
    for key, value in params.items():
        where = f"{path}.{key}"
        if key not in allowed:
            problems.append(unknown_key(where, str(key), allowed))
            continue
        p = allowed[key]
        simple = not isinstance(p.annotation, str) or not any(c in p.annotation for c in "|[")
        if p.default is not inspect.Parameter.empty and p.default is not None and simple:
            check_like(where, value, p.default, problems)


def check_like(path: str, value: Any, default: Any, problems: list[str]) -> None:
    """A parameter must have the type of its default (a number may be a list, one per unit)."""
    def number(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
    if isinstance(default, bool):
        ok = isinstance(value, bool)
        want = "true or false"
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
        want = "an integer"
    elif isinstance(default, float):
        ok = number(value) or bool(isinstance(value, list) and value and all(map(number, value)))
        want = "a number or a list of numbers"
    elif isinstance(default, str):
        ok, want = isinstance(value, str), "a string"
    else:
        return
    if not ok:
        problems.append(f"{path}: expected {want}, got {show(value)}")

# -- checks of references -------------------------------------------------------------------
def check_controller(name: Any, params: Mapping, where: str, problems: list[str]):
    """The controller class of ``name`` with ``params`` checked; None (and problems) if unusable.

    ``where`` is the key path of the controller (``controller``,
    ``comparison.controllers[2]``): problems read ``controller.name: ...`` and
    ``controller.params.n_pop: ...``.
    """
    if not isinstance(name, str):
        problems.append(f"{where}.name: expected a string, got {show(name)}")
        return None
    if ":" in name and not MODULE_CLASS.fullmatch(name):
        problems.append(f"{where}.name: {show(name)} is not 'module:Class' (a dotted module "
                        "name, a colon, a class name)")
        return None
    try:
        cls = resolve_controller(name)
    except (ControllerNameError, ControllerUnavailable) as exc:
        problems.append(f"{where}.name: {exc}")
        return None
    except Exception as exc:             # a user's module that fails while it is imported
        problems.append(f"{where}.name: importing {show(name)} failed: "
                        f"{type(exc).__name__}: {exc}")
        return None
    check_keywords(f"{where}.params", cls, params, problems, skip={"net"})
    return cls


def check_references(values: dict, bad: set[str], problems: list[str]) -> None:
    """The controller, the network, the faults' units, then the components' own checks."""
    ctrl = values.get("controller", ControllerSpec())
    if "controller" not in bad and isinstance(ctrl, ControllerSpec):
        n = len(problems)
        check_controller(ctrl.name, ctrl.params, "controller", problems)
        if len(problems) > n:
            bad.add("controller")
    network = values.get("network")
    if not isinstance(network, str) or "network" in bad:
        return
    try:
        net = load_case(network)
    except (TwinError, OSError, ValueError) as exc:
        problems.append(f"network: {exc}")
        return
    names = list(net.gens.name)
    for i, f in enumerate(values.get("faults") or ()):     # each valid item, the others too
        if isinstance(f, FaultSpec) and f.generator not in names:
            near = difflib.get_close_matches(str(f.generator), names, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            problems.append(f"faults[{i}].generator: no generator {show(f.generator)} in "
                            f"{network}{hint}; generators: {', '.join(names)}")
            bad.add("faults")
    if not problems:
        return          # the scenario is valid as far as read: the build checks the rest
    good = {k: v for k, v in values.items() if k not in bad and v is not None}
    fields = {f.name for f in dataclasses.fields(Scenario)}
    try:
        draft = Scenario(**{k: v for k, v in good.items() if k in fields})
    except (TypeError, ValueError):
        return
    try:
        build(draft, net=net)
    except ScenarioError as exc:
        problems.extend(p for p in exc.problems if p not in problems)
    except (TwinError, ValueError, TypeError) as exc:
        problems.append(f"build: {exc}")
