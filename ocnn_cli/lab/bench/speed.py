"""Warm per-query time (paper: ms/query), and each method's ratio to the reference method.

One path for every timing: `speed_of` summarises a method's warm per-query seconds, whether
they come from `measure_speed` (every method on the same queries of one scene, one after the
other) or from a recall run; `with_ratios` divides by the reference method's median.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ocnn_cli.lab.bench.method import Method

WARM_UP = 5  # a scene's first queries fill caches; their times are not counted


@dataclass
class SpeedResult:
    name: str
    queries: int
    median_ms: float
    p10_ms: float
    p90_ms: float
    reference: str | None = None
    ratio_to_reference: float = float("nan")

    def to_dict(self) -> dict:
        return asdict(self)


def speed_of(name: str, seconds: np.ndarray) -> SpeedResult:
    """Median and 10th-90th percentile of warm per-query seconds, in ms."""
    ms = np.asarray(seconds, float) * 1000
    if not len(ms):
        return SpeedResult(name, 0, float("nan"), float("nan"), float("nan"))
    p10, median, p90 = np.percentile(ms, [10, 50, 90])
    return SpeedResult(name, len(ms), float(median), float(p10), float(p90))


def with_ratios(results: list[SpeedResult], reference: str) -> list[SpeedResult]:
    """Each median over the reference method's median (it must be among the results)."""
    base = next(r for r in results if r.name == reference).median_ms
    for r in results:
        r.reference, r.ratio_to_reference = reference, r.median_ms / base
    return results


def measure_speed(methods: list[Method], mapping_dir: Path, queries_dir: Path,
                  reference: str) -> list[SpeedResult]:
    """Every method on the same queries of one scene; the first `WARM_UP` are not counted."""
    timed = [speed_of(m.name, m.localize(mapping_dir, queries_dir).seconds_per_query[WARM_UP:])
             for m in methods]
    return with_ratios(timed, reference)
