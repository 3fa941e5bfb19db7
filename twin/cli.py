"""What every twin command shares on its command line: its name, --version, and help text.

A command runs as a console script (``twin-run``) or as a module (``python -m twin.run``);
its usage line names it the way it was started. Help is plain text, as a terminal shows it:
the epilog lists what a user would otherwise look up elsewhere (the controller aliases, the
shipped scenarios, the exit codes), laid out in lines argparse keeps as written.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from importlib import metadata
from pathlib import Path
from typing import Mapping

__all__ = ["EXTRAS", "WIDTH", "command_parser", "controllers_help", "exit_codes_help", "help_epilog",
           "scenarios_help", "version"]

WIDTH = 88
"""The width the description and the epilog are wrapped to."""

EXTRAS = {"ip": "ip", "ddpg": "learn"}
"""The controllers that need an extra of the package, by alias: what ``pip install
'twin[EXTRA]'`` adds (IPOPT through cyipopt; torch). The others run on a base install."""


def version() -> str:
    """twin's installed version; the source tree's where twin runs without being installed."""
    try:
        return metadata.version("twin")
    except metadata.PackageNotFoundError:
        from twin import __version__
        return __version__


def command_parser(module: str, script: str, description: str,
                   epilog: str) -> argparse.ArgumentParser:
    """The parser of the command ``python -m MODULE`` / console script ``SCRIPT``, with --version.

    ``description`` is plain text, wrapped here; ``epilog`` is kept as written (:func:`help_epilog`).
    """
    started_as = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else ""
    prog = script if started_as == script else f"python -m {module}"
    parser = argparse.ArgumentParser(prog=prog, description=textwrap.fill(description, WIDTH),
                                     epilog=epilog,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"twin {version()}",
                        help="print twin's version and exit")
    return parser


def help_epilog(*paragraphs: str) -> str:
    """Paragraphs of plain text wrapped to :data:`WIDTH`, a blank line between them; a
    paragraph of the ``*_help`` functions below comes laid out already and is kept."""
    return "\n\n".join(p if "\n" in p else textwrap.fill(p, WIDTH) for p in paragraphs)


def controllers_help(flag: str) -> str:
    """The epilog paragraph that lists the controller aliases ``flag`` takes, and what they need."""
    from twin.control import known_controllers

    needs = "; ".join(f"{alias} needs the {extra} extra" for alias, extra in sorted(EXTRAS.items()))
    return _listing(f"controllers ({flag}):", f"{', '.join(known_controllers())}, or "
                    f"module:Class ({needs}; the others run on a base install)")


def scenarios_help() -> str:
    """The epilog paragraph that says what SCENARIO may be, with the shipped names."""
    from twin.scenario import shipped_scenarios

    return _listing("SCENARIO:", "the name of a shipped scenario (" + ", ".join(shipped_scenarios())
                    + ") or the path of a scenario YAML file")


def exit_codes_help(codes: Mapping[int, str]) -> str:
    """The epilog paragraph that lists a command's exit codes, one a line."""
    return "exit status:\n" + "\n".join(
        textwrap.fill(what, WIDTH, initial_indent=f"  {code:<4d} ", subsequent_indent=" " * 7)
        for code, what in codes.items())


def _listing(head: str, text: str) -> str:
    return head + "\n" + textwrap.fill(text, WIDTH, initial_indent="  ", subsequent_indent="  ")
