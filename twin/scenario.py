"""Scenario files: YAML in, a validated and frozen :class:`Scenario` out.

Validation collects every problem with its key path (``wind.weibull_k: expected
a number, got 'two'``) and raises them together as one :class:`ScenarioError`
before anything is built or run. A scenario file looks like::

    name: year_118
    network: ieee118          # a shipped system, or a system YAML (path relative to this file)
    hours: 8760
    seed: 118
    controller: {name: nominal}
    load:  {model: rts79}                     # or replay (RTS-GMLC 2020)
    wind:  {model: weibull, weibull_k: 2.0}   # or replay
    solar: {model: lognormal}                 # or replay
    faults:
      - {generator: T1, start_h: 2000, duration_h: 48}
    evaluation: {episodes: 100, episode_hours: 100, seed: 7}   # the paper's protocol
    comparison: {controllers: [nominal, ip, lqp, hho, gwo]}    # for python -m twin.compare
    plant:                                                     # beyond the paper's plant
      components: {battery: {model: battery, params: {bus: "18", e_max_mwh: 2.0}}}
      connections: [{from: battery.bus_p_mw, to: grid.bus_p_inj_mw}]   # see twin.wiring

Every section and key is optional except ``network``; the defaults are the
paper's (Table parameters). Component sections pass their keys to the model's
class (:mod:`twin.components`): its keyword arguments are the keys a section
accepts, checked here by name and by type.

The keys, their types, defaults and ranges live in :mod:`twin.schema`, which imports
nothing of twin but its errors: :mod:`twin.build`, :mod:`twin.checks` and the hour
model read scenarios through it, and this module, which checks a scenario's references
with them (:func:`twin.checks.check_references`, the last step of its one pass), sits
above them all. The schema's classes are importable from here as well.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import re
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from twin.wiring import model_class, plant_problems, resolve_component
from twin.checks import check_keywords, check_references
from twin.grid import SHIPPED_SYSTEMS
from twin.safeyaml import YamlError, load_yaml
from twin.schema import (BUILDER_ARGS, COMPONENT_MODELS, MAX_HOURS, TABLES, ComparisonSpec, FrozenMap,
                         ControllerSpec, CostSpec, EvaluationSpec, FaultSpec, ModelSpec,
                         OutputSpec, PlantComponentSpec, PlantLinkSpec, PlantSpec,
                         PowerFlowSpec, RewardSpec, Scenario, ScenarioError, ThermalSpec,
                         PLANT_BUILDER_ARGS, read_fields, show, unknown_key)

__all__ = ["load_scenario", "find_scenario", "shipped_scenarios", "parse_scenario", "notes", "Scenario", "ScenarioError", "ModelSpec",
           "ControllerSpec", "ThermalSpec", "CostSpec", "RewardSpec", "PowerFlowSpec",
           "FaultSpec", "EvaluationSpec", "ComparisonSpec", "OutputSpec", "MAX_HOURS", "TABLES",
           "COMPONENT_MODELS"]


def load_scenario(path: str | os.PathLike, *, cli: Mapping[str, tuple[str, Any]] | None = None,
                  **overrides: Any) -> Scenario:
    """Read and validate a scenario file.

    ``overrides`` replace top-level keys. ``cli`` gives command-line values as
    ``{key path: (flag, value)}`` (``{"evaluation.episode_hours": ("--episode-hours", 24)}``);
    a problem with such a value is reported against its flag, not the file. A
    ``controller.name`` from the command line keeps the file's controller
    parameters where it names the same controller (they belong to it) and drops them otherwise.
    """
    path = find_scenario(path)
    try:
        data = load_yaml(path)
    except YamlError as exc:
        where = f" at line {exc.line}, column {exc.column}" if exc.line else ""
        raise ScenarioError([f"not valid YAML{where}: {exc.problem}" if exc.syntax
                             else f"{exc.problem}{where}"], str(path)) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ScenarioError([f"top level: expected a mapping of keys, got {type(data).__name__}"],
                            str(path))
    data = {**data, **{k: v for k, v in overrides.items() if v is not None}}
    flags = {}
    for key, (flag, value) in (cli or {}).items():
        if value is not None:
            _set_path(data, key, value)
            flags[key] = flag
    return parse_scenario(data, base_dir=path.parent, source=str(path), flags=flags)


def shipped_scenarios() -> dict[str, Path]:
    """The scenarios that install with twin (the repository's ``scenarios/`` folder, package
    ``twin.scenarios``), by name: ``{"year_118": .../year_118.yaml, ...}``."""
    folder = Path(str(resources.files("twin.scenarios")))
    return {p.stem: p for p in sorted(folder.glob("*.yaml"))}


def find_scenario(name_or_path: str | os.PathLike) -> Path:
    """The scenario file ``name_or_path`` stands for: a path to a file, or the name of a shipped
    scenario (``year_118``, with or without ``.yaml``), which a file of that name in the
    working directory shadows. A ScenarioError lists the shipped names when neither is found."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = shipped_scenarios()
    key = path.name[:-5] if path.name.endswith(".yaml") else path.name
    if len(path.parts) == 1 and key in shipped:
        return shipped[key]
    near = difflib.get_close_matches(key, list(shipped), n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    raise ScenarioError([f"scenario file not found: {path}{hint}; give a path, or a shipped "
                         f"scenario by name: {', '.join(shipped)}"])


def _set_path(data: dict, key: str, value: Any) -> None:
    head, _, rest = key.partition(".")
    if not rest:
        data[head] = value
        return
    inner = data.get(head)
    if isinstance(inner, str) and head == "controller":
        inner = {"name": inner}
    inner = dict(inner) if isinstance(inner, dict) else {}
    if key == "controller.name" and inner.get("name", "nominal") != value:
        inner.pop("params", None)        # the file's parameters are another controller's
    _set_path(inner, rest, value)
    data[head] = inner


def parse_scenario(data: Mapping, *, base_dir: Path | None = None, source: str = "",
                   flags: Mapping[str, str] | None = None) -> Scenario:
    """Validate a scenario given as a mapping; every problem is collected, then raised together.

    One pass: the types and ranges of every key, the references (controller and
    its parameters, network, the units faults name) and the components'
    own checks all run, each on what is valid of the rest, and every problem
    is reported with its key path (a command-line value's with its flag).
    """
    problems: list[str] = []
    bad: set[str] = set()                   # top-level keys with a problem
    data = dict(data)
    sections: dict[str, ModelSpec | PlantSpec | None] = {}
    for key in ("load", "wind", "solar"):
        if key in data:
            n = len(problems)
            sections[key] = _model_spec(key, data.pop(key), problems)
            if len(problems) > n or sections[key] is None:
                bad.add(key)
    if "plant" in data:
        n = len(problems)
        sections["plant"] = _plant_spec(data.pop("plant"), problems)
        if len(problems) > n:
            bad.add("plant")
    if "controller" in data and isinstance(data["controller"], str):
        data["controller"] = {"name": data["controller"]}
    comp = data.get("comparison")
    if isinstance(comp, dict) and isinstance(comp.get("controllers"), list):
        data["comparison"] = {**comp, "controllers": [
            {"name": c} if isinstance(c, str) else c for c in comp["controllers"]]}
    values = read_fields(Scenario, data, "", problems, skip={"source"}, bad=bad)
    values.update({k: v for k, v in sections.items() if v is not None})
    if isinstance(values.get("network"), str) and "network" not in bad:
        n = len(problems)
        values["network"] = _resolve_network(values["network"], base_dir, problems)
        if len(problems) > n:
            bad.add("network")
    _resolve_checkpoint(values, base_dir)
    check_references(values, bad, problems)
    if values.get("plant") and "plant" not in bad:
        _check_wiring(values, bad, problems, source)
    if problems:
        raise ScenarioError(_blame(problems, flags or {}), source or None)
    return Scenario(**values, source=source)


def _blame(problems: list[str], flags: Mapping[str, str]) -> list[str]:
    """Problems of command-line values name the flag (``--hours: must be ...``)."""
    out = []
    for p in problems:
        for key, flag in flags.items():
            if p.startswith(key) and p[len(key):len(key) + 1] in (":", ".", "["):
                p = f"{flag}{p[len(key):]}"
                break
        out.append(p)
    return out


def _model_spec(section: str, raw: Any, problems: list[str]) -> ModelSpec | None:
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        problems.append(f"{section}: expected a mapping, got {type(raw).__name__}")
        return None
    raw = dict(raw)
    models = COMPONENT_MODELS[section]
    model = raw.pop("model", next(iter(models)))
    if not isinstance(model, str) or model not in models:
        problems.append(f"{section}.model: unknown model {show(model)}; known: "
                        f"{', '.join(models)}")
        return None
    check_keywords(section, model_class(section, model), raw, problems, skip=BUILDER_ARGS)
    return ModelSpec(model, FrozenMap(raw))


_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_END = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)\.([A-Za-z_][A-Za-z0-9_]*)")


def _plant_spec(raw: Any, problems: list[str]) -> PlantSpec | None:  # noqa: C901 (one check per key; to split components from connections)
    """The ``plant`` section (:mod:`twin.wiring`): its keys, each component's model and
    parameters, each connection's ends; the wiring itself is checked by :func:`_check_wiring`."""
    if raw is None:
        return PlantSpec()
    if not isinstance(raw, dict):
        problems.append(f"plant: expected a mapping (components, connections), got {show(raw)}")
        return None
    for key in raw:
        if key not in ("components", "connections"):
            problems.append(unknown_key(f"plant.{key}", str(key), ("components", "connections")))
    comps = []
    raw_comps = raw.get("components") or {}
    if not isinstance(raw_comps, dict):
        problems.append(f"plant.components: expected a mapping of name: {{model, params}}, "
                        f"got {show(raw_comps)}")
        raw_comps = {}
    for name, entry in raw_comps.items():
        path = f"plant.components.{name}"
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            problems.append(f"{path}: a component's name is letters, digits and '_' (not "
                            f"starting with a digit), got {show(name)}")
            continue
        if not isinstance(entry, dict) or not isinstance(entry.get("model"), str):
            problems.append(f"{path}: expected {{model: alias or 'module:Class', params: "
                            f"{{...}}}}, got {show(entry)}")
            continue
        for key in entry:
            if key not in ("model", "params"):
                problems.append(unknown_key(f"{path}.{key}", str(key), ("model", "params")))
        params = entry.get("params") or {}
        if not isinstance(params, dict):
            problems.append(f"{path}.params: expected a mapping, got {show(params)}")
            continue
        try:
            cls = resolve_component(entry["model"])
        except ValueError as exc:
            problems.append(f"{path}.model: {exc}")
            continue
        check_keywords(f"{path}.params", cls, params, problems, skip=PLANT_BUILDER_ARGS)
        comps.append(PlantComponentSpec(name, entry["model"], FrozenMap(params)))
    links = []
    raw_links = raw.get("connections") or []
    if not isinstance(raw_links, list):
        problems.append(f"plant.connections: expected a list of {{from, to}}, got "
                        f"{show(raw_links)}")
        raw_links = []
    for i, entry in enumerate(raw_links):
        path = f"plant.connections[{i}]"
        if not isinstance(entry, dict):
            problems.append(f"{path}: expected {{from: component.port, to: component.port}}, "
                            f"got {show(entry)}")
            continue
        for key in entry:
            if key not in ("from", "to", "delayed"):
                problems.append(unknown_key(f"{path}.{key}", str(key), ("from", "to", "delayed")))
        ends = []
        for side in ("from", "to"):
            end = entry.get(side)
            m = _END.fullmatch(end) if isinstance(end, str) else None
            if m is None:
                problems.append(f"{path}.{side}: expected 'component.port', got "
                                f"{show(entry.get(side))}")
            ends.append(m)
        delayed = entry.get("delayed", False)
        if not isinstance(delayed, bool):
            problems.append(f"{path}.delayed: expected true or false, got {show(delayed)}")
        elif ends[0] is not None and ends[1] is not None:
            (src, src_port), (dst, dst_port) = ends[0].groups(), ends[1].groups()   # _END's two
            links.append(PlantLinkSpec(src, src_port, dst, dst_port, delayed))
    return PlantSpec(tuple(comps), tuple(links))


def _check_wiring(values: dict, bad: set[str], problems: list[str], source: str = "") -> None:
    """The plant's wiring from the components' port declarations (the rest valid or default);
    ``source``, the scenario file, is where a component's files are looked for first."""
    fields = {f.name for f in dataclasses.fields(Scenario)}
    good = {k: v for k, v in values.items() if k in fields and k not in bad and v is not None}
    try:
        draft = Scenario(**good, source=source)
    except (TypeError, ValueError):
        return
    found = plant_problems(draft)
    problems.extend(p for p in found if p not in problems)
    if found:
        bad.add("plant")


def _resolve_network(value: str, base_dir: Path | None, problems: list[str]) -> str:
    if value in SHIPPED_SYSTEMS:
        return value
    p = Path(value)
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    try:
        found = p.is_file()
    except (OSError, ValueError):              # a name too long, a NUL byte
        found = False
    if not found:
        problems.append(f"network: {show(value)} is neither a shipped system "
                        f"({', '.join(SHIPPED_SYSTEMS)}) nor an existing file ({show(str(p))})")
        return value
    return str(p)


def _resolve_checkpoint(values: dict, base_dir: Path | None) -> None:
    """A controller's ``checkpoint`` path is read against the scenario's folder, as ``network`` is.

    A bare name (``ieee118``, a shipped policy) stays as it is.
    """
    ctrl = values.get("controller")
    if base_dir is None or not isinstance(ctrl, ControllerSpec):
        return
    ckpt = ctrl.params.get("checkpoint")
    if not isinstance(ckpt, str) or not ckpt or Path(ckpt).is_absolute():
        return
    if Path(ckpt).suffix or "/" in ckpt or "\\" in ckpt:
        params = {**ctrl.params, "checkpoint": str(base_dir / ckpt)}
        values["controller"] = dataclasses.replace(ctrl, params=FrozenMap(params))


def notes(scenario: Scenario) -> list[str]:
    """What is valid but will not happen as written: said before a run starts, kept in its summary.

    A fault that starts after the run ends (a run shortened with ``--hours``, say)
    does not happen; running it is right, saying nothing is not.
    """
    out = []
    for i, f in enumerate(scenario.faults):
        if f.start_h >= scenario.hours:
            out.append(f"faults[{i}]: {f.generator} fails at {f.start_h} h, after the run ends "
                       f"(hours: {scenario.hours}); this fault does not happen")
    return out
