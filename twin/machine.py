"""What of the machine this process may use."""

from __future__ import annotations

import os

__all__ = ["cpus"]


def cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                                  # not on every platform
        return os.cpu_count() or 1
