"""Warm per-query time of every method, measured side by side in one run (paper: ms/query).

Each method localizes the same queries of one evaluation scene against that scene's map;
the first queries warm caches up and are not counted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ocnn_cli.bench.methods import Method
from ocnn_cli.bench.recall import WARM_UP


@dataclass
class SpeedResult:
    name: str
    queries: int
    median_ms: float
    p10_ms: float
    p90_ms: float
    ratio_to_first: float = float("nan")

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def measure_speed(methods: list[Method], mapping_dir: Path, queries_dir: Path) -> list[SpeedResult]:
    """Median and spread of per-query seconds; ratios are to the first method's median."""
    results = []
    for method in methods:
        seconds = np.asarray(method.localize(mapping_dir, queries_dir).seconds_per_query)
        ms = seconds[WARM_UP:] * 1000 if len(seconds) > WARM_UP else seconds * 1000
        p10, median, p90 = np.percentile(ms, [10, 50, 90])
        results.append(SpeedResult(method.name, len(ms), float(median), float(p10), float(p90)))
    for r in results:
        r.ratio_to_first = r.median_ms / results[0].median_ms
    return results
