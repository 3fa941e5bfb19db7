"""What of the machine this process may use."""

from __future__ import annotations

import os
import time

__all__ = ["cpus", "idle_cpus"]


def cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                                  # not on every platform
        return os.cpu_count() or 1


def idle_cpus(window_s: float = 0.1) -> float | None:
    """How many CPUs were idle over the next ``window_s`` seconds, from the kernel's counters
    (``/proc/stat``: idle and waiting time over all time); None where they cannot be read.
    This process sleeps meanwhile, so its own CPU counts as idle."""
    first = _cpu_times()
    if first is None:
        return None
    time.sleep(window_s)
    second = _cpu_times()
    if second is None:
        return None
    total, idle = second[0] - first[0], second[1] - first[1]
    if total <= 0:
        return None
    return cpus() * idle / total


def _cpu_times() -> tuple[int, int] | None:
    """(all, idle + iowait) jiffies of every CPU together, or None."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    values = [int(v) for v in fields[1:]]
    return sum(values[:8]), values[3] + values[4]            # guest time is counted in user
