"""The scenario's schema: frozen dataclasses, one field per key with its docstring and its check.

:mod:`twin.scenario` reads a scenario file into these; this module knows the keys, their
types, defaults and ranges, and nothing else of twin (it imports only :mod:`twin.errors`):
the references a scenario makes (its controller, its network, the units its faults name,
the components' own checks) are checked by :mod:`twin.checks` and built by
:mod:`twin.build`, which both work from these classes. :func:`read_fields` turns a
mapping into a dataclass's field values, collecting every problem with its key path.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import typing
from dataclasses import dataclass, field
from datetime import date, datetime
from typing import Any, Callable, Iterator, Mapping

from twin.errors import TwinError


class ScenarioError(TwinError, ValueError):
    """Everything wrong with a scenario, one ``path: problem`` per line."""

    def __init__(self, problems: list[str], source: str | None = None) -> None:
        self.problems = list(problems)
        self.source = source
        head = f"{source}: " if source else ""
        n = len(self.problems)
        super().__init__(f"{head}{n} problem{'s' if n != 1 else ''} in the scenario:\n"
                         + "\n".join(f"  - {p}" for p in self.problems))


class FrozenMap(Mapping[str, Any]):
    """A read-only mapping (a scenario's parameters): a view that cannot be written through,
    equal to any mapping with the same items, and picklable, so that a scenario can be handed
    to another process (the evaluation protocol beside the year, :func:`twin.run.run_scenario`).
    """

    __slots__ = ("_data",)

    def __init__(self, data: Mapping[str, Any] | None = None) -> None:
        self._data = dict(data or {})

    def __getitem__(self, key: str) -> Any:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __repr__(self) -> str:
        return f"FrozenMap({self._data!r})"

    def __reduce__(self):
        return FrozenMap, (self._data,)


# -- checks of one value, named in the field declarations ---------------------------------------
Check = Callable[[Any], "str | list[str] | None"]
"""A value's check: None where it is fine, else what is wrong (one problem or several)."""


def at_least(low: float) -> Check:
    return lambda v: None if v >= low else f"must be >= {low}, got {v}"


def within(low: float, high: float) -> Check:
    return lambda v: None if low <= v <= high else f"must be in {low}..{high}, got {v}"


def above(low: float, high: float | None = None) -> Check:
    def check(v) -> str | None:
        if v > low and (high is None or v <= high):
            return None
        return f"must be in ({low}, {high}], got {v}" if high is not None \
            else f"must be > {low}, got {v}"
    return check


def one_of(*choices: str) -> Check:
    return lambda v: None if v in choices else \
        f"must be {', '.join(choices[:-1])} or {choices[-1]}, got {show(v)}"


NAME_MAX = 64
_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


def plain_name(v: str) -> str | None:
    """A scenario name becomes a folder name: a plain name, never a path."""
    if v == "":
        return None
    if len(v) > NAME_MAX:
        return f"must be at most {NAME_MAX} characters, got {len(v)}"
    if not _PLAIN_NAME.fullmatch(v) or ".." in v:
        return (f"must be a plain name (letters, digits, '_', '-', '.', '+'; no path "
                f"separators or '..'), got {show(v)}; the results folder is chosen with --out")
    return None


def a_date(v) -> str | None:
    """A calendar day: YAML's ``2019-01-01`` (a date), or the same as a string."""
    if isinstance(v, date) and not isinstance(v, datetime):
        return None
    if isinstance(v, str):
        try:
            date.fromisoformat(v)
            return None
        except ValueError:
            pass
    return f"expected a date as YYYY-MM-DD (2019-01-01), got {show(v)}"


def show(value: Any, n: int = 80) -> str:
    """A value as a message shows it: its repr, cut to ``n`` characters."""
    text = repr(value)
    return text if len(text) <= n else text[:n - 3] + "..."


def each_of(items, known: tuple[str, ...]) -> list[str]:
    return [f"[{i}]: unknown table {show(t)}; known: {', '.join(known)}"
            for i, t in enumerate(items) if t not in known]


def unknown_key(path: str, key: str, known) -> str:
    near = difflib.get_close_matches(key, list(known), n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    return f"{path}: unknown key{hint}; known: {', '.join(sorted(known))}"


def _doc(text: str, default: Any = dataclasses.MISSING, check=None, **kw) -> Any:
    """A field with its docstring and, optionally, its range check (value -> problem or None)."""
    meta = {"doc": text, "check": check}
    if default is dataclasses.MISSING and "default_factory" not in kw:
        return field(metadata=meta, **kw)
    return field(default=default, metadata=meta, **kw)


MAX_HOURS = 10 * 8760
"""Hours one run may simulate: ten years."""
TABLES = ("metrics", "buses", "generators", "renewables", "branches", "devices")


@dataclass(frozen=True)
class ModelSpec:
    """A component section: which model, and the keyword arguments it gets."""

    model: str
    params: Mapping[str, Any] = field(default_factory=lambda: FrozenMap())


@dataclass(frozen=True)
class ControllerSpec:
    name: str = _doc("alias (nominal, ...) or 'module:Class'", "nominal")
    params: Mapping[str, Any] = _doc("keyword arguments of the controller",
                                     default_factory=lambda: FrozenMap())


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
                                   "renewables, branches, devices (the plant's devices: a "
                                   "battery's p_mw, soc, ...)",
                                   ("metrics", "buses", "generators", "renewables"),
                                   lambda v: each_of(v, TABLES))
    format: str = _doc("parquet or csv", "parquet", one_of("parquet", "csv"))
    plots: bool = _doc("write the PNG plots", True)
    checkpoint_every_h: int = _doc("hours between checkpoints (0: none)", 1000, at_least(0))
    start_date: date = _doc("calendar day of hour 0 of the year (the tables' timestamp: this day "
                            "00:00 plus start_hour plus t_h); 2018-01-01, a Monday as the "
                            "RTS-79 load year's first day is, in a year of 365 days",
                            date(2018, 1, 1), a_date)

    def __post_init__(self) -> None:
        # a quoted "2019-01-01" (or one from JSON) is as good as YAML's unquoted date
        if isinstance(self.start_date, str):
            object.__setattr__(self, "start_date", date.fromisoformat(self.start_date))


@dataclass(frozen=True)
class PlantComponentSpec:
    """One component of the ``plant`` section: a new role, or one that replaces a default role."""

    name: str
    """Its role: the name connections use (``battery``); a default role's name replaces it."""
    model: str
    """A registered alias (:data:`PLANT_MODELS`) or ``"module:Class"``."""
    params: Mapping[str, Any] = field(default_factory=lambda: FrozenMap())
    """Keyword arguments of its constructor (``name`` and ``net`` are the builder's)."""


@dataclass(frozen=True)
class PlantLinkSpec:
    """One connection of the ``plant`` section: ``{from: src.port, to: dst.port}``, with
    ``delayed: true`` for feedback (last hour's value)."""

    src: str
    src_port: str
    dst: str
    dst_port: str
    delayed: bool = False


@dataclass(frozen=True)
class PlantSpec:
    """The ``plant`` section: components added to (or replacing those of) the default plant, and
    their connections; a connection into an input a default connection feeds replaces it."""

    components: tuple[PlantComponentSpec, ...] = ()
    connections: tuple[PlantLinkSpec, ...] = ()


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
    plant: PlantSpec = field(default_factory=PlantSpec)
    """Components and connections beyond the paper's plant (:mod:`twin.wiring`)."""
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


# -- models each component section can name: the names here, the classes resolved by
# twin.build.model_class (they live in twin.components, which build on this module)
COMPONENT_MODELS = {
    "load": {"rts79": "twin.components.load:Load",
             "replay": "twin.components.replay:ReplayLoad",
             "timeseries": "twin.components.timeseries:TimeSeriesLoad"},
    "wind": {"weibull": "twin.components.wind:WindFarm",
             "replay": "twin.components.replay:ReplayWind",
             "timeseries": "twin.components.timeseries:TimeSeriesWind"},
    "solar": {"lognormal": "twin.components.solar:SolarPV",
              "replay": "twin.components.replay:ReplaySolar",
              "timeseries": "twin.components.timeseries:TimeSeriesSolar"},
}
PLANT_MODELS = {
    "battery": "twin.components.battery:Battery",
    "fmu": "twin.fmu.component:FmuComponent",
}
"""Aliases a ``plant`` section's component may name (or it names ``"module:Class"``), resolved
by :func:`twin.wiring.resolve_component`."""
PLANT_BUILDER_ARGS = {"name", "net"}
"""A plant component's arguments the builder fills, never the scenario."""
BUILDER_ARGS = {"name", "p_rated_mw", "p_peak_mw", "q_peak_mvar", "profile", "names", "base_dir",
                "run_hours"}
"""A component model's arguments the builder fills from the network (and, for the user's
files, from the scenario's folder and hours: :func:`twin.wiring._data_args`), never from the
scenario's section."""


def read_fields(cls, raw: Any, path: str, problems: list[str], skip=frozenset(),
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
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        inner: set[str] = set()
        values = read_fields(hint, value if value is not None else {}, where, problems, bad=inner)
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
            return FrozenMap()
        return FrozenMap(value)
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
