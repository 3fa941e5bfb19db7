"""The checks of a scenario that need more than its own text: controllers, the network, components.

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
import re
from typing import Any, Mapping

from twin.errors import TwinError

_MODULE_CLASS = re.compile(r"[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_]\w*")


def check_controller(name: Any, params: Mapping, where: str, problems: list[str]):
    """The controller class of ``name`` with ``params`` checked; None (and problems) if unusable.

    ``where`` is the key path of the controller (``controller``,
    ``comparison.controllers[2]``): problems read ``controller.name: ...`` and
    ``controller.params.n_pop: ...``.
    """
    from twin.control import ControllerNameError, ControllerUnavailable, resolve_controller
    from twin.scenario import _show, check_keywords

    if not isinstance(name, str):
        problems.append(f"{where}.name: expected a string, got {_show(name)}")
        return None
    if ":" in name and not _MODULE_CLASS.fullmatch(name):
        problems.append(f"{where}.name: {_show(name)} is not 'module:Class' (a dotted module "
                        "name, a colon, a class name)")
        return None
    try:
        cls = resolve_controller(name)
    except (ControllerNameError, ControllerUnavailable) as exc:
        problems.append(f"{where}.name: {exc}")
        return None
    except Exception as exc:             # a user's module that fails while it is imported
        problems.append(f"{where}.name: importing {_show(name)} failed: "
                        f"{type(exc).__name__}: {exc}")
        return None
    check_keywords(f"{where}.params", cls, params, problems, skip={"net"})
    return cls


def check_references(values: dict, bad: set[str], problems: list[str]) -> None:
    """The controller, the network, the faults' units, then the components' own checks."""
    from twin.scenario import ControllerSpec, FaultSpec, Scenario, _show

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
        from twin.grid import load_case
        net = load_case(network)
    except (TwinError, OSError, ValueError) as exc:
        problems.append(f"network: {exc}")
        return
    names = list(net.gens.name)
    for i, f in enumerate(values.get("faults") or ()):     # each valid item, the others too
        if isinstance(f, FaultSpec) and f.generator not in names:
            near = difflib.get_close_matches(str(f.generator), names, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            problems.append(f"faults[{i}].generator: no generator {_show(f.generator)} in "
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
    from twin.build import build
    from twin.scenario import ScenarioError
    try:
        build(draft, net=net)
    except ScenarioError as exc:
        problems.extend(p for p in exc.problems if p not in problems)
    except (TwinError, ValueError, TypeError) as exc:
        problems.append(f"build: {exc}")
