"""Export twin's components and grid as FMI 2.0 co-simulation FMUs, built with pythonfmu.

``python -m twin.fmu export KIND --scenario SCENARIO -o fmus/NAME.fmu`` builds one FMU of the
scenario's component of that kind; ``python -m twin.fmu export --all SCENARIO [-o DIR]`` the
scenario's set into ``DIR`` (default ``fmus/``). The FMU carries the scenario (and its network
file, where it names one), not twin's code: the machine that runs it needs a Python with twin
installed (docs/fmu.md). Every FMU's slave script has a name of its own, from the kind and a
hash of the scenario, because pythonfmu imports the script by its file name and two FMUs from
same-named scripts would share one module in a process (pythonfmu issue #228).

After pythonfmu has built the FMU, its ``modelDescription.xml`` is completed here: unit
definitions and each Real's unit, NaN start values written as XML writes them, the default
experiment (one hour a step, a year), the ``InitialUnknowns`` FMI 2.0 asks for, and twin's
annotation of its ports (:mod:`twin.fmu.names`).
"""

from __future__ import annotations

import argparse
import difflib
import hashlib
import json
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Sequence
from xml.etree import ElementTree as ET

from twin.components.battery import Battery
from twin.fmu.names import ANNOTATION_TOOL, STEP_S
from twin.fmu.slave import SPEC_FILE, TwinSlave
from twin.grid import SHIPPED_SYSTEMS
from twin.scenario import find_scenario, load_scenario
from twin.schema import ScenarioError
from twin.wiring import collect_plant

__all__ = ["KINDS", "export", "export_all", "register", "role_of"]

KINDS = ("wind", "solar", "load", "thermal", "grid", "battery")
"""What ``export`` builds: a default role of the plant, or (``battery``) the scenario's plant
component of that model; any plant component may also be named by its role."""
PLANT_MODELS_OF_KIND = {"battery": Battery}
DEFAULT_DIR = Path("fmus")
SCENARIO_FILE = "scenario.yaml"
"""The scenario's name among an FMU's resources."""
_SCRIPT = '''"""pythonfmu's entry point of a twin FMU: the runtime is twin.fmu.slave.TwinSlave."""
# pythonfmu's runtimes find the class as the one deepest below a class named Fmi2Slave (0.7),
# or by the text "class <name>(Fmi2Slave):" in this file (before 0.7)
from twin.fmu.slave import TwinSlave as Fmi2Slave, pin

pin(globals())      # each run of this file: see twin.fmu.slave.pin


class {name}(Fmi2Slave):
    pass
'''


class ExportError(ValueError):
    """An FMU cannot be exported: says what and where."""


def role_of(scenario_path: Path, kind: str) -> str:
    """The role of the scenario's plant that ``kind`` stands for (an ExportError names the
    scenario and the kinds there are where there is none)."""
    scenario = load_scenario(scenario_path, controller={"name": "nominal"})
    plant, problems = collect_plant(scenario)
    if problems:
        raise ScenarioError(problems, str(scenario_path))
    plant_roles = [r for r in plant.roles if r.path]
    if kind in PLANT_MODELS_OF_KIND:
        found = [r.name for r in plant_roles if issubclass(r.cls, PLANT_MODELS_OF_KIND[kind])]
        if not found:
            raise ExportError(f"{scenario_path}: the scenario has no {kind} (no plant component "
                              f"of that model); export one from a scenario whose plant section "
                              f"adds one, e.g. battery_33")
        if len(found) > 1:
            raise ExportError(f"{scenario_path}: the scenario has {len(found)} of kind {kind} "
                              f"({', '.join(found)}); export one by its name")
        return found[0]
    if kind in KINDS or any(r.name == kind for r in plant_roles):
        return kind
    known = list(KINDS) + [r.name for r in plant_roles if r.name not in KINDS]
    near = difflib.get_close_matches(kind, known, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    raise ExportError(f"unknown kind {kind!r}{hint}; kinds: {', '.join(known)}")


def export(kind: str, scenario: str | Path, out_path: str | Path) -> Path:
    """Build the FMU of the scenario's component ``kind`` at ``out_path`` (a ``.fmu`` file in
    an existing folder); returns its path."""
    out = Path(out_path)
    if out.suffix != ".fmu":
        raise ExportError(f"{out}: an FMU's file name ends in .fmu")
    if not out.parent.is_dir():
        raise ExportError(f"{out}: the folder {out.parent} does not exist; create it first")
    source = find_scenario(scenario)
    role = role_of(source, kind)
    text = source.read_bytes()
    network = _network_file(source)
    digest = hashlib.sha256(b"\0".join([text, role.encode("utf-8"), network.read_bytes()
                                         if network is not None else b""])).hexdigest()[:10]
    model = f"twin_{_identifier(role)}_{digest}"
    with tempfile.TemporaryDirectory(prefix="twin_fmu_") as tmp:
        work = Path(tmp)
        res = work / "resources"
        res.mkdir()
        (res / SCENARIO_FILE).write_bytes(text)
        if network is not None:
            shutil.copyfile(network, res / network.name)
        spec = {"role": role, "scenario": SCENARIO_FILE, "model": model,
                "network": network.name if network is not None else None}
        (res / SPEC_FILE).write_text(json.dumps(spec, indent=1), encoding="utf-8")
        script = work / f"{model}.py"
        script.write_text(_SCRIPT.format(name=model), encoding="utf-8")
        built = _build(script, work / "build", sorted(res.iterdir()))
        slave = TwinSlave(instance_name="export", resources=str(res))
        _complete(built, out, slave)
    return out


def export_all(scenario: str | Path, out_dir: str | Path = DEFAULT_DIR) -> list[Path]:
    """The FMUs of every kind the scenario has, ``<out_dir>/<scenario name>_<role>.fmu``;
    ``out_dir`` is created if its parent exists."""
    out = Path(out_dir)
    if not out.is_dir():
        if not out.parent.is_dir():
            raise ExportError(f"{out}: neither the folder nor its parent {out.parent} exists; "
                              "create it first")
        out.mkdir()
    source = find_scenario(scenario)
    name = load_scenario(source, controller={"name": "nominal"}).name or source.stem
    roles = []
    for kind in KINDS:
        try:
            roles.append(role_of(source, kind))
        except ExportError:
            if kind not in PLANT_MODELS_OF_KIND:      # the scenario has none: nothing to build
                raise
    roles += [r for r in _plant_components(source) if r not in roles]
    return [export(role, source, out / f"{name}_{role}.fmu") for role in roles]


# -- building ---------------------------------------------------------------------------------
def _identifier(role: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in role)


def _plant_components(source: Path) -> list[str]:
    """The roles the scenario's plant section gives."""
    plant, _ = collect_plant(load_scenario(source, controller={"name": "nominal"}))
    return [r.name for r in plant.roles if r.path]


def _network_file(source: Path) -> Path | None:
    """The scenario's network file, which the FMU carries; None for a shipped system. A seed
    beyond an FMI 2.0 Integer (32 bits) is refused here, before anything is built."""
    scenario = load_scenario(source, controller={"name": "nominal"})
    if not -2 ** 31 <= scenario.seed < 2 ** 31:
        raise ExportError(f"{source}: seed {scenario.seed} does not fit the FMU's Integer "
                          f"parameter seed (-2**31..2**31-1); give a smaller seed")
    if scenario.network in SHIPPED_SYSTEMS:
        return None
    network = Path(scenario.network)
    if network.name in (SCENARIO_FILE, SPEC_FILE):
        raise ExportError(f"{source}: the network file may not be named {network.name} (the "
                          "FMU's own resource of that name); rename it")
    return network


def _build(script: Path, dest: Path, project_files: Sequence[Path]) -> Path:
    """pythonfmu's build; the script's module and folder leave this process again afterwards
    (the builder imports the script and puts its folder on ``sys.path``)."""
    from pythonfmu.builder import FmuBuilder

    dest.mkdir()
    before = list(sys.path)
    try:
        return Path(FmuBuilder.build_FMU(script, dest=dest, project_files=project_files,
                                         canGetAndSetFMUstate=True, canSerializeFMUstate=True,
                                         canHandleVariableCommunicationStepSize=False))
    finally:
        sys.path[:] = before
        sys.modules.pop(script.stem, None)


def _complete(built: Path, out: Path, slave: TwinSlave) -> None:
    """Write ``built`` to ``out`` with its model description completed (module docstring)."""
    with zipfile.ZipFile(built) as zin:
        entries = [(info, zin.read(info)) for info in zin.infolist()]
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zout:
        for info, data in entries:
            if info.filename == "modelDescription.xml":
                data = model_description(data, slave)
            zout.writestr(info.filename, data)


def model_description(xml: bytes, slave: TwinSlave) -> bytes:
    """pythonfmu's model description with units, NaN starts, the default experiment, the
    initial unknowns and twin's annotation of the ports."""
    root = ET.fromstring(xml)
    unit_of = {}
    for layout in slave.input_ports + slave.output_ports:
        for name in layout.variables:
            unit_of[name] = layout.port.unit
    for p in slave.parameters:
        if p.unit and p.kind == "real":
            unit_of[p.fmu_name] = p.unit
    variables = root.find("ModelVariables")
    assert variables is not None
    outputs = []
    for i, var in enumerate(variables, start=1):
        real = var.find("Real")
        if real is not None:
            unit = unit_of.get(var.get("name", ""), "")
            if unit:
                real.set("unit", unit)
            if real.get("start", "").lower() == "nan":
                real.set("start", "NaN")
        if var.get("causality") == "output":
            outputs.append(i)
    # the FMI 2.0 schema's order: CoSimulation, UnitDefinitions, ..., LogCategories,
    # DefaultExperiment, VendorAnnotations, ModelVariables, ModelStructure
    children = list(root)
    at = next(k for k, el in enumerate(children) if el.tag == "CoSimulation") + 1
    unit_defs = ET.Element("UnitDefinitions")
    for unit in sorted(set(unit_of.values()) - {""}):
        ET.SubElement(unit_defs, "Unit", name=unit)
    root.insert(at, unit_defs)
    experiment = root.find("DefaultExperiment")
    if experiment is None:
        experiment = ET.Element("DefaultExperiment")
        root.insert(list(root).index(variables), experiment)
    experiment.attrib.clear()
    experiment.set("startTime", "0.0")
    experiment.set("stopTime", repr(8760 * STEP_S))
    experiment.set("stepSize", repr(STEP_S))
    vendor = ET.Element("VendorAnnotations")
    tool = ET.SubElement(vendor, "Tool", name=ANNOTATION_TOOL)
    ports = ET.SubElement(tool, "Ports", role=slave.target.role.name,
                          scenario=slave.target.scenario.name or "")
    ports.text = json.dumps(slave.record())
    root.insert(list(root).index(variables), vendor)
    structure = root.find("ModelStructure")
    assert structure is not None
    for old in structure.findall("InitialUnknowns"):
        structure.remove(old)
    if outputs:
        initial = ET.SubElement(structure, "InitialUnknowns")
        for i in outputs:
            ET.SubElement(initial, "Unknown", index=str(i))
    ET.indent(root)
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


# -- command line -------------------------------------------------------------------------------
def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``export`` subcommand to an argparse ``subparsers`` object."""
    p = subparsers.add_parser(
        "export", help="build FMI 2.0 co-simulation FMUs of a scenario's components",
        description="Export a scenario's component as an FMU: export KIND --scenario S -o "
                    "PATH.fmu, or every kind it has: export --all S [-o DIR].")
    p.add_argument("kind", nargs="?", help=f"one of {', '.join(KINDS)}, or a plant "
                   "component's name")
    p.add_argument("--scenario", help="scenario file or shipped name (with KIND)")
    p.add_argument("--all", dest="all_of", metavar="SCENARIO",
                   help="export every kind the scenario has")
    p.add_argument("-o", "--out", help="the .fmu file (KIND) or folder (--all; default fmus/)")
    p.set_defaults(run=_run)
    return p


def _run(args: argparse.Namespace) -> int:
    """The ``export`` subcommand; exit status 0 done, 2 a bad argument or scenario."""
    try:
        if args.all_of is not None:
            if args.kind is not None or args.scenario is not None:
                raise ExportError("--all SCENARIO takes no KIND and no --scenario")
            paths = export_all(args.all_of, args.out or DEFAULT_DIR)
        else:
            if args.kind is None or args.scenario is None or args.out is None:
                raise ExportError("give KIND --scenario SCENARIO -o PATH.fmu, or --all "
                                  "SCENARIO")
            paths = [export(args.kind, args.scenario, args.out)]
    except (ExportError, ScenarioError) as exc:
        print(f"twin.fmu export: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0
