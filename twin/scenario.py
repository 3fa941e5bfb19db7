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

Every section and key is optional except ``network``; the defaults are the
paper's (Table parameters). Component sections pass their keys to the model's
class (:mod:`twin.components`): its keyword arguments are the keys a section
accepts, checked here by name and by type.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

from twin.checks import (above, check_references, at_least, check_keywords, each_of, one_of, plain_name, show,
                         unknown_key, within)
from twin.errors import TwinError
from twin.safeyaml import YamlError, load_yaml


class ScenarioError(TwinError, ValueError):
    """Everything wrong with a scenario, one ``path: problem`` per line."""

    def __init__(self, problems: list[str], source: str | None = None) -> None:
        self.problems = list(problems)
        self.source = source
        head = f"{source}: " if source else ""
        n = len(self.problems)
        super().__init__(f"{head}{n} problem{'s' if n != 1 else ''} in the scenario:\n"
                         + "\n".join(f"  - {p}" for p in self.problems))


def _doc(text: str, default: Any = dataclasses.MISSING, check=None, **kw) -> Any:
    """A field with its docstring and, optionally, its range check (value -> problem or None)."""
    meta = {"doc": text, "check": check}
    if default is dataclasses.MISSING and "default_factory" not in kw:
        return field(metadata=meta, **kw)
    return field(default=default, metadata=meta, **kw)


MAX_HOURS = 10 * 8760
"""Hours one run may simulate: ten years."""
TABLES = ("metrics", "buses", "generators", "renewables", "branches")


@dataclass(frozen=True)
class ModelSpec:
    """A component section: which model, and the keyword arguments it gets."""

    model: str
    params: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class ControllerSpec:
    name: str = _doc("alias (nominal, ...) or 'module:Class'", "nominal")
    params: Mapping[str, Any] = _doc("keyword arguments of the controller",
                                     default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class ThermalSpec:
    ramp_fraction: float = _doc("ramp limit per hour, fraction of rated power (Sec. II-C)", 0.25,
                                above(0, 1))
    min_up_h: int = _doc("minimum up time, hours", 4, at_least(1))
    min_down_h: int = _doc("minimum down time, hours", 4, at_least(1))
    cost_a: float = _doc("quadratic cost coefficient a, $/MW^2h (Eq. thermal_gen_cost)", 0.0175)
    cost_b: float = _doc("linear cost coefficient b, $/MWh", 1.75)
    cost_c: float = _doc("constant cost coefficient c, $/h", 0.0)
    initial_on: bool = _doc("units committed at the start", True)


@dataclass(frozen=True)
class CostSpec:
    reserve: float = _doc("c^r of wind and PV (Eqs. wind_reserve_cost, solar_reserve_cost)", 1.5,
                         at_least(0))
    penalty: float = _doc("c^p of wind and PV (Eqs. wind/solar penalty cost)", 3.0, at_least(0))


@dataclass(frozen=True)
class RewardSpec:
    w_vol: float = _doc("weight of voltage control (Eq. reward_func)", 1.0)
    w_rer: float = _doc("weight of renewable accommodation", 1.0)
    w_gen: float = _doc("weight of generation cost", 0.01)
    penalty: float = _doc("added once per violated constraint class", -10.0)


@dataclass(frozen=True)
class PowerFlowSpec:
    method: str = _doc("auto, radial or newton", "auto", one_of("auto", "radial", "newton"))
    tol_mva: float = _doc("largest allowed bus mismatch, MVA", 1e-8, above(0))
    max_iter: int = _doc("Newton iterations at most", 20, within(1, 1000))
    enforce_q_limits: bool = _doc("hold units at their q limits (PV->PQ) instead of penalising",
                                  False)


@dataclass(frozen=True)
class FaultSpec:
    generator: str = _doc("name of the failing unit (system file)")
    start_h: int = _doc("hour of the run at which it fails (0 = first hour)",
                        check=at_least(0))
    duration_h: int = _doc("hours until it is repaired", 1, at_least(1))


@dataclass(frozen=True)
class EvaluationSpec:
    episodes: int = _doc("N_eval, episodes from random start hours (Sec. IV-A-2)", 100,
                         within(1, 100_000))
    episode_hours: int = _doc("T_end, hours per episode", 100, within(1, 8760))
    seed: int = _doc("seed of the start hours and of the episodes' weather", 0,
                     within(0, 2 ** 63 - 1))


@dataclass(frozen=True)
class ComparisonSpec:
    controllers: tuple[ControllerSpec, ...] = _doc(
        "controllers that python -m twin.compare puts side by side (names or "
        "{name, params})", ())


@dataclass(frozen=True)
class OutputSpec:
    tables: tuple[str, ...] = _doc("hourly tables to write: metrics, buses, generators, "
                                   "renewables, branches",
                                   ("metrics", "buses", "generators", "renewables"),
                                   lambda v: each_of(v, TABLES))
    format: str = _doc("parquet or csv", "parquet", one_of("parquet", "csv"))
    plots: bool = _doc("write the PNG plots", True)
    checkpoint_every_h: int = _doc("hours between checkpoints (0: none)", 1000, at_least(0))


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; see the module docstring for the file format."""

    network: str = _doc("system name (ieee33, ieee69, ieee118) or system YAML path")
    name: str = _doc("a plain name; the default results folder is results/<name>", "",
                     plain_name)
    description: str = _doc("free text", "")
    start_hour: int = _doc("hour of the year of the first step (0 = 1 January 00:00)", 0,
                           within(0, 8759))
    hours: int = _doc("hours to simulate", 8760, within(1, MAX_HOURS))
    seed: int = _doc("seed of scenario 0; scenario b uses seed + b", 0, within(0, 2 ** 63 - 1))
    scenarios: int = _doc("B, weather-and-load years stepped together", 1, within(1, 10_000))
    controller: ControllerSpec = field(default_factory=ControllerSpec)
    load: ModelSpec = field(default_factory=lambda: ModelSpec("rts79"))
    wind: ModelSpec = field(default_factory=lambda: ModelSpec("weibull"))
    solar: ModelSpec = field(default_factory=lambda: ModelSpec("lognormal"))
    thermal: ThermalSpec = field(default_factory=ThermalSpec)
    costs: CostSpec = field(default_factory=CostSpec)
    reward: RewardSpec = field(default_factory=RewardSpec)
    power_flow: PowerFlowSpec = field(default_factory=PowerFlowSpec)
    faults: tuple[FaultSpec, ...] = ()
    evaluation: EvaluationSpec = field(default_factory=EvaluationSpec)
    comparison: ComparisonSpec = field(default_factory=ComparisonSpec)
    outputs: OutputSpec = field(default_factory=OutputSpec)
    source: str = ""
    """The file it was read from (set by :func:`load_scenario`)."""

    def replace(self, **changes) -> "Scenario":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain data (for the summary and for checking a resumed run is the same run)."""
        def plain(x):
            if dataclasses.is_dataclass(x):
                return {f.name: plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
            if isinstance(x, Mapping):
                return {k: plain(v) for k, v in x.items()}
            if isinstance(x, (list, tuple)):
                return [plain(v) for v in x]
            return x
        return plain(self)


# -- models each component section can name (resolved lazily: the classes live in twin.components)
COMPONENT_MODELS = {
    "load": {"rts79": "twin.components.load:Load",
             "replay": "twin.components.replay:ReplayLoad"},
    "wind": {"weibull": "twin.components.wind:WindFarm",
             "replay": "twin.components.replay:ReplayWind"},
    "solar": {"lognormal": "twin.components.solar:SolarPV",
              "replay": "twin.components.replay:ReplaySolar"},
}
# arguments the builder fills from the network, never from the scenario
_BUILDER_ARGS = {"name", "p_rated_mw", "p_peak_mw", "q_peak_mvar", "profile"}


def model_class(section: str, model: str):
    import importlib
    module, _, cls = COMPONENT_MODELS[section][model].partition(":")
    return getattr(importlib.import_module(module), cls)


def load_scenario(path: str | Path, *, cli: Mapping[str, tuple[str, Any]] | None = None,
                  **overrides: Any) -> Scenario:
    """Read and validate a scenario file.

    ``overrides`` replace top-level keys. ``cli`` gives command-line values as
    ``{key path: (flag, value)}`` (``{"evaluation.episode_hours": ("--episode-hours", 24)}``);
    a problem with such a value is reported against its flag, not the file. A
    ``controller.name`` from the command line keeps the file's controller
    parameters where it names the same controller (they belong to it) and drops them otherwise.
    """
    path = Path(path)
    if not path.is_file():
        raise ScenarioError([f"scenario file not found: {path}"])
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
    sections = {}
    for key in ("load", "wind", "solar"):
        if key in data:
            n = len(problems)
            sections[key] = _model_spec(key, data.pop(key), problems)
            if len(problems) > n or sections[key] is None:
                bad.add(key)
    if "controller" in data and isinstance(data["controller"], str):
        data["controller"] = {"name": data["controller"]}
    comp = data.get("comparison")
    if isinstance(comp, dict) and isinstance(comp.get("controllers"), list):
        data["comparison"] = {**comp, "controllers": [
            {"name": c} if isinstance(c, str) else c for c in comp["controllers"]]}
    values = _build(Scenario, data, "", problems, skip={"source"}, bad=bad)
    values.update({k: v for k, v in sections.items() if v is not None})
    if isinstance(values.get("network"), str) and "network" not in bad:
        n = len(problems)
        values["network"] = _resolve_network(values["network"], base_dir, problems)
        if len(problems) > n:
            bad.add("network")
    _resolve_checkpoint(values, base_dir)
    check_references(values, bad, problems)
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
    check_keywords(section, model_class(section, model), raw, problems, skip=_BUILDER_ARGS)
    return ModelSpec(model, MappingProxyType(raw))


def _build(cls, raw: Any, path: str, problems: list[str], skip=frozenset(),
           bad: set[str] | None = None) -> dict:
    """Field values of dataclass ``cls`` from ``raw``: keys, types and each field's range.

    ``bad`` collects the keys that had a problem (their values are not to be used further).
    """
    bad = set() if bad is None else bad
    if not isinstance(raw, dict):
        problems.append(f"{path or 'top level'}: expected a mapping, got {type(raw).__name__}")
        bad.add("")
        return {}
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in skip}
    out = {}
    for key, value in raw.items():
        where = f"{path}.{key}" if path else str(key)
        if key not in fields:
            problems.append(unknown_key(where, str(key), fields))
            bad.add(str(key))
            continue
        n = len(problems)
        out[key] = _convert(hints[key], value, where, problems)
        check = fields[key].metadata.get("check")
        if len(problems) == n and check is not None:
            msgs = check(out[key]) or []
            for msg in [msgs] if isinstance(msgs, str) else msgs:
                problems.append(f"{where}{msg}" if msg.startswith("[") else f"{where}: {msg}")
        if len(problems) > n:
            bad.add(key)
    for name, f in fields.items():
        if name not in out and f.default is dataclasses.MISSING \
                and f.default_factory is dataclasses.MISSING:
            problems.append(f"{path + '.' if path else ''}{name}: required key is missing")
            bad.add(name)
    return out


def _convert(hint, value, where: str, problems: list[str]):
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        inner: set[str] = set()
        values = _build(hint, value if value is not None else {}, where, problems, bad=inner)
        if inner:
            return None
        return hint(**values)
    if origin is tuple:
        (item,) = typing.get_args(hint)[:1]
        if not isinstance(value, list):
            problems.append(f"{where}: expected a list, got {show(value)}")
            return ()
        return tuple(_convert(item, v, f"{where}[{i}]", problems) for i, v in enumerate(value))
    if origin in (Mapping, dict) or hint is Mapping:
        if not isinstance(value, dict):
            problems.append(f"{where}: expected a mapping, got {show(value)}")
            return MappingProxyType({})
        return MappingProxyType(dict(value))
    if hint is bool:
        if not isinstance(value, bool):
            problems.append(f"{where}: expected true or false, got {show(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            problems.append(f"{where}: expected an integer, got {show(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.append(f"{where}: expected a number, got {show(value)}")
            return value
        if not math.isfinite(value):
            problems.append(f"{where}: expected a finite number, got {show(value)}")
            return value
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            problems.append(f"{where}: expected a string, got {show(value)}")
        return value
    return value


def _resolve_network(value: str, base_dir: Path | None, problems: list[str]) -> str:
    from twin.grid import SHIPPED_SYSTEMS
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
        values["controller"] = dataclasses.replace(ctrl, params=MappingProxyType(params))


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
