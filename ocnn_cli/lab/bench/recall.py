"""The recall experiments (paper Sec. V-A/B) over the evaluation split, per method.

Each evaluation scene has its own map (its mapping stage) and its own queries (its
localization stage); the queries of all scenes are pooled for the metrics. A result keeps
every query's outcome (its scene, answer, true place and errors), so that every figure, its
95% bootstrap interval over queries (resampled within scenes), and the paired interval of its
difference to another method on the same queries come from the same per-query record.

A split may hold two conditions of the same queries (the same poses and looks): "as mapped"
(`localization/`) and "rearranged" (`localization-rearranged/`, movable furniture moved
after mapping). Each is scored on its own; paired differences are taken within a condition.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from ocnn_cli.lab.bench.intervals import (
    CONFIDENCE,
    RESAMPLES,
    Interval,
    bootstrap_means,
    bootstrap_ratios,
    paired_difference,
)
from ocnn_cli.lab.bench.method import Method, Predictions
from ocnn_cli.lab.bench.metrics import (
    DISTANCE_BINS,
    DISTANCE_TOLERANCE,
    TOLERANCES,
    correct_within,
    distance_bin,
    ground_truth_places,
    place_errors,
    rotation_correct,
)
from ocnn_cli.lab.bench.speed import WARM_UP, speed_of
from ocnn_cli.lab.world.protocol import REARRANGED
from ocnn_cli.models.poses import Pose, read_poses

ROTATION_WITHIN_M = 1.0  # rotation accuracy is judged on queries this close to their place
METRES_WITHIN_M = 2.0  # the metres estimate is judged on queries this close
METRES_TOLERANCE = 0.5


class Condition(str, Enum):
    """Which localization stage of a split is scored (`ocnn bench --condition`)."""

    as_mapped = "as-mapped"
    rearranged = "rearranged"


# Each condition's query folder in a scene of an evaluation split.
QUERY_FOLDERS = {Condition.as_mapped: "localization", Condition.rearranged: REARRANGED}


@dataclass
class RecallIntervals:
    """Intervals of every recall figure (or of its difference to a reference method)."""

    recall_tolerance: list[Interval]  # one per TOLERANCES
    mean_recall_tolerance: Interval
    recall_distance: list[Interval]  # one per DISTANCE_BINS

    def to_dict(self) -> dict:
        return {"confidence": CONFIDENCE, "resamples": RESAMPLES, "resampled_within": "scene",
                "mean_recall_tolerance": self.mean_recall_tolerance.to_dict(),
                "recall_tolerance": [i.to_dict() for i in self.recall_tolerance],
                "recall_distance": [i.to_dict() for i in self.recall_distance]}


@dataclass
class MethodResult:
    """One method's outcome on every query (pooled over scenes, in split order).

    ``rotation_ok`` / ``metres_ok``: 1.0 or 0.0 where the extra is judged, NaN where not (too
    far from the place, or the method has no such estimate); None when never judged.
    """

    name: str
    scene: np.ndarray  # (N,) scene id of each query
    query: list[str]
    predicted: list[str]  # the answered exemplar
    truth: list[str]  # the ground-truth (nearest) exemplar
    error_m: np.ndarray  # (N,) metres from the answered to the true exemplar
    distance_m: np.ndarray  # (N,) metres from the query to its true exemplar
    rotation_ok: np.ndarray | None
    metres_ok: np.ndarray | None
    seconds: np.ndarray  # warm per-query seconds
    condition: Condition = Condition.as_mapped

    @property
    def queries(self) -> int:
        return len(self.query)

    @property
    def correct(self) -> np.ndarray:
        """(N, len(TOLERANCES)) bool: the answer is within e of the true place."""
        return correct_within(self.error_m, TOLERANCES)

    @property
    def recall_tolerance(self) -> np.ndarray:
        return self.correct.mean(axis=0)

    @property
    def mean_recall_tolerance(self) -> float:
        return float(self.recall_tolerance.mean())

    def recall_at(self, tolerance: float) -> float:
        return float(correct_within(self.error_m, (tolerance,)).mean())

    @property
    def distance_bin(self) -> np.ndarray:
        """(N,) index into DISTANCE_BINS of each query's distance to its place."""
        return distance_bin(self.distance_m, DISTANCE_BINS)

    @property
    def recall_distance_counts(self) -> np.ndarray:
        return np.bincount(self.distance_bin[self.distance_bin >= 0],
                           minlength=len(DISTANCE_BINS))

    @property
    def recall_distance(self) -> np.ndarray:
        """Recall at e = DISTANCE_TOLERANCE in each distance bin (NaN: an empty bin)."""
        ok = correct_within(self.error_m, (DISTANCE_TOLERANCE,))[:, 0]
        return np.asarray([ok[self.distance_bin == i].mean() if n else np.nan
                           for i, n in enumerate(self.recall_distance_counts)])

    @property
    def rotation_within_bin(self) -> float | None:
        return _judged_share(self.rotation_ok)

    @property
    def metres_within_half_m(self) -> float | None:
        return _judged_share(self.metres_ok)

    def _tolerance_columns(self) -> np.ndarray:
        """(N, T + 1): correct at each e, then the query's mean over e (its share of the
        mean recall-tolerance, which is linear in the queries)."""
        correct = self.correct.astype(float)
        return np.c_[correct, correct.mean(axis=1)]

    def _distance_columns(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, B) correct at DISTANCE_TOLERANCE inside each bin, and (N, B) in-bin indicators."""
        inside = (self.distance_bin[:, None] == np.arange(len(DISTANCE_BINS))).astype(float)
        ok = correct_within(self.error_m, (DISTANCE_TOLERANCE,)).astype(float)
        return ok * inside, inside

    def intervals(self) -> RecallIntervals:
        """95% bootstrap intervals over queries, resampled within scenes."""
        tolerance = bootstrap_means(self._tolerance_columns(), self.scene)
        distance = bootstrap_ratios(*self._distance_columns(), self.scene)
        return RecallIntervals(tolerance[:-1], tolerance[-1], distance)

    def difference_to(self, reference: MethodResult) -> RecallIntervals:
        """This method minus ``reference`` on the same queries, with paired intervals."""
        if self.condition != reference.condition:
            raise ValueError(f"{self.name} and {reference.name}: not the same condition")
        if (self.query != reference.query or self.truth != reference.truth
                or list(self.scene) != list(reference.scene)):
            raise ValueError(f"{self.name} and {reference.name}: not the same queries")
        tolerance = paired_difference(self._tolerance_columns(),
                                      reference._tolerance_columns(), self.scene)
        (mine, inside), (theirs, _) = self._distance_columns(), reference._distance_columns()
        distance = paired_difference(mine, theirs, self.scene, weights=inside)
        return RecallIntervals(tolerance[:-1], tolerance[-1], distance)

    def to_dict(self, reference: MethodResult | None = None, rows: bool = True) -> dict:
        """Figures, intervals, the paired difference to ``reference`` (unless it is this
        method), speed and, with ``rows``, every query's outcome (``per_query``; a suite keeps
        them in its rows.npz instead, bench/rows.py)."""
        versus = None
        if reference is not None and reference is not self:
            versus = {"reference": reference.name, **self.difference_to(reference).to_dict()}
        return {
            "name": self.name,
            "condition": Condition(self.condition).value,
            "queries": self.queries,
            "tolerances_m": list(TOLERANCES),
            "recall_tolerance": [float(v) for v in self.recall_tolerance],
            "mean_recall_tolerance": self.mean_recall_tolerance,
            "distance_bins_m": [list(b) for b in DISTANCE_BINS],
            "recall_distance": [float(v) for v in self.recall_distance],
            "recall_distance_counts": [int(c) for c in self.recall_distance_counts],
            "rotation_within_18deg": self.rotation_within_bin,
            "metres_within_0.5m": self.metres_within_half_m,
            "intervals": self.intervals().to_dict(),
            "versus_reference": versus,
            "speed": speed_of(self.name, self.seconds).to_dict(),
            **({"per_query": self.per_query()} if rows else {}),
        }

    def per_query(self) -> dict:
        """Column-wise: enough to recompute every figure (correct at e: error_m <= e)."""
        extras = {k: None if v is None else [None if np.isnan(x) else bool(x) for x in v]
                  for k, v in (("rotation_ok", self.rotation_ok), ("metres_ok", self.metres_ok))}
        return {"scene": [str(s) for s in self.scene], "query": self.query,
                "predicted": self.predicted, "truth": self.truth,
                "error_m": [round(float(v), 4) for v in self.error_m],
                "distance_m": [round(float(v), 4) for v in self.distance_m], **extras}


def _judged_share(ok: np.ndarray | None) -> float | None:
    if ok is None or np.isnan(ok).all():
        return None
    return float(np.nanmean(ok))


def scene_dirs(data_dir: Path, condition: Condition = Condition.as_mapped
               ) -> list[tuple[Path, Path]]:
    """(mapping, queries) folders of every scene in an evaluation split folder, the queries
    of ``condition``."""
    folder = QUERY_FOLDERS[Condition(condition)]
    pairs = [
        (scene / "mapping", scene / folder)
        for scene in sorted(Path(data_dir).iterdir())
        if (scene / "mapping" / "poses.csv").exists() and (scene / folder / "poses.csv").exists()
    ]
    if not pairs:
        raise FileNotFoundError(f"{data_dir}: no <scene>/mapping and <scene>/{folder} sets")
    return pairs


def split_conditions(data_dir: Path) -> list[Condition]:
    """The conditions an evaluation split holds for every one of its scenes."""
    scenes = [s for s in sorted(Path(data_dir).iterdir()) if (s / "mapping" / "poses.csv").exists()]
    return [c for c in Condition
            if scenes and all((s / QUERY_FOLDERS[c] / "poses.csv").exists() for s in scenes)]


def _xy(poses: dict[str, Pose], names) -> np.ndarray:
    return np.asarray([[poses[n].x, poses[n].y] for n in names], np.float64).reshape(-1, 2)


def _yaw(poses: dict[str, Pose], names) -> np.ndarray:
    return np.asarray([poses[n].yaw_deg for n in names], np.float64)


def score_scene(name: str, scene: str, map_poses: dict[str, Pose],
                query_poses: dict[str, Pose], predictions: Predictions,
                condition: Condition = Condition.as_mapped) -> MethodResult:
    """One scene's queries scored against its map: the answers in ``predictions``."""
    map_names, query_names = list(map_poses), list(query_poses)
    q_xy = _xy(query_poses, query_names)
    truth = [map_names[i] for i in ground_truth_places(q_xy, _xy(map_poses, map_names))]
    p_xy, t_xy = _xy(map_poses, predictions.exemplar), _xy(map_poses, truth)
    near = np.linalg.norm(q_xy - t_xy, axis=1)
    rotation_ok = metres_ok = None
    if predictions.rotation_deg is not None:
        ok = rotation_correct(predictions.rotation_deg, _yaw(query_poses, query_names),
                              _yaw(map_poses, predictions.exemplar))
        rotation_ok = np.where(near <= ROTATION_WITHIN_M, ok, np.nan)
    if predictions.metres is not None and np.isfinite(predictions.metres).any():
        ok = np.abs(predictions.metres - np.linalg.norm(q_xy - p_xy, axis=1)) <= METRES_TOLERANCE
        metres_ok = np.where(near < METRES_WITHIN_M, ok, np.nan)
    return MethodResult(
        name=name, scene=np.full(len(query_names), scene, dtype=object), query=query_names,
        predicted=list(predictions.exemplar), truth=truth,
        error_m=place_errors(p_xy, t_xy), distance_m=near,
        rotation_ok=rotation_ok, metres_ok=metres_ok,
        seconds=np.asarray(predictions.seconds_per_query[WARM_UP:], float),
        condition=Condition(condition),
    )


def pooled(name: str, parts: list[MethodResult]) -> MethodResult:
    """Scenes' results as one, in order."""

    def extra(key: str) -> np.ndarray | None:
        if all(getattr(p, key) is None for p in parts):
            return None
        return np.concatenate([np.full(p.queries, np.nan) if getattr(p, key) is None
                               else getattr(p, key) for p in parts])

    return MethodResult(
        name=name, scene=np.concatenate([p.scene for p in parts]),
        query=[q for p in parts for q in p.query],
        predicted=[q for p in parts for q in p.predicted],
        truth=[q for p in parts for q in p.truth],
        error_m=np.concatenate([p.error_m for p in parts]),
        distance_m=np.concatenate([p.distance_m for p in parts]),
        rotation_ok=extra("rotation_ok"), metres_ok=extra("metres_ok"),
        seconds=np.concatenate([p.seconds for p in parts]),
        condition=parts[0].condition,
    )


def evaluate_conditions(
    method: Method, data_dir: Path, conditions: list[Condition],
    on_scene: Callable[[str], None] | None = None,
) -> dict[Condition, MethodResult]:
    """Run one method over every evaluation scene under each condition (the map side built
    once a scene, `Method.localize_each`) and score each condition's pooled queries."""
    conditions = [Condition(c) for c in conditions]
    scenes = {c: scene_dirs(data_dir, c) for c in conditions}
    parts: dict[Condition, list[MethodResult]] = {c: [] for c in conditions}
    for i, (mapping_dir, _) in enumerate(scenes[conditions[0]]):
        scene = mapping_dir.parent.name
        if on_scene is not None:
            on_scene(scene)
        folders = [scenes[c][i] for c in conditions]
        if any(m != mapping_dir for m, _ in folders):
            raise FileNotFoundError(f"{data_dir}: the conditions do not share their scenes")
        map_poses = read_poses(mapping_dir / "poses.csv")
        each = method.localize_each(mapping_dir, [q for _, q in folders])
        for condition, (_, queries_dir), predictions in zip(conditions, folders, each):
            parts[condition].append(score_scene(
                method.name, scene, map_poses, read_poses(queries_dir / "poses.csv"),
                predictions, condition))
    return {c: pooled(method.name, parts[c]) for c in conditions}


def evaluate(
    method: Method, data_dir: Path, on_scene: Callable[[str], None] | None = None,
    condition: Condition = Condition.as_mapped,
) -> MethodResult:
    """Run one method over every evaluation scene and score the pooled queries."""
    return evaluate_conditions(method, data_dir, [condition], on_scene)[Condition(condition)]
