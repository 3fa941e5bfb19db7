"""The machine's yardstick: pandapower ``runpp`` on case118zh, printed beside every benchmark.

This project's 2-core machine runs at up to 3x different speeds from day to day
(the same ``runpp`` took 11 ms one day and 43 ms another), so a benchmark's
figures mean little without the speed they were taken at. Every script in
``bench/`` prints this line before and after its figures; a figure F taken at a
yardstick of Y ms reads as ``F * REFERENCE_MS / Y`` at the speed the targets were
set for. The scripts do not rescale anything themselves: they print both, and
the reader (or the closing note) does the division with the yardstick of the
same run.

The measurement: Newton-Raphson from a flat start on twin's ieee118 network
(case118zh with the paper's units, :func:`twin.grid.interop.to_pandapower`),
1e-8 MVA, median of ``repeats`` after one warm-up solve (pandapower's numba code
compiles on the first). Without pandapower it says so and benchmarks go on.

Run alone::

    python bench/yardstick.py
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

REFERENCE_MS = 12.0
"""The yardstick, in ms, on the day the project's speed targets were set."""


def yardstick_ms(repeats: int = 15) -> float | None:
    """Median wall time of one pandapower ``runpp`` on ieee118 (ms), or None without pandapower."""
    try:
        import pandapower as pp
    except ImportError:
        return None
    from twin.grid import load_case
    from twin.grid.interop import to_pandapower

    ppnet = to_pandapower(load_case("ieee118"))

    def solve() -> None:
        pp.runpp(ppnet, algorithm="nr", init="flat", tolerance_mva=1e-8, max_iteration=20,
                 calculate_voltage_angles=True, enforce_q_lims=False)

    solve()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        solve()
        times.append(time.perf_counter() - t0)
    if not ppnet.converged:
        raise RuntimeError("yardstick: pandapower's runpp on ieee118 did not converge")
    return 1e3 * statistics.median(times)


def yardstick_line(when: str = "") -> str:
    """One line: the yardstick now and the factor that reads this run's figures at the
    reference speed."""
    ms = yardstick_ms()
    label = f"yardstick{f' ({when})' if when else ''}"
    if ms is None:
        return f"{label}: pandapower not installed (pip install pandapower); no speed reference"
    return (f"{label}: pandapower runpp on case118zh {ms:.1f} ms (reference {REFERENCE_MS:g} ms): "
            f"multiply this run's times by {REFERENCE_MS / ms:.2f} to read them at the "
            "reference speed")


if __name__ == "__main__":
    print(yardstick_line())
