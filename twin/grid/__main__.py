"""``python -m twin.grid CASE``: solve a power flow and print a summary like MATPOWER's runpf.

CASE is a shipped case (case33bw, case69, case118zh), a modified test system
(ieee33, ieee69, ieee118) or the path of a MATPOWER ``.m`` or system ``.yaml``
file. ``--csv DIR`` writes the bus, branch (and generator) results as CSV.
Exit status: 0 converged, 1 not converged, 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from twin.errors import TwinError
from twin.cli import command_parser, exit_codes_help, help_epilog
from twin.grid import SHIPPED_CASES, SHIPPED_SYSTEMS, load_case, solve
from twin.grid.kernels import KernelPrep, prepare
from twin.grid.powerflow import METHODS


EXIT_CODES = {0: "the power flow converged", 1: "it did not converge (the last iterate is shown)",
              2: "bad input (an unknown case, a malformed file, a bad value)"}


def build_parser() -> argparse.ArgumentParser:
    epilog = help_epilog(
        f"CASE: a shipped MATPOWER case ({', '.join(SHIPPED_CASES)}), a modified test system "
        f"({', '.join(SHIPPED_SYSTEMS)}), or the path of a MATPOWER .m or system .yaml file",
        exit_codes_help(EXIT_CODES))
    ap = command_parser("twin.grid", "twin-grid", "Solve a power flow and print a summary like "
                        "MATPOWER's runpf.", epilog)
    ap.add_argument("case", metavar="CASE",
                    help="case or system name, or path to a .m or system .yaml file")
    ap.add_argument("--csv", metavar="DIR", type=Path, help="write bus.csv, branch.csv, gen.csv")
    ap.add_argument("--method", choices=METHODS, default="auto")
    ap.add_argument("--load-scale", type=float, default=1.0, metavar="X",
                    help="scale every load by X (default 1)")
    ap.add_argument("--base-mva", type=float, default=None,
                    help="re-base a MATPOWER case (a system file sets its own base)")
    ap.add_argument("--enforce-q-limits", action="store_true",
                    help="hold units that exceed their reactive limits at the limit (PV -> PQ)")
    ap.add_argument("--units-off", action="store_true",
                    help="take every generator unit out of service (the case as published)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for flag, value, ok in (("--base-mva", args.base_mva, lambda v: v is None or v > 0),
                            ("--load-scale", args.load_scale, lambda v: v >= 0)):
        if value is not None and not (np.isfinite(value) and ok(value)):
            need = "> 0" if flag == "--base-mva" else ">= 0"
            print(f"error: {flag}: must be a finite number {need}, got {value:g}",
                  file=sys.stderr)
            return 2
    try:
        net = load_case(args.case) if args.base_mva is None else load_case(
            args.case, base_mva=args.base_mva)
        active = np.zeros(net.n_gen, bool) if args.units_off else None
        # compiled (first run on a machine) or loaded from numba's cache, apart from the solve
        prep = prepare(net, method=args.method)
        t0 = time.perf_counter()
        res = solve(net, p_load_mw=net.p_load_mw * args.load_scale,
                    q_load_mvar=net.q_load_mvar * args.load_scale, gen_in_service=active,
                    method=args.method, enforce_q_limits=args.enforce_q_limits)
        elapsed = time.perf_counter() - t0
    except (TwinError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(summary(net, res, elapsed, prep))
    if args.csv is not None:
        args.csv.mkdir(parents=True, exist_ok=True)
        res.bus_table().to_csv(args.csv / "bus.csv", index=False)
        res.branch_table().to_csv(args.csv / "branch.csv", index=False)
        if net.n_gen:
            res.gen_table().to_csv(args.csv / "gen.csv", index=False)
        print(f"\nwrote {args.csv}/bus.csv, branch.csv" + (", gen.csv" if net.n_gen else ""))
    return 0 if res.converged else 1


def summary(net, res, elapsed_s: float, prep: KernelPrep | None = None) -> str:
    """A runpf-like text summary of one result (``prep``: how the kernels were made ready)."""
    n_on = int(net.in_service.sum())
    lines = [f"twin power flow: {net.name} ({net.n_bus} buses, {n_on} in-service branches, "
             f"{net.n_branch - n_on} open, {net.n_gen} units), base {net.base_mva:g} MVA, "
             f"{net.base_kv[net.slack]:g} kV"]
    how = {"radial": "Newton factored along the tree", "newton": "sparse Newton"}[res.method]
    if res.converged:
        lines.append(f"Converged in {res.n_iter} iterations ({how}), largest mismatch "
                     f"{res.mismatch_mva:.2e} MVA, {elapsed_s * 1e3:.2f} ms")
    else:
        lines.append(f"DID NOT CONVERGE ({res.status_name} after {res.n_iter} iterations, "
                     f"{how}), largest mismatch {res.mismatch_mva:.3e} MVA; "
                     "the figures below are the last iterate")
    if prep is not None:
        lines.append(f"Kernels {'compiled' if prep.compiled else 'ready'} in "
                     f"{prep.seconds * 1e3:.0f} ms before the solve (not in its time; "
                     + ("compiled once per machine, cached in numba's folder)" if prep.compiled
                        else "loaded from numba's cache)"))
    vm = res.vm_pu
    lo, hi = int(np.argmin(vm)), int(np.argmax(vm))
    load = res.p_load_mw.sum(), res.q_load_mvar.sum()
    gen_p = res.gen_p_mw.sum()
    gen_q = res.gen_q_mvar.sum() if net.n_gen else 0.0
    rows = [("Total load", load[0], load[1]),
            (f"Units ({int(res.gen_in_service.sum())} in service)", gen_p, gen_q),
            ("Slack import", res.slack_p_mw, res.slack_q_mvar),
            ("Losses (I^2 Z)", res.p_loss_mw, res.q_loss_mvar)]
    lines += ["", "System summary", f"  {'':28s}{'MW':>12s}{'MVAr':>12s}"]
    lines += [f"  {name:28s}{p:12.4f}{q:12.4f}" for name, p, q in rows]
    lines.append(f"  {'Losses':28s}{res.p_loss_mw * 1e3:11.2f} kW{res.q_loss_mvar * 1e3:10.2f} kVAr")
    lines.append(f"  {'Power balance error':28s}{res.balance_error_mw:12.2e}")
    lines.append(f"  Minimum voltage  {vm[lo]:.5f} p.u. at bus {int(net.bus_id[lo])}")
    lines.append(f"  Maximum voltage  {vm[hi]:.5f} p.u. at bus {int(net.bus_id[hi])}")
    n_viol = int(res.vm_violation.sum())
    lines.append(f"  Buses outside their voltage limits: {n_viol}")
    loading = np.where(net.in_service, res.loading_percent, 0.0)
    if np.isfinite(net.rate_mva[net.in_service]).any():
        k = int(np.argmax(loading))
        lines.append(f"  Highest branch loading {loading[k]:.1f} % on branch "
                     f"{int(net.bus_id[net.f_bus[k]])}-{int(net.bus_id[net.t_bus[k]])}; "
                     f"{int(res.branch_overload.sum())} branches over their rating")
    if net.n_gen:
        lines.append(f"  Units outside their reactive limits: {int(res.gen_q_violation.sum())}")
        if res.gen_q_limited.any():
            lines.append(f"  Units held at a reactive limit (PV -> PQ): "
                         f"{int(res.gen_q_limited.sum())}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
