"""The modified test systems of the paper (Table ieee_model), defined as YAML data files.

``load_system("ieee33")`` reads ``twin/data/systems/ieee33.yaml``: which
MATPOWER case, the base, the load-bus voltage limits, the rule that rates the
branches, and every thermal, wind and PV unit with its limits. The reasons for
each choice are written beside it in the file. Any system file of the same
shape loads by path.

Every problem in a file is collected and reported at once, each with its key
path (``generators[3].p_max_mw: must be > 0``).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
from pathlib import Path

import numpy as np

from twin.errors import CaseError
from twin.grid.cases import case_path, data_dir, load_matpower_case, network_from_matpower
from twin.grid.matpower import read_matpower
from twin.grid.network import GENERATOR_KINDS, Generators, Network
from twin.safeyaml import YamlError, load_yaml

SHIPPED_SYSTEMS = ("ieee33", "ieee69", "ieee118")

_TOP_KEYS = {"system", "description", "case", "base_mva", "base_kv", "slack_vm_pu",
             "load_vm_pu", "branch_rating", "defaults", "generators"}
_RATING_KEYS = {"rule", "factor", "min_mva", "overrides"}
_GEN_KEYS = {"name", "kind", "bus", "p_min_mw", "p_max_mw", "q_min_mvar", "q_max_mvar",
             "s_max_mva", "s_factor", "p_min_fraction", "q_min_fraction", "q_max_fraction",
             "vm_pu", "vm_set_pu", "voltage_control", "note"}
_DEFAULT_KEYS = _GEN_KEYS - {"name", "kind", "bus", "note"}
RATING_RULES = ("peak_flow_margin", "case")


def system_path(system: str | Path) -> Path:
    p = Path(system)
    if p.suffix in (".yaml", ".yml"):
        if not p.exists():
            raise CaseError("system file not found", file=str(p))
        return p
    shipped = data_dir() / "systems" / f"{system}.yaml"
    if shipped.exists():
        return shipped
    near = difflib.get_close_matches(str(system), SHIPPED_SYSTEMS, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    raise CaseError(f"unknown system {str(system)!r}{hint}; shipped systems: "
                    f"{', '.join(SHIPPED_SYSTEMS)}; or give the path of a system .yaml file")


def load_case(case: str | Path, *, base_mva: float | None = None) -> Network:
    """Load a network by name or path: a modified test system (``ieee33``, ``ieee69``,
    ``ieee118``, or a system ``.yaml`` file, :func:`load_system`) or a MATPOWER case (a shipped
    name such as ``case33bw``, or a ``.m`` file, :func:`twin.grid.cases.load_matpower_case`).

    ``base_mva`` re-bases a MATPOWER case's per-unit impedances (the paper uses 100 MVA; the
    radial case files use 10): voltages are unchanged by a re-base. A system file is read once
    per process while its bytes stay the same; every call gets its own copy of the network.
    """
    if Path(case).suffix in (".yaml", ".yml") or str(case) in SHIPPED_SYSTEMS:
        if base_mva is not None:
            raise ValueError(f"{case}: a system file sets its own base (base_mva in the "
                             "file); base_mva= applies to MATPOWER cases only")
        return load_system(case)
    return load_matpower_case(case, base_mva=base_mva)


_LOADED: dict[tuple[str, bytes], tuple[Path, bytes, Network]] = {}
"""The system files this process has loaded: (path, the file's bytes) -> (its case file, that
file's bytes, the network). A scenario's network is loaded while the scenario is checked and
again by the build; the branch ratings' power flow need not run twice."""


def load_system(system: str | Path) -> Network:
    """Load a modified test system (shipped name or path to its YAML file) as a :class:`Network`.

    A file loaded before in this process, with the same bytes in it and in its case file, is
    not read again: each call gets its own copy of the network (fresh read-only arrays, its
    own ``notes`` and cached properties)."""
    path = system_path(system)
    key = (str(path.resolve()), _file_bytes(path))
    hit = _LOADED.get(key)
    if hit is not None and _file_bytes(hit[0]) == hit[1]:
        return _copy(hit[2])
    net, case_file = _read_system(path)
    _LOADED[key] = (case_file, _file_bytes(case_file), net)
    return _copy(net)


def _file_bytes(path: Path) -> bytes:
    """A file's bytes, or empty where it cannot be read (such a key never matches a load)."""
    try:
        return path.read_bytes()
    except OSError:
        return b""


def _copy(net: Network) -> Network:
    """A network of its own: the constructor copies and freezes the arrays again, and the copy
    shares no mutable part (``notes``, the cached properties) with ``net``."""
    return dataclasses.replace(net, gens=dataclasses.replace(net.gens),
                               notes=copy.deepcopy(net.notes))


def _read_system(path: Path) -> tuple[Network, Path]:
    """:func:`load_system` of a file: the network, and the case file it is built on."""
    src = str(path)
    try:
        doc = load_yaml(path)
    except YamlError as exc:
        raise CaseError(f"malformed YAML: {exc.problem}" if exc.syntax else exc.problem,
                        file=src, line=exc.line) from None
    problems: list[str] = []
    if not isinstance(doc, dict):
        raise CaseError("expected a mapping of keys at the top level", file=src)
    _unknown(doc, _TOP_KEYS, "", problems)
    for key in ("system", "case", "generators"):
        if key not in doc:
            problems.append(f"{key}: missing")
    if "case" not in doc:
        raise CaseError(_joined(problems), file=src)

    case = doc["case"]
    if not isinstance(case, str) or not case.strip():
        raise CaseError(_joined(problems + [f"case: must be a case name or the path of a .m "
                                            f"file, got {case!r:.80}"]), file=src)
    cp = Path(case)
    if cp.suffix == ".m" and not cp.is_absolute():
        cp = path.parent / cp
    try:
        case_file = case_path(cp if cp.suffix == ".m" else case)
        mpc = read_matpower(case_file)
    except CaseError as exc:
        raise CaseError(f"case: {exc}", file=src) from None
    base_mva = _number(doc, "base_mva", problems, positive=True, default=mpc.base_mva)
    net = network_from_matpower(mpc, base_mva=base_mva, name=str(doc.get("system", path.stem)))
    base_kv = _number(doc, "base_kv", problems, positive=True, default=None)
    if base_kv is not None and abs(base_kv - net.base_kv[net.slack]) > 1e-9:
        problems.append(f"base_kv: {base_kv} differs from the case's {net.base_kv[net.slack]}")
    vm_lim = _pair(doc.get("load_vm_pu", [0.95, 1.05]), "load_vm_pu", problems)
    slack_vm = _number(doc, "slack_vm_pu", problems, positive=True, default=net.slack_vm_pu)

    rating_spec = doc.get("branch_rating", {"rule": "case"})
    if isinstance(rating_spec, dict):
        _unknown(rating_spec, _RATING_KEYS, "branch_rating.", problems)
    gens = _generators(doc, net, problems)
    if problems:
        raise CaseError(_joined(problems), file=src)
    vmin = np.full(net.n_bus, vm_lim[0])
    vmax = np.full(net.n_bus, vm_lim[1])
    vmin[net.slack] = vmax[net.slack] = slack_vm
    net = dataclasses.replace(net, source=src, gens=gens, vm_min_pu=vmin, vm_max_pu=vmax,
                              slack_vm_pu=slack_vm,
                              notes={**net.notes, "system_file": src,
                                     "description": str(doc.get("description", ""))})
    rate = _ratings(rating_spec, net, problems)
    if problems:
        raise CaseError(_joined(problems), file=src)
    return dataclasses.replace(net, rate_mva=rate), case_file


def _joined(problems: list[str]) -> str:
    if len(problems) == 1:
        return problems[0]
    return f"{len(problems)} problems:\n  " + "\n  ".join(problems)


def _unknown(d: dict, allowed: set[str], prefix: str, problems: list[str]) -> None:
    for k in d:
        if k not in allowed:
            near = difflib.get_close_matches(str(k), sorted(allowed), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            problems.append(f"{prefix}{k}: unknown key{hint}")


def _number(d: dict, key: str, problems: list[str], *, path: str = "", positive=False,
            default=None, minimum=None):
    if key not in d:
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        problems.append(f"{path}{key}: must be a number, got {v!r}")
        return default
    if positive and not v > 0:
        problems.append(f"{path}{key}: must be > 0, got {v}")
        return default
    if minimum is not None and v < minimum:
        problems.append(f"{path}{key}: must be >= {minimum}, got {v}")
        return default
    return float(v)


def _pair(v, path: str, problems: list[str]) -> tuple[float, float]:
    ok = (isinstance(v, (list, tuple)) and len(v) == 2
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v))
    if not ok:
        problems.append(f"{path}: must be [low, high], got {v!r}")
        return (0.0, np.inf)
    if not 0 < v[0] <= v[1]:
        problems.append(f"{path}: needs 0 < low <= high, got {v!r}")
    return float(v[0]), float(v[1])


def _generators(doc: dict, net: Network, problems: list[str]) -> Generators:  # noqa: C901 (one check per field; to split with the other sections' checks)
    items = doc.get("generators")
    if items is None:
        return Generators.empty()
    defaults = doc.get("defaults", {}) or {}
    if not isinstance(defaults, dict):
        problems.append("defaults: must be a mapping kind -> settings")
        defaults = {}
    for kind, d in defaults.items():
        if kind not in GENERATOR_KINDS:
            problems.append(f"defaults.{kind}: unknown generator kind; known: "
                            f"{', '.join(GENERATOR_KINDS)}")
        elif not isinstance(d, dict):
            problems.append(f"defaults.{kind}: must be a mapping")
        else:
            _unknown(d, _DEFAULT_KEYS, f"defaults.{kind}.", problems)
    if not isinstance(items, list) or not items:
        problems.append("generators: must be a non-empty list")
        return Generators.empty()
    cols: dict[str, list] = {k: [] for k in (
        "name", "kind", "bus", "p_min_mw", "p_max_mw", "q_min_mvar", "q_max_mvar", "s_max_mva",
        "vm_min_pu", "vm_max_pu", "p_set_mw", "vm_set_pu", "q_set_mvar", "voltage_control")}
    seen_names: set[str] = set()
    seen_buses: dict[int, str] = {}
    for i, item in enumerate(items):
        at = f"generators[{i}]."
        if not isinstance(item, dict):
            problems.append(f"generators[{i}]: must be a mapping")
            continue
        _unknown(item, _GEN_KEYS, at, problems)
        name = str(item.get("name", f"gen{i}"))
        if name in seen_names:
            problems.append(f"{at}name: {name!r} used twice")
        seen_names.add(name)
        kind = item.get("kind")
        if kind not in GENERATOR_KINDS:
            problems.append(f"{at}kind: must be one of {', '.join(GENERATOR_KINDS)}, got {kind!r}")
            continue
        d = {**(defaults.get(kind) or {}), **item}
        bus_no = item.get("bus")
        if not isinstance(bus_no, int) or bus_no not in net.bus_index:
            problems.append(f"{at}bus: {bus_no!r} is not a bus of {net.notes.get('case')}")
            continue
        bus = net.bus_index[bus_no]
        if bus == net.slack:
            problems.append(f"{at}bus: {bus_no} is the slack bus (the grid infeed)")
            continue
        if bus in seen_buses:
            problems.append(f"{at}bus: bus {bus_no} already holds {seen_buses[bus]!r}; "
                            "one voltage-controlling unit per bus")
        seen_buses[bus] = name
        p_max = _number(d, "p_max_mw", problems, path=at, positive=True)
        if p_max is None:
            if "p_max_mw" not in d:
                problems.append(f"{at}p_max_mw: missing")
            continue
        p_min = _number(d, "p_min_mw", problems, path=at, minimum=0.0,
                        default=p_max * _number(d, "p_min_fraction", problems, path=at,
                                                minimum=0.0, default=0.0))
        if p_min > p_max:
            problems.append(f"{at}p_min_mw: {p_min} exceeds p_max_mw {p_max}")
        s_factor = _number(d, "s_factor", problems, path=at, positive=True, default=None)
        s_max = _number(d, "s_max_mva", problems, path=at, positive=True,
                        default=p_max * s_factor if s_factor else np.inf)
        if np.isfinite(s_max) and s_max < p_max:
            problems.append(f"{at}s_max_mva: {s_max} is below p_max_mw {p_max}")
        q_lo = _number(d, "q_min_mvar", problems, path=at,
                       default=(p_max * d["q_min_fraction"] if "q_min_fraction" in d
                                else -s_max))
        q_hi = _number(d, "q_max_mvar", problems, path=at,
                       default=(p_max * d["q_max_fraction"] if "q_max_fraction" in d
                                else s_max))
        if not (np.isfinite(q_lo) and np.isfinite(q_hi)):
            problems.append(f"{at}: give q_min_mvar/q_max_mvar (or q_*_fraction) or s_factor")
            continue
        if q_lo > q_hi:
            problems.append(f"{at}q_min_mvar: {q_lo} exceeds q_max_mvar {q_hi}")
        vm = _pair(d.get("vm_pu", [0.95, 1.05]), at + "vm_pu", problems)
        vset = _number(d, "vm_set_pu", problems, path=at, positive=True, default=1.0)
        if not vm[0] <= vset <= vm[1]:
            problems.append(f"{at}vm_set_pu: {vset} outside vm_pu {list(vm)}")
        vc = d.get("voltage_control", True)
        if not isinstance(vc, bool):
            problems.append(f"{at}voltage_control: must be true or false")
            vc = True
        for k, v in (("name", name), ("kind", kind), ("bus", bus), ("p_min_mw", p_min),
                     ("p_max_mw", p_max), ("q_min_mvar", q_lo), ("q_max_mvar", q_hi),
                     ("s_max_mva", s_max), ("vm_min_pu", vm[0]), ("vm_max_pu", vm[1]),
                     ("p_set_mw", p_min), ("vm_set_pu", vset), ("q_set_mvar", 0.0),
                     ("voltage_control", vc)):
            cols[k].append(v)
    if problems:
        return Generators.empty()
    arr = {k: np.array(v, dtype=bool if k == "voltage_control" else
                       int if k == "bus" else float)
           for k, v in cols.items() if k not in ("name", "kind")}
    return Generators(name=tuple(cols["name"]), kind=tuple(cols["kind"]), **arr)


def _ratings(spec, net: Network, problems: list[str]) -> np.ndarray:
    """Branch ratings from the system file's rule (see the shipped files for the reasons)."""
    if not isinstance(spec, dict):
        problems.append("branch_rating: must be a mapping")
        return net.rate_mva
    rule = spec.get("rule", "case")
    if rule not in RATING_RULES:
        problems.append(f"branch_rating.rule: must be one of {', '.join(RATING_RULES)}, "
                        f"got {rule!r}")
        return net.rate_mva
    rate = np.array(net.rate_mva, dtype=float)
    if rule == "peak_flow_margin":
        factor = _number(spec, "factor", problems, path="branch_rating.", positive=True,
                         default=None)
        floor = _number(spec, "min_mva", problems, path="branch_rating.", minimum=0.0,
                        default=0.0)
        if factor is None:
            problems.append("branch_rating.factor: missing")
            return rate
        from twin.grid.powerflow import solve

        # the case as published: peak load, no units, substation at its voltage
        res = solve(net, gen_in_service=np.zeros(net.n_gen, dtype=bool))
        if not res.converged:
            problems.append("branch_rating: the base case does not converge; rate branches "
                            "explicitly (rule: case)")
            return rate
        flow = np.maximum(res.s_from_mva, res.s_to_mva)
        rate = np.maximum(factor * flow, floor)
        # open tie lines carry no base flow: they get the floor (or the case's rating)
        rate = np.where(net.in_service, rate, np.where(np.isfinite(net.rate_mva),
                                                       net.rate_mva, max(floor, 1e-6)))
    overrides = spec.get("overrides", {}) or {}
    if not isinstance(overrides, dict):
        problems.append("branch_rating.overrides: must map 'from-to' to MVA")
        return rate
    for key, mva in overrides.items():
        at = f"branch_rating.overrides.{key}"
        try:
            f, t = (int(x) for x in str(key).split("-"))
            fi, ti = net.bus_index[f], net.bus_index[t]
        except (ValueError, KeyError):
            problems.append(f"{at}: key must be 'from-to' with bus numbers of the case")
            continue
        rows = np.flatnonzero(((net.f_bus == fi) & (net.t_bus == ti))
                              | ((net.f_bus == ti) & (net.t_bus == fi)))
        if not rows.size:
            problems.append(f"{at}: no branch joins buses {f} and {t}")
            continue
        if isinstance(mva, bool) or not isinstance(mva, (int, float)) or not mva > 0:
            problems.append(f"{at}: rating must be a positive number of MVA, got {mva!r}")
            continue
        rate[rows] = float(mva)
    return rate
