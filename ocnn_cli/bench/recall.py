"""The recall experiments (paper Sec. V-A/B) over the evaluation split, per method.

Each evaluation scene has its own map (its mapping stage) and its own queries (its
localization stage); the queries of all scenes are pooled for the metrics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ocnn_cli.bench.methods import Method
from ocnn_cli.bench.metrics import (
    DISTANCE_BINS,
    TOLERANCES,
    ground_truth_places,
    recall_distance,
    recall_tolerance,
    rotation_accuracy,
)
from ocnn_cli.poses import read_poses

ROTATION_WITHIN_M = 1.0  # rotation accuracy is judged on queries this close to their place
METRES_WITHIN_M = 2.0  # the metres estimate is judged on queries this close
METRES_TOLERANCE = 0.5
WARM_UP = 5  # a scene's first queries fill caches; their times are not counted


@dataclass
class MethodResult:
    name: str
    queries: int = 0
    recall_tolerance: list[float] = field(default_factory=list)
    mean_recall_tolerance: float = float("nan")
    recall_distance: list[float] = field(default_factory=list)
    recall_distance_counts: list[int] = field(default_factory=list)
    rotation_within_bin: float | None = None
    metres_within_half_m: float | None = None
    ms_per_query_median: float = float("nan")
    ms_per_query_p10: float = float("nan")
    ms_per_query_p90: float = float("nan")

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "queries": self.queries,
            "tolerances_m": list(TOLERANCES),
            "recall_tolerance": self.recall_tolerance,
            "mean_recall_tolerance": self.mean_recall_tolerance,
            "distance_bins_m": [list(b) for b in DISTANCE_BINS],
            "recall_distance": self.recall_distance,
            "recall_distance_counts": self.recall_distance_counts,
            "rotation_within_18deg": self.rotation_within_bin,
            "metres_within_0.5m": self.metres_within_half_m,
            "ms_per_query_median": self.ms_per_query_median,
            "ms_per_query_p10": self.ms_per_query_p10,
            "ms_per_query_p90": self.ms_per_query_p90,
        }


def scene_dirs(data_dir: Path) -> list[tuple[Path, Path]]:
    """(mapping, localization) folders of every scene in an evaluation split folder."""
    pairs = [
        (scene / "mapping", scene / "localization")
        for scene in sorted(Path(data_dir).iterdir())
        if (scene / "mapping" / "poses.csv").exists()
        and (scene / "localization" / "poses.csv").exists()
    ]
    if not pairs:
        raise FileNotFoundError(f"{data_dir}: no <scene>/mapping and <scene>/localization sets")
    return pairs


def _xy(poses, names) -> np.ndarray:
    return np.asarray([[poses[n].x, poses[n].y] for n in names], np.float64)


def _yaw(poses, names) -> np.ndarray:
    return np.asarray([poses[n].yaw_deg for n in names], np.float64)


def evaluate(
    method: Method, data_dir: Path, on_scene: Callable[[str], None] | None = None
) -> MethodResult:
    """Run one method over every evaluation scene and score the pooled queries."""
    predicted, truth, query_xy = [], [], []
    rotation_ok, metres_ok, seconds = [], [], []
    for mapping_dir, queries_dir in scene_dirs(data_dir):
        if on_scene is not None:
            on_scene(mapping_dir.parent.name)
        map_poses = read_poses(mapping_dir / "poses.csv")
        query_poses = read_poses(queries_dir / "poses.csv")
        map_names, query_names = list(map_poses), list(query_poses)
        result = method.localize(mapping_dir, queries_dir)
        q_xy = _xy(query_poses, query_names)
        gt = ground_truth_places(q_xy, _xy(map_poses, map_names))
        p_xy = _xy(map_poses, result.exemplar)
        predicted.append(p_xy)
        truth.append(_xy(map_poses, [map_names[i] for i in gt]))
        query_xy.append(q_xy)
        seconds.extend(result.seconds_per_query[WARM_UP:])  # warm: caches filled
        near = np.linalg.norm(q_xy - truth[-1], axis=1)
        if result.rotation_deg is not None:
            close = near <= ROTATION_WITHIN_M
            rotation_ok.append(
                (
                    rotation_accuracy(
                        result.rotation_deg[close],
                        _yaw(query_poses, query_names)[close],
                        _yaw(map_poses, result.exemplar)[close],
                    ),
                    int(close.sum()),
                )
            )
        if result.metres is not None and np.isfinite(result.metres).any():
            close = near < METRES_WITHIN_M
            true_metres = np.linalg.norm(q_xy - p_xy, axis=1)
            ok = np.abs(result.metres - true_metres) <= METRES_TOLERANCE
            metres_ok.append((float(ok[close].mean()) if close.any() else 0.0, int(close.sum())))
    predicted_xy, truth_xy, q_xy = map(np.concatenate, (predicted, truth, query_xy))
    recalls = recall_tolerance(predicted_xy, truth_xy)
    by_distance, counts = recall_distance(predicted_xy, truth_xy, q_xy)
    return MethodResult(
        name=method.name,
        queries=len(q_xy),
        recall_tolerance=[float(v) for v in recalls],
        mean_recall_tolerance=float(recalls.mean()),
        recall_distance=[float(v) for v in by_distance],
        recall_distance_counts=[int(c) for c in counts],
        rotation_within_bin=_pooled(rotation_ok),
        metres_within_half_m=_pooled(metres_ok),
        **_milliseconds(seconds),
    )


def _milliseconds(seconds: list[float]) -> dict[str, float]:
    if not seconds:
        return {}
    p10, median, p90 = np.percentile(np.asarray(seconds) * 1000, [10, 50, 90])
    return {"ms_per_query_median": float(median), "ms_per_query_p10": float(p10),
            "ms_per_query_p90": float(p90)}


def _pooled(shares: list[tuple[float, int]]) -> float | None:
    """Weighted mean of per-scene shares by their counts."""
    total = sum(n for _, n in shares)
    return None if not total else sum(s * n for s, n in shares) / total
