"""What twin checks of an FMU before it runs one, and how its variables map onto twin's ports.

A plant component of model ``fmu`` (:class:`twin.fmu.component.FmuComponent`)::

    battery:
      model: fmu
      params:
        path: fmus/battery-fmi2.fmu          # relative to the scenario's folder, else the
                                             # working directory
        parameters: {e_max_mwh: 2.0}         # FMU parameters, set before initialisation
        validate: true                       # fmpy's validation of the model description
        ports:                               # twin port: the FMU variable(s) behind it
          p_set_mw: p_set_mw                 # one value per scenario: one FMU variable
          p_load_mw: {sum: load_mw, shape: [bus]}           # an input: a vector's sum
          gen_p_mw: {sum: renewable_mw, shape: [gen], over: [W1, S1]}   # some of its entries
          bus_p_mw: {var: p_mw, shape: [bus], at: B18}      # an output: one entry, 0 elsewhere
          p_avail_mw: {shape: [wind]}        # one variable per entry: p_avail_mw_W1, ...
        device: {observe: [soc], settable: [p_set_mw]}      # what a controller sees and sets

An FMU that twin exported (``python -m twin.fmu export``) describes its ports itself (the
``twin`` entry of its ``VendorAnnotations``, :mod:`twin.fmu.names`): ``ports`` may then be left
out. A port's unit is the FMU variable's declared unit; a ``unit:`` in the mapping must agree
with it (or stands in for a variable that declares none). Causality is the variable's.

:func:`plan_fmu` runs every check an FMU gets on the way in, before anything is built: the
file exists and is an FMU; fmpy's validation of its model description; it supports
co-simulation (FMI 2.0 or 3.0); a binary for this platform is inside; each mapped variable
exists, with the causality its use needs, a type twin can exchange, and the port's unit;
the parameters given exist and are parameters. Problems are collected and raised together
in one ValueError, each naming the FMU and the variable or port.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence
from xml.etree import ElementTree

import fmpy
from fmpy.validation import validate_fmu

from twin.components.base import Device, Port
from twin.fmu.names import ANNOTATION_TOOL, check_record

__all__ = ["FmuPlan", "Mapped", "find_fmu", "plan_fmu"]

NUMERIC = {"Real", "Float64", "Float32", "Integer", "Int32", "Int64", "Boolean"}
"""FMU variable types twin exchanges (as float64 arrays)."""
_AXES = ("bus", "gen", "thermal", "wind", "pv", "branch", "unit")


@dataclass(frozen=True)
class Mapped:
    """One twin port of an FMU component and the FMU variables behind it.

    ``how``: ``one`` (a port of one value per scenario and one variable), ``each`` (one
    variable per entry, :func:`twin.fmu.names.scalar_names`), ``sum`` (an input whose
    entries, or those named in ``over``, are added into one FMU input), ``at`` (an output
    that is one FMU output at the entry ``at``, 0 elsewhere).
    """

    port: Port
    how: str
    var: str = ""
    """The FMU variable (``one``, ``sum``, ``at``); the name pattern's stem for ``each``."""
    over: tuple[str, ...] = ()
    at: str = ""
    unit_kind: str | None = None
    labels: tuple[tuple[str, ...], ...] | None = None
    """An exported FMU's own labels per axis; None: from the network at build."""
    names: tuple[str, ...] | None = None
    """An exported FMU's own variable names of the port, in order (its annotation's
    ``variables``: an output that shares an input's name is ``<port>_out_<label>``); None:
    :func:`twin.fmu.names.scalar_names` of ``var`` and the labels."""


@dataclass(frozen=True)
class FmuPlan:
    """An FMU checked and mapped: what :class:`~twin.fmu.component.FmuComponent` runs."""

    path: Path
    md: Any = field(repr=False)
    """fmpy's ModelDescription."""
    version: int
    """FMI major version, 2 or 3."""
    mapped: tuple[Mapped, ...]
    parameters: Mapping[str, Any]
    device: Device | None
    variables: Mapping[str, Any] = field(repr=False)
    """fmpy's ModelVariable by name."""

    @property
    def model_identifier(self) -> str:
        return self.md.coSimulation.modelIdentifier

    @property
    def can_save_state(self) -> bool:
        cs = self.md.coSimulation
        return bool(cs.canGetAndSetFMUstate and cs.canSerializeFMUstate)

    @property
    def ports(self) -> tuple[Port, ...]:
        return tuple(m.port for m in self.mapped)


def find_fmu(path: Any, base_dir: Path | None) -> Path:
    """The FMU file ``path`` names: relative to ``base_dir`` (the scenario's folder), else to the
    working directory; a ValueError names both places tried."""
    if not isinstance(path, (str, Path)) or not str(path):
        raise ValueError(f"path: expected the FMU's file name, got {path!r}")
    p = Path(path)
    tried = [p] if p.is_absolute() else ([base_dir / p] if base_dir else []) + [Path.cwd() / p]
    for candidate in tried:
        if candidate.is_file():
            return candidate
    hint = (" (build it with: python -m twin.fmu build-battery)"
            if p.name.startswith("battery-fmi") else "")
    raise ValueError(f"path: FMU not found: {path} (looked in {', '.join(str(t.parent) for t in tried)})"
                     f"{hint}")


def _platform_binary(path: Path, md, version: int) -> str | None:
    """The binary this platform needs, or None where it is inside the FMU."""
    plat = fmpy.platform if version == 2 else fmpy.platform_tuple
    ext = {"linux": ".so", "darwin": ".dylib", "windows": ".dll"}.get(fmpy.system, ".so")
    need = f"binaries/{plat}/{md.coSimulation.modelIdentifier}{ext}"
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
    if need in names:
        return None
    others = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and
                     n.count("/") >= 2 and n.split("/")[1]})
    return (f"has no binary for this platform ({need}); it has "
            f"{', '.join(others) or 'no binaries at all'}")


def _annotation(path: Path) -> list[dict] | None:
    """twin's description of an exported FMU's ports (VendorAnnotations), or None."""
    with zipfile.ZipFile(path) as zf:
        root = ElementTree.fromstring(zf.read("modelDescription.xml"))
    for tool in root.iter("Tool"):
        if tool.get("name") == ANNOTATION_TOOL:
            texts = [tool.text or ""] + [e.text or "" for e in tool.iter()]
            text = next((t for t in texts if t.strip()), "")
            records = json.loads(text)
            for r in records:
                check_record(r)
            return records
    return None


def read_checked(path: Path, validate: bool = True) -> tuple[Any, int]:
    """fmpy's model description of the FMU at ``path`` after the checks that need nothing but
    the file; a ValueError says what is wrong. ``validate=False`` leaves out fmpy's validation
    of the model description (for an FMU known to run that does not pass it), not the rest."""
    try:
        with zipfile.ZipFile(path) as zf:
            if "modelDescription.xml" not in zf.namelist():
                raise ValueError("it has no modelDescription.xml")
    except zipfile.BadZipFile:
        raise ValueError("not an FMU (not a zip archive)") from None
    try:
        md = fmpy.read_model_description(str(path), validate=False)
    except Exception as exc:            # fmpy's parser on a damaged description
        raise ValueError(f"its model description cannot be read: {type(exc).__name__}: "
                         f"{exc}") from None
    version = int(str(md.fmiVersion).split(".")[0])
    if version not in (2, 3):
        raise ValueError(f"FMI {md.fmiVersion}: twin runs FMI 2.0 and 3.0 co-simulation FMUs")
    if md.coSimulation is None:
        raise ValueError("it supports model exchange only; twin steps co-simulation FMUs "
                         "(export it for co-simulation)")
    try:
        problems = validate_fmu(str(path)) if validate else []
    except Exception as exc:
        problems = [f"{type(exc).__name__}: {exc}"]
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise ValueError("its model description does not validate: " + "; ".join(
            str(p) for p in problems[:3]) + more + (" (validate: false in the component's "
                                                     "params runs it all the same)"))
    missing = _platform_binary(path, md, version)
    if missing:
        raise ValueError(missing)
    return md, version


def _mapped_entry(port: str, entry: Any, var_of: Mapping[str, Any], problems: list[str]  # noqa: C901 (one check per key of a mapping entry)
                  ) -> Mapped | None:
    """One entry of ``ports``; ``var_of``: the FMU's variables by name."""
    where = f"ports.{port}"
    if isinstance(entry, str):
        entry = {"var": entry}
    if not isinstance(entry, Mapping):
        problems.append(f"{where}: expected an FMU variable's name or a mapping (var, sum, "
                        f"at, shape, over, unit, unit_kind), got {entry!r}")
        return None
    known = {"var", "sum", "at", "shape", "over", "unit", "unit_kind"}
    for key in entry:
        if key not in known:
            problems.append(f"{where}.{key}: unknown key; known: {', '.join(sorted(known))}")
    shape = tuple(entry.get("shape") or ())
    if len(shape) > 1 or any(a not in _AXES for a in shape):
        problems.append(f"{where}.shape: expected [] or one axis of {', '.join(_AXES)}, "
                        f"got {list(shape)}")
        return None
    unit_kind = entry.get("unit_kind")
    if shape == ("unit",) and unit_kind not in ("thermal", "wind", "pv"):
        problems.append(f"{where}.unit_kind: the unit axis needs the kind of its units "
                        "(thermal, wind or pv)")
        return None
    if "sum" in entry:
        how, var, causality = "sum", entry["sum"], "input"
        if not shape:
            problems.append(f"{where}.sum: a sum needs a vector port (shape: [bus], ...)")
            return None
    elif "at" in entry:
        how, var, causality = "at", entry.get("var", ""), "output"
        if not shape or not var:
            problems.append(f"{where}.at: 'at' needs a vector port (shape) and the FMU output "
                            "(var)")
            return None
    elif shape:
        how, var, causality = "each", entry.get("var", port), ""
    else:
        how, var, causality = "one", entry.get("var", port), ""
    if how == "each":
        family = [v for n, v in var_of.items() if n.startswith(f"{var}_")]
        if not family:
            problems.append(f"{where}: the FMU has no variables {var}_<label> (one per entry "
                            f"of {shape[0]})")
            return None
        kinds = {v.causality for v in family}
        if len(kinds) > 1 or not kinds <= {"input", "output"}:
            problems.append(f"{where}: the FMU variables {var}_* are {', '.join(sorted(kinds))}; "
                            "a port maps onto inputs or outputs")
            return None
        unit = _unit_of(family[0], entry.get("unit"), f"{where} ({family[0].name!r})", problems)
        if unit is None:
            return None
        return Mapped(Port(port, unit, kinds.pop(), shape), how, str(var), unit_kind=unit_kind)
    mv = var_of.get(var)
    if mv is None:
        problems.append(f"{where}: the FMU has no variable {var!r}")
        return None
    causality = causality or mv.causality
    if mv.causality != causality or causality not in ("input", "output"):
        problems.append(f"{where}: FMU variable {var!r} is {mv.causality}; "
                        + (f"a {how} port needs an {causality}" if how in ("sum", "at")
                           else "a port maps onto an input or an output"))
        return None
    unit = _unit_of(mv, entry.get("unit"), f"{where} ({var!r})", problems)
    if unit is None:
        return None
    over = tuple(str(x) for x in entry.get("over") or ())
    at = str(entry.get("at", ""))
    return Mapped(Port(port, unit, causality, shape), how, str(var), over, at, unit_kind)


def _unit_of(mv, given: Any, where: str, problems: list[str]) -> str | None:
    if mv.type not in NUMERIC:
        problems.append(f"{where}: type {mv.type}; twin exchanges Real, Float64, Integer and "
                        "Boolean variables")
        return None
    declared = mv.unit or (mv.declaredType.unit if mv.declaredType is not None and
                           getattr(mv.declaredType, "unit", None) else None)
    if declared and given is not None and str(given) != declared:
        problems.append(f"{where}: unit mismatch: the FMU declares {declared!r}, the mapping "
                        f"says {given!r}")
        return None
    if declared:
        return str(declared)
    if given is None:
        problems.append(f"{where}: the FMU variable declares no unit; give unit: in the mapping")
        return None
    return str(given)


def _from_annotation(records: list[dict], variables: Mapping, problems: list[str]
                     ) -> list[Mapped]:
    out = []
    for r in records:
        labels = tuple(tuple(x) for x in r["labels"])
        missing = [v for v in r["variables"] if v not in variables]
        if missing:
            problems.append(f"twin annotation: port {r['name']!r} names variables the FMU does "
                            f"not have: {', '.join(missing[:3])}")
            continue
        port = Port(r["name"], r["unit"], r["causality"], tuple(r["shape"]), r.get("description", ""))
        out.append(Mapped(port, "each" if r["shape"] else "one", r["variables"][0] if not
                          r["shape"] else r["name"], labels=labels,
                          names=tuple(r["variables"])))
    return out


def plan_fmu(params: Mapping[str, Any], base_dir: Path | None) -> FmuPlan:
    """Check the FMU a component's ``params`` name and map its ports (see the module docstring);
    one ValueError lists every problem, each naming the FMU."""
    path = find_fmu(params.get("path"), base_dir)
    validate = params.get("validate", True)
    if not isinstance(validate, bool):
        raise ValueError(f"validate: expected true or false, got {validate!r}")
    try:
        md, version = read_checked(path, validate)
    except ValueError as exc:
        raise ValueError(f"path: FMU {path}: {exc}") from None
    variables = {v.name: v for v in md.modelVariables}
    problems: list[str] = []
    raw_ports = params.get("ports")
    if raw_ports is None:
        records = _annotation(path)
        if records is None:
            raise ValueError(f"ports: FMU {path} does not describe its ports for twin (it was not "
                             "exported by twin); map them: ports: {twin_port: fmu_variable, ...}")
        mapped = _from_annotation(records, variables, problems)
    elif not isinstance(raw_ports, Mapping) or not raw_ports:
        raise ValueError(f"ports: expected a mapping of twin port: FMU variable, got {raw_ports!r}")
    else:
        mapped = [m for name, entry in raw_ports.items()
                  if (m := _mapped_entry(str(name), entry, variables, problems)) is not None]
    given = params.get("parameters") or {}
    if not isinstance(given, Mapping):
        problems.append(f"parameters: expected a mapping of FMU parameter: value, got {given!r}")
        given = {}
    for key, value in given.items():
        mv = variables.get(key)
        if mv is None:
            problems.append(f"parameters.{key}: the FMU has no variable {key!r}")
        elif mv.causality not in ("parameter", "structuralParameter"):
            problems.append(f"parameters.{key}: FMU variable {key!r} is {mv.causality}, not a "
                            "parameter")
        elif mv.type not in NUMERIC or isinstance(value, bool) != (mv.type == "Boolean") or \
                not isinstance(value, (int, float)):
            problems.append(f"parameters.{key}: expected a {mv.type} value, got {value!r}")
    device = _device(params.get("device"), mapped, problems)
    if problems:
        raise ValueError("; ".join(f"FMU {path.name}: {p}" for p in problems))
    return FmuPlan(path, md, version, tuple(mapped), dict(given), device, variables)


def _device(raw: Any, mapped: Sequence[Mapped], problems: list[str]) -> Device | None:
    if raw is None:
        return None
    if not isinstance(raw, Mapping) or set(raw) - {"observe", "settable"}:
        problems.append(f"device: expected {{observe: [outputs], settable: [inputs]}}, got {raw!r}")
        return None
    names = {m.port.name for m in mapped}
    for side in ("observe", "settable"):
        for n in raw.get(side) or ():
            if n not in names:
                problems.append(f"device.{side}: {n!r} is no port of this FMU component; ports: "
                                f"{', '.join(sorted(names))}")
    return Device(tuple(raw.get("observe") or ()), tuple(raw.get("settable") or ()))
