"""How many worker processes the lab's rendering and bench runs use by default."""

from __future__ import annotations

import os


def default_workers() -> int:
    """One process a CPU core (the machine's, or this process's share of it)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1
