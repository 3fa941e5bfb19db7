"""Studies: many runs of the twin, swept and gathered into tables and plots.

``python -m twin.study KIND SCENARIO ...`` (also ``twin-study``). Each kind is one module of
this package, named in :data:`KINDS`, with two functions: ``add_arguments(parser)`` fills the
kind's sub-parser, and ``run(args) -> int`` runs it and returns the exit status. A study writes
into ``results/<scenario name>/study-<kind>/`` unless given ``--out``.
"""

from __future__ import annotations

__all__ = ["KINDS"]

KINDS: dict[str, str] = {
    "faults": "generator faults: response time against the number of faulted generators",
    "weights": "reward weights: SCORE, alpha_vol and alpha_RER per (w_vol, w_RER)",
    "montecarlo": "weather years: the distribution of a year's metrics",
    "drl": "learning controllers: encoder variants and algorithms over seeds",
    "attention": "a trained policy's spatial and temporal attention, as plots",
}
"""Every study kind, by its sub-command, with the one line its help shows."""
