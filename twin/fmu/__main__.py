"""python -m twin.fmu: export twin's components as FMUs, build the C battery, check an FMU.

    python -m twin.fmu export KIND --scenario SCENARIO -o fmus/NAME.fmu
    python -m twin.fmu export --all SCENARIO [-o fmus]
    python -m twin.fmu build-battery [--fmi 2|3|both] [-o fmus]
    python -m twin.fmu check FMU

Exit codes: 0 done; 1 the work failed (a build, an export); 2 bad usage, a bad scenario or
a bad FMU; 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys

from twin.errors import TwinError


def check(path: str) -> int:
    """Run the checks an FMU gets on the way in and print what twin sees of it."""
    from pathlib import Path

    from twin.fmu.plan import find_fmu, read_checked
    try:
        found = find_fmu(path, None)
        md, version = read_checked(found)
    except ValueError as exc:
        print(f"FMU {path}: {str(exc).removeprefix('path: ')}", file=sys.stderr)
        return 2
    cs = md.coSimulation
    print(f"{Path(found).name}: FMI {md.fmiVersion} co-simulation, model {md.modelName!r}, "
          f"identifier {cs.modelIdentifier!r}")
    print(f"  state: get/set {'yes' if cs.canGetAndSetFMUstate else 'no'}, serialise "
          f"{'yes' if cs.canSerializeFMUstate else 'no'} (a run with it "
          f"{'can' if cs.canGetAndSetFMUstate and cs.canSerializeFMUstate else 'cannot'} resume)")
    for causality in ("parameter", "input", "output"):
        names = [v for v in md.modelVariables if v.causality == causality]
        if names:
            print(f"  {causality}s ({len(names)}): " + ", ".join(
                f"{v.name} [{v.unit or (v.declaredType.unit if v.declaredType else '') or '-'}]"
                for v in names[:12]) + (" ..." if len(names) > 12 else ""))
    return 0


EXIT_CODES = {0: "done",
              1: "the work failed (a build, an export)",
              2: "bad usage, a bad scenario or a bad FMU (one message says what and where)",
              130: "interrupted (Ctrl-C)"}


def parser() -> argparse.ArgumentParser:
    from twin.cli import command_parser, exit_codes_help, help_epilog
    p = command_parser(
        "twin.fmu", "twin-fmu",
        "FMI in and out: export twin's components and grid as FMI 2.0 co-simulation FMUs, "
        "build the battery written in C (FMI 2.0 and 3.0), check an FMU before a scenario "
        "runs it (plant component model: fmu). See docs/fmu.md.",
        help_epilog(exit_codes_help(EXIT_CODES)))
    sub = p.add_subparsers(dest="command", required=True)
    from twin.fmu import cbuild, export
    export.register(sub)
    cbuild.register(sub)
    c = sub.add_parser("check", help="check an FMU as a scenario would and list its variables")
    c.add_argument("fmu", help="the FMU file")
    c.set_defaults(run=lambda args: check(args.fmu))
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except TwinError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
