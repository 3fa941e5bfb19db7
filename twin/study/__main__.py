"""``python -m twin.study KIND ...``: run one study (:mod:`twin.study`); ``KIND --help`` for its options."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from typing import Sequence

from twin.cli import command_parser, exit_codes_help, help_epilog
from twin.study import KINDS

__all__ = ["main", "EXIT_CODES"]

EXIT_CODES = {0: "the study finished", 1: "some runs failed (recorded in the study's table)",
              2: "invalid scenario or options", 130: "interrupted (finished runs are kept)"}


def main(argv: Sequence[str] | None = None) -> int:
    parser = command_parser("twin.study", "twin-study",
                            "Run a study: many runs of the twin on one scenario, gathered into "
                            "CSV and Markdown tables, PNG plots and a JSON record of what ran.",
                            help_epilog(exit_codes_help(EXIT_CODES)))
    sub = parser.add_subparsers(dest="kind", required=True, metavar="KIND")
    for kind, line in KINDS.items():
        if importlib.util.find_spec(f"twin.study.{kind}") is None:
            continue                                  # a kind not built yet is not offered
        module = importlib.import_module(f"twin.study.{kind}")
        module.add_arguments(sub.add_parser(kind, help=line, description=line))
    args = parser.parse_args(argv)
    module = importlib.import_module(f"twin.study.{args.kind}")
    try:
        return int(module.run(args))
    except KeyboardInterrupt:
        print("twin.study: interrupted; finished runs are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
