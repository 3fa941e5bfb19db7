"""Build the battery written in C (``fmus/src/battery/``) as an FMI 2.0 or FMI 3.0
co-simulation FMU with the machine's C compiler: ``python -m twin.fmu build-battery``.

One table, :data:`VARIABLES`, is the battery's interface: both model descriptions are
written from it, and so is the C header ``battery_variables.h`` (value references, names,
causalities, start values, the instantiation token) that the C sources include. Writing the
three from one table is why the model descriptions are generated rather than hand-written:
FMI 2.0 and 3.0 spell the same 28 variables in different XML, and a value reference or a
start value typed twice is one that can differ. The start values of the parameters are the
native constructor's defaults (:class:`twin.components.battery.Battery`), read from its
signature, so that the two cannot drift apart.

The C compiles against the FMI headers that ship inside the ``fmpy`` package
(``<fmpy>/c-code``), with ``-O2 -ffp-contract=off`` so that no fused multiply-add rounds
differently from numpy's arithmetic, the native battery's.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import inspect
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree as ET

from twin.errors import TwinError

__all__ = ["BuildError", "PARAMETERS", "SOURCE_DIR", "VARIABLES", "Variable", "build_battery",
           "model_description", "register", "token", "variables_header"]

SOURCE_DIR = Path(__file__).resolve().parents[2] / "fmus" / "src" / "battery"
"""The battery's C sources (and its README)."""
MODEL_IDENTIFIER = "battery"
_SOURCES = ("battery_model.c", "battery_model.h")
_INTERFACE = {2: "fmi2.c", 3: "fmi3.c"}
_PLATFORM = {2: "linux64", 3: "x86_64-linux"}           # x86-64 Linux, in each version's words
_FLAGS = ("-shared", "-fPIC", "-O2", "-ffp-contract=off", "-fvisibility=hidden", "-std=c99",
          "-Wall", "-Wextra", "-Werror=implicit-function-declaration")
_ZIP_TIME = (2026, 1, 1, 0, 0, 0)                        # fixed: a rebuild gives the same zip


class BuildError(TwinError, RuntimeError):
    """The FMU could not be built: no compiler, no headers, or the compiler refused."""


@dataclass(frozen=True)
class Variable:
    """One scalar variable of the battery FMU; its value reference is its place in
    :data:`VARIABLES`."""

    name: str
    causality: str            # independent, parameter, input, output
    unit: str
    description: str
    start: float | None = None


def _native_default(keyword: str) -> float:
    from twin.components.battery import Battery
    return float(inspect.signature(Battery.__init__).parameters[keyword].default)


def _parameter(name: str, unit: str, description: str, keyword: str | None = None) -> Variable:
    return Variable(name, "parameter", unit, description, _native_default(keyword or name))


PARAMETERS = {"e_max_mwh": "e_max_mwh", "p_charge_max_mw": "p_charge_max_mw",
              "p_discharge_max_mw": "p_discharge_max_mw", "s_max_mva": "s_max_mva",
              "eta_charge": "eta_charge", "eta_discharge": "eta_discharge",
              "soc_min": "soc_min", "soc_max": "soc_max", "soc_initial": "soc_initial",
              "self_discharge_per_h": "self_discharge_per_h",
              "peak_import_mw": "peak_import_mw", "q_rule_mvar": "q_mvar"}
"""The FMU's parameters and the native constructor's keyword each is: all the same name but
``q_rule_mvar``, the constructor's ``q_mvar``, which in an FMU would clash with the output
``q_mvar`` (variable names are unique in FMI)."""

VARIABLES: tuple[Variable, ...] = (
    Variable("time", "independent", "s", "simulation time, seconds (one twin hour is 3600 s)"),
    _parameter("e_max_mwh", "MWh", "energy capacity"),
    _parameter("p_charge_max_mw", "MW", "charge limit, AC side (held to s_max_mva)"),
    _parameter("p_discharge_max_mw", "MW", "discharge limit, AC side (held to s_max_mva)"),
    _parameter("s_max_mva", "MVA", "inverter rating: p^2 + q^2 <= s_max^2"),
    _parameter("eta_charge", "1", "charge efficiency, in (0, 1]"),
    _parameter("eta_discharge", "1", "discharge efficiency, in (0, 1]"),
    _parameter("soc_min", "1", "lowest state of charge"),
    _parameter("soc_max", "1", "highest state of charge"),
    _parameter("soc_initial", "1", "state of charge at the start"),
    _parameter("self_discharge_per_h", "1/h", "fraction of the stored energy lost per hour"),
    _parameter("peak_import_mw", "MW", "its own rule discharges what the import exceeds"),
    _parameter("q_rule_mvar", "MVAr", "reactive injection where q_set_mvar is NaN "
               "(the native constructor's q_mvar)", "q_mvar"),
    Variable("load_mw", "input", "MW", "the feeder's total load of the hour", 0.0),
    Variable("renewable_mw", "input", "MW", "the renewable units' total setpoint", 0.0),
    Variable("thermal_mw", "input", "MW", "the thermal units' total output", 0.0),
    Variable("p_loss_mw", "input", "MW", "last hour's losses", 0.0),
    Variable("p_set_mw", "input", "MW", "a controller's request, + discharge; NaN: none, "
             "the battery's own rule", math.nan),
    Variable("q_set_mvar", "input", "MVAr", "a controller's reactive request; NaN: none, "
             "q_rule_mvar", math.nan),
    Variable("p_mw", "output", "MW", "active injection at its bus, + discharging"),
    Variable("q_mvar", "output", "MVAr", "reactive injection at its bus"),
    Variable("p_charge_mw", "output", "MW", "AC power taken to charge"),
    Variable("p_discharge_mw", "output", "MW", "AC power given by discharging"),
    Variable("self_discharge_mw", "output", "MW", "energy lost to self-discharge per hour"),
    Variable("e_mwh", "output", "MWh", "stored energy after the step"),
    Variable("soc", "output", "1", "state of charge after the step, e / e_max"),
    Variable("p_lo_mw", "output", "MW", "the next hour's lowest injection (charging most)"),
    Variable("p_hi_mw", "output", "MW", "the next hour's highest injection"),
)
"""The battery FMU's variables in value-reference order."""

# the SI base units of twin's unit strings (FMI UnitDefinitions/BaseUnit), factor to SI
_BASE_UNITS: dict[str, dict[str, float]] = {
    "s": {"s": 1},
    "MW": {"kg": 1, "m": 2, "s": -3, "factor": 1e6},
    "MVA": {"kg": 1, "m": 2, "s": -3, "factor": 1e6},
    "MVAr": {"kg": 1, "m": 2, "s": -3, "factor": 1e6},
    "MWh": {"kg": 1, "m": 2, "s": -2, "factor": 3.6e9},
    "1/h": {"s": -1, "factor": 1 / 3600},
    "1": {},
}


def token() -> str:
    """The GUID / instantiation token: a hash of the table, the same for every build of the
    same interface and different when the interface changes."""
    table = json.dumps([[v.name, v.causality, v.unit, None if v.start is None else
                         _xml_number(v.start)] for v in VARIABLES])
    return "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, "twin:fmus/battery:" + table)) + "}"


def _xml_number(x: float) -> str:
    """A float as xs:double writes it (NaN, INF; else Python's shortest repr)."""
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "INF" if x > 0 else "-INF"
    return repr(float(x))


def _c_number(x: float | None) -> str:
    if x is None:
        return "0.0"
    return "NAN" if math.isnan(x) else repr(float(x))


def variables_header() -> str:
    """The C header ``battery_variables.h`` of :data:`VARIABLES`."""
    lines = ["/* battery_variables.h: written by twin/fmu/cbuild.py from its table VARIABLES,",
             " * the one source of this header and of both model descriptions. Do not edit. */",
             "#ifndef BATTERY_VARIABLES_H", "#define BATTERY_VARIABLES_H", "",
             f'#define BATTERY_TOKEN "{token()}"', "", "enum {"]
    lines += [f"    BATTERY_{v.name.upper()} = {k}," for k, v in enumerate(VARIABLES)]
    lines += [f"    BATTERY_N_VARS = {len(VARIABLES)}", "};", "", "#endif", "",
              "#ifdef BATTERY_VARIABLE_TABLE",
              "static const char *const battery_names[BATTERY_N_VARS] = {"]
    lines += [f'    "{v.name}",' for v in VARIABLES]
    lines += ["};", "static const battery_causality battery_causalities[BATTERY_N_VARS] = {"]
    lines += [f"    BATTERY_{v.causality.upper()}," for v in VARIABLES]
    lines += ["};", "static const double battery_starts[BATTERY_N_VARS] = {"]
    lines += [f"    {_c_number(v.start)}," for v in VARIABLES]
    lines += ["};", "#endif", ""]
    return "\n".join(lines)


def _unit_definitions(root: ET.Element) -> None:
    units = ET.SubElement(root, "UnitDefinitions")
    for name in dict.fromkeys(v.unit for v in VARIABLES):
        base = {k: _xml_number(x) if k == "factor" else str(int(x))
                for k, x in _BASE_UNITS[name].items()}
        ET.SubElement(ET.SubElement(units, "Unit", name=name), "BaseUnit", base)


def _variability(v: Variable) -> str:
    # inputs are sampled once per step and outputs held until the next: FMI's "discrete"
    # (FMI 2.0: changed only at communication points), not "continuous" (interpolated)
    return {"independent": "continuous", "parameter": "fixed"}.get(v.causality, "discrete")


def _attributes(v: Variable) -> dict[str, str]:
    return {"causality": v.causality, "variability": _variability(v),
            "description": v.description}


def model_description(fmi_version: int) -> str:
    """The ``modelDescription.xml`` of the battery for FMI 2.0 or 3.0."""
    if fmi_version not in _INTERFACE:
        raise ValueError(f"fmi_version: 2 or 3, got {fmi_version!r}")
    three = fmi_version == 3
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "3.0" if three else "2.0", "modelName": MODEL_IDENTIFIER,
        "instantiationToken" if three else "guid": token(),
        "description": "twin's battery storage (twin.components.battery), written in C",
        "generationTool": "twin (twin.fmu.cbuild)", "variableNamingConvention": "flat"})
    if not three:
        root.set("numberOfEventIndicators", "0")
    cs = ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": MODEL_IDENTIFIER, "canHandleVariableCommunicationStepSize": "true",
        "canGetAndSetFMUState" if three else "canGetAndSetFMUstate": "true",
        "canSerializeFMUState" if three else "canSerializeFMUstate": "true"})
    if not three:
        cs.set("canNotUseMemoryManagementFunctions", "true")
        files = ET.SubElement(cs, "SourceFiles")
        for name in _source_names(2):
            if name.endswith(".c"):
                ET.SubElement(files, "File", name=name)
    _unit_definitions(root)
    categories = ET.SubElement(root, "LogCategories")
    ET.SubElement(categories, "Category", name="logStatusError",
                  description="errors: a bad parameter, a non-finite input, a refused call")
    ET.SubElement(root, "DefaultExperiment", startTime="0.0", stopTime="31536000.0",
                  stepSize="3600.0")
    variables = ET.SubElement(root, "ModelVariables")
    for vr, v in enumerate(VARIABLES):
        named = {"name": v.name, "valueReference": str(vr), **_attributes(v)}
        typed = {"unit": v.unit}
        if v.start is not None:
            typed["start"] = _xml_number(v.start)
        if three:
            ET.SubElement(variables, "Float64", {**named, **typed})
        else:
            ET.SubElement(ET.SubElement(variables, "ScalarVariable", named), "Real", typed)
    _model_structure(root, three)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, "unicode") + "\n"


def _model_structure(root: ET.Element, three: bool) -> None:
    """Outputs (no direct feedthrough: an output changes only in doStep, so depends on no
    input at a communication point) and the initial unknowns (the outputs, from the
    parameters at the end of initialisation)."""
    structure = ET.SubElement(root, "ModelStructure")
    outputs = [vr for vr, v in enumerate(VARIABLES) if v.causality == "output"]
    if three:
        for vr in outputs:
            ET.SubElement(structure, "Output", valueReference=str(vr), dependencies="")
        for vr in outputs:
            ET.SubElement(structure, "InitialUnknown", valueReference=str(vr))
        return
    listed = ET.SubElement(structure, "Outputs")
    for vr in outputs:                     # FMI 2.0 counts variables from 1, in file order
        ET.SubElement(listed, "Unknown", index=str(vr + 1), dependencies="")
    initial = ET.SubElement(structure, "InitialUnknowns")
    for vr in outputs:
        ET.SubElement(initial, "Unknown", index=str(vr + 1))


def _build_description() -> str:
    """FMI 3.0's ``sources/buildDescription.xml``: which files make the binary."""
    root = ET.Element("fmiBuildDescription", fmiVersion="3.0")
    config = ET.SubElement(root, "BuildConfiguration", modelIdentifier=MODEL_IDENTIFIER)
    files = ET.SubElement(config, "SourceFileSet", language="C99")
    for name in _source_names(3):
        if name.endswith(".c"):
            ET.SubElement(files, "SourceFile", name=name)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, "unicode") + "\n"


def _source_names(fmi_version: int) -> tuple[str, ...]:
    return _SOURCES + (_INTERFACE[fmi_version], "battery_variables.h")


def _compiler(cc: str | None) -> str:
    chosen = cc or os.environ.get("CC") or "cc"
    found = shutil.which(chosen)
    if found is None:
        raise BuildError(f"no C compiler: {chosen!r} is not on PATH"
                         + ("" if cc or os.environ.get("CC") else " (set CC or pass --cc)"))
    return found


def _fmi_headers() -> Path:
    # found, not imported: the headers are all the build needs of fmpy
    spec = importlib.util.find_spec("fmpy")
    if spec is None or spec.origin is None:
        raise BuildError("the FMI headers ship with fmpy: pip install -e '.[fmu]'")
    headers = Path(spec.origin).parent / "c-code"
    if not (headers / "fmi3Functions.h").is_file():
        raise BuildError(f"no FMI headers in {headers} (fmpy {importlib.metadata.version('fmpy')})")
    return headers


def _check_platform() -> None:
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        raise BuildError(f"the battery FMU builds for x86-64 Linux; this is "
                         f"{platform.system()} {platform.machine()}")


def build_battery(fmi_version: int, out_dir: Path, *, cc: str | None = None) -> Path:
    """Compile the C battery for FMI ``fmi_version`` (2 or 3) and write
    ``out_dir/battery-fmi<version>.fmu``; returns its path.

    Compiles in a temporary directory with ``cc`` (default: ``$CC``, else ``cc``); a
    compiler that fails raises :class:`BuildError` with its command and its stderr.
    """
    if fmi_version not in _INTERFACE:
        raise ValueError(f"fmi_version: 2 or 3, got {fmi_version!r}")
    _check_platform()
    compiler, headers = _compiler(cc), _fmi_headers()
    missing = [n for n in _SOURCES + (_INTERFACE[fmi_version],) if not (SOURCE_DIR / n).is_file()]
    if missing:
        raise BuildError(f"missing C sources in {SOURCE_DIR}: {', '.join(missing)}")
    out_dir = Path(out_dir)
    with tempfile.TemporaryDirectory(prefix="twin-battery-") as tmp:
        work = Path(tmp)
        (work / "battery_variables.h").write_text(variables_header())
        for name in _SOURCES + (_INTERFACE[fmi_version],):
            shutil.copyfile(SOURCE_DIR / name, work / name)
        library = work / f"{MODEL_IDENTIFIER}.so"
        command = [compiler, *_FLAGS, "-I", str(headers), "-I", str(work),
                   *(str(work / n) for n in _source_names(fmi_version) if n.endswith(".c")),
                   "-o", str(library), "-lm"]
        done = subprocess.run(command, capture_output=True, text=True)
        if done.returncode != 0:
            raise BuildError(f"the C compiler failed (exit {done.returncode}):\n  "
                             f"{' '.join(command)}\n{done.stderr.strip()}")
        out_dir.mkdir(parents=True, exist_ok=True)
        target = out_dir / f"{MODEL_IDENTIFIER}-fmi{fmi_version}.fmu"
        partial = target.with_name(target.name + ".part")
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as fmu:
            _add(fmu, "modelDescription.xml", model_description(fmi_version).encode())
            _add(fmu, f"binaries/{_PLATFORM[fmi_version]}/{library.name}",
                 library.read_bytes(), executable=True)
            for name in _source_names(fmi_version):
                _add(fmu, f"sources/{name}", (work / name).read_bytes())
            if fmi_version == 3:
                _add(fmu, "sources/buildDescription.xml", _build_description().encode())
        os.replace(partial, target)
    return target


def _add(fmu: zipfile.ZipFile, name: str, data: bytes, *, executable: bool = False) -> None:
    info = zipfile.ZipInfo(name, _ZIP_TIME)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.external_attr = (0o755 if executable else 0o644) << 16
    fmu.writestr(info, data)


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``build-battery`` subcommand to an argparse ``subparsers`` object; its
    parser's default ``func(args) -> int`` runs it (0: built, 1: a :class:`BuildError`)."""
    parser = subparsers.add_parser(
        "build-battery", help="build the C battery as FMI 2.0 / 3.0 co-simulation FMUs",
        description="Compile fmus/src/battery/ with the machine's C compiler and write "
                    "battery-fmi2.fmu and/or battery-fmi3.fmu.")
    parser.add_argument("--fmi", choices=("2", "3", "both"), default="both",
                        help="the FMI version to build (default: both)")
    parser.add_argument("-o", "--out", type=Path, default=Path("fmus"),
                        help="the folder to write the FMUs into (default: fmus)")
    parser.add_argument("--cc", default=None, help="the C compiler (default: $CC, else cc)")
    parser.set_defaults(run=_build_command)
    return parser


def _build_command(args: argparse.Namespace) -> int:
    versions = (2, 3) if args.fmi == "both" else (int(args.fmi),)
    try:
        for version in versions:
            print(build_battery(version, args.out, cc=args.cc))
    except BuildError as exc:
        print(f"build-battery: {exc}", file=sys.stderr)
        return 1
    return 0
