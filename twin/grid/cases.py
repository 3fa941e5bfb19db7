"""Building a :class:`~twin.grid.network.Network` from a MATPOWER case file.

``load_matpower_case("case33bw")`` takes the project's own copy
(``twin/data/matpower``); any other radial MATPOWER file loads by path. Open
branches (status 0, the tie lines of case33bw and case118zh) stay in the data,
out of the solved topology. :func:`twin.grid.load_case` loads any network by
name or path: a case of this module or a system of :mod:`twin.grid.systems`.

The case file's generator at the slack bus is the upstream grid (the slack);
any other in-service generator of the file becomes a voltage-controlling unit
of kind ``other``. The modified test systems of the paper add their thermal,
wind and PV units on top, from :mod:`twin.grid.systems`.
"""

from __future__ import annotations

import difflib
from importlib import resources
from pathlib import Path

import numpy as np

from twin.errors import CaseError
from twin.grid.matpower import MatpowerCase, read_matpower
from twin.grid.network import Generators, Network

SHIPPED_CASES = ("case33bw", "case69", "case118zh")


def data_dir() -> Path:
    """The folder of data files shipped with twin."""
    return Path(str(resources.files("twin") / "data"))


def case_path(case: str | Path) -> Path:
    """Resolve a shipped case name or a path to an existing ``.m`` file."""
    p = Path(case)
    if p.suffix == ".m" or p.exists() or "/" in str(case):
        if not p.exists():
            raise CaseError("case file not found", file=str(p))
        return p
    shipped = data_dir() / "matpower" / f"{case}.m"
    if shipped.exists():
        return shipped
    known = ", ".join(SHIPPED_CASES)
    near = difflib.get_close_matches(str(case), SHIPPED_CASES, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    raise CaseError(f"unknown case {str(case)!r}{hint}; shipped cases: {known}; "
                    "or give the path of a MATPOWER .m file")


def load_matpower_case(case: str | Path, *, base_mva: float | None = None) -> Network:
    """Load a MATPOWER case (shipped name or path) as a :class:`Network`.

    ``base_mva`` re-bases the per-unit impedances (the paper uses 100 MVA; the
    radial case files use 10): voltages are unchanged by a re-base.
    """
    mpc = read_matpower(case_path(case))
    return network_from_matpower(mpc, base_mva=base_mva)


def network_from_matpower(mpc: MatpowerCase, *, base_mva: float | None = None,
                          name: str | None = None) -> Network:
    """Convert MATPOWER tables to a :class:`Network`, checking every cross-reference."""
    src = mpc.path
    bus, branch, gen = mpc.bus, mpc.branch, mpc.gen
    bus_id = bus[:, 0]
    wrong = ~np.isfinite(bus_id) | (bus_id != np.round(bus_id)) | (bus_id < 1) | (bus_id > 2 ** 31)
    if np.any(wrong):
        row = int(np.flatnonzero(wrong)[0]) + 1
        raise CaseError("bus number must be a positive integer", file=src, table="bus", row=row)
    index: dict[int, int] = {}
    for row, b in enumerate(bus_id.astype(int), start=1):
        if b in index:
            raise CaseError(f"bus number {b} appears twice", file=src, table="bus", row=row)
        index[b] = row - 1
    for col, what in ((2, "Pd"), (3, "Qd"), (4, "Gs"), (5, "Bs"), (7, "Vm"), (9, "baseKV")):
        bad = np.flatnonzero(~np.isfinite(bus[:, col]))
        if bad.size:
            raise CaseError(f"{what} is not a finite number", file=src, table="bus",
                            row=int(bad[0]) + 1)
    slack_rows = np.flatnonzero(bus[:, 1] == 3)
    if slack_rows.size != 1:
        raise CaseError(f"needs exactly one slack bus (type 3), found {slack_rows.size}",
                        file=src, table="bus")
    slack = int(slack_rows[0])
    base_kv = bus[:, 9].copy()
    bad = np.flatnonzero(~(base_kv > 0))
    if bad.size:
        raise CaseError("baseKV must be positive", file=src, table="bus", row=int(bad[0]) + 1)

    def bus_of(value: float, table: str, row: int, what: str) -> int:
        b = int(value) if np.isfinite(value) else None
        if b != value or b not in index:
            raise CaseError(f"{what} {value:g} is not a bus of this case", file=src,
                            table=table, row=row)
        return index[b]

    f_bus = np.array([bus_of(v, "branch", r, "from bus") for r, v in enumerate(branch[:, 0], 1)],
                     dtype=int)
    t_bus = np.array([bus_of(v, "branch", r, "to bus") for r, v in enumerate(branch[:, 1], 1)],
                     dtype=int)
    rate = branch[:, 5].copy()
    neg = np.flatnonzero(rate < 0)
    if neg.size:
        raise CaseError(f"negative branch rating RATE_A = {rate[neg[0]]:g}", file=src,
                        table="branch", row=int(neg[0]) + 1)
    rate = np.where(rate == 0, np.inf, rate)  # MATPOWER: 0 means unlimited
    for col, what in ((2, "BR_R"), (3, "BR_X")):
        bad = np.flatnonzero(~(branch[:, col] >= 0))
        if bad.size:
            raise CaseError(f"{what} = {branch[bad[0], col]:g}: a branch's resistance and "
                            "reactance must be finite and >= 0", file=src, table="branch",
                            row=int(bad[0]) + 1)
    if base_mva is not None and not (np.isfinite(base_mva) and base_mva > 0):
        raise CaseError(f"base_mva must be a positive number of MVA, got {base_mva:g}", file=src)
    tap = np.where(branch[:, 8] == 0, 1.0, branch[:, 8])
    scale = 1.0 if base_mva is None else base_mva / mpc.base_mva
    base = mpc.base_mva if base_mva is None else float(base_mva)

    # generators: the one at the slack is the grid infeed; the others become units
    names, buses, rows = [], [], []
    slack_vm = float(bus[slack, 7])
    slack_row = None
    for r, row in enumerate(gen, start=1):
        b = bus_of(row[0], "gen", r, "generator bus")
        if row[7] <= 0:
            continue
        if b == slack:
            if slack_row is not None:
                raise CaseError(f"a second in-service generator at the slack bus (row "
                                f"{slack_row} is there already): its voltage setpoint would "
                                "override the first's; the slack bus holds one generator, the "
                                "grid infeed", file=src, table="gen", row=r)
            slack_row = r
            slack_vm = float(row[5])
            continue
        names.append(f"G{r}")
        buses.append(b)
        rows.append(row)
    gens = Generators.empty()
    if rows:
        gm = np.array(rows)
        k = len(rows)
        inf = np.full(k, np.inf)
        gens = Generators(
            name=tuple(names), kind=("other",) * k, bus=np.array(buses, dtype=int),
            p_min_mw=gm[:, 9], p_max_mw=gm[:, 8], q_min_mvar=gm[:, 4], q_max_mvar=gm[:, 3],
            s_max_mva=inf, vm_min_pu=np.minimum(bus[buses, 12], gm[:, 5]),
            vm_max_pu=np.maximum(bus[buses, 11], gm[:, 5]), p_set_mw=gm[:, 1],
            vm_set_pu=gm[:, 5], q_set_mvar=gm[:, 2], voltage_control=np.ones(k, dtype=bool))
    return Network(
        name=name or mpc.name, source=src, base_mva=base, bus_id=bus_id.astype(int),
        base_kv=base_kv, p_load_mw=bus[:, 2].copy(), q_load_mvar=bus[:, 3].copy(),
        gs_mw=bus[:, 4].copy(), bs_mvar=bus[:, 5].copy(), vm_min_pu=bus[:, 12].copy(),
        vm_max_pu=bus[:, 11].copy(), slack=slack, slack_vm_pu=slack_vm, f_bus=f_bus,
        t_bus=t_bus, r_pu=branch[:, 2] * scale, x_pu=branch[:, 3] * scale,
        b_pu=branch[:, 4] / scale, tap=tap, shift_rad=np.radians(branch[:, 9]),
        in_service=branch[:, 10] > 0, rate_mva=rate, gens=gens,
        notes={"case": mpc.name, "conversions": list(mpc.conversions)})
