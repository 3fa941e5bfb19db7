"""Pictures of one hour of the learning environment: its render modes.

``rgb_array``: the feeder's voltage profile, |V| of every bus by bus number, the
buses' limits drawn and the buses outside them marked, as an (H, W, 3) uint8
image drawn with matplotlib's Agg canvas (no pyplot, no display; matplotlib is
imported on the first picture). ``ansi``: the same hour in two lines of text.
Both show the hour whose power flow was solved last: the grid X_t holds.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from twin.grid import Network

__all__ = ["RENDER_MODES", "voltage_profile_rgb", "hour_text"]

RENDER_MODES = ("rgb_array", "ansi")
PENALTIES = (("load_voltage", "n_vm_violations", "bus"), ("gen_q", "n_gen_q_violations", "unit"),
             ("branch_rating", "n_branch_overloads", "branch"), ("power_balance", None, ""))
"""The penalised constraint classes of the metrics, with the count of what broke each."""

_SIZE_IN, _DPI = (6.4, 3.2), 100                   # a 640 x 320 image


def _clock(hour: int) -> str:
    return f"hour {hour} (day {hour // 24 + 1}, {hour % 24:02d}:00)"


def voltage_profile_rgb(net: Network, vm_pu: np.ndarray, hour: int) -> np.ndarray:
    """The voltage profile ``vm_pu`` (N,) of ``hour`` as an RGB image, (H, W, 3) uint8."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    vm = np.asarray(vm_pu, dtype=float)
    bus = np.asarray(net.bus_id)
    fig = Figure(figsize=_SIZE_IN, dpi=_DPI)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.step(bus, net.vm_min_pu, where="mid", color="#b23b3b", ls="--", lw=1, label="limits")
    ax.step(bus, net.vm_max_pu, where="mid", color="#b23b3b", ls="--", lw=1)
    ax.plot(bus, vm, "-o", color="#4a7ebb", ms=3, lw=1.2, label="|V|")
    out = (vm < net.vm_min_pu - 1e-9) | (vm > net.vm_max_pu + 1e-9)
    if out.any():
        ax.plot(bus[out], vm[out], "o", color="#b23b3b", ms=5, label="outside")
    ax.set(xlabel="bus", ylabel="|V| (p.u.)", title=f"Voltage profile, {_clock(hour)}")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    canvas.draw()
    return np.array(canvas.buffer_rgba())[:, :, :3]


def hour_text(net: Network, vm_pu: np.ndarray, metrics: Mapping[str, float], hour: int) -> str:
    """The hour in text: the lowest and highest load-bus voltage and where, reward, penalties."""
    vm = np.asarray(vm_pu, dtype=float)
    load = np.setdiff1d(np.arange(net.n_bus), [net.slack])        # the reward's load buses
    lo, hi = load[np.argmin(vm[load])], load[np.argmax(vm[load])]
    broken = []
    for name, count, what in PENALTIES:
        if metrics.get(name, 0.0):
            n = int(metrics[count]) if count else 0
            plural = "es" if what.endswith(("s", "h")) else "s"
            broken.append(f"{name} ({n} {what}{plural if n != 1 else ''})" if count else name)
    return (f"{_clock(hour)}: |V| {vm[lo]:.4f} p.u. at bus {net.bus_id[lo]} .. "
            f"{vm[hi]:.4f} p.u. at bus {net.bus_id[hi]}; reward {metrics.get('reward', 0.0):.4f}\n"
            f"penalties: {', '.join(broken) or 'none'}")
