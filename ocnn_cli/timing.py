"""Per-stage wall-clock times of a query (decode, prepare, network, search, rerank, answer).

A caller that wants them passes a dict; each stage adds its seconds under its name. Without
one nothing is measured.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

STAGES = ("decode", "prepare", "network", "search", "rerank", "answer")


@contextmanager
def stage(timings: dict[str, float] | None, name: str) -> Iterator[None]:
    """Add the seconds the ``with`` block takes to ``timings[name]`` (if ``timings``)."""
    if timings is None:
        yield
        return
    start = time.perf_counter()
    try:
        yield
    finally:
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - start
