"""The paper's metrics (Sec. V): recall-tolerance, recall-distance, and the answer's extras.

Every function takes positions as (N, 2) arrays in metres. The ground-truth closest place of
a query is the map exemplar nearest to it in position.
"""

from __future__ import annotations

import numpy as np

TOLERANCES = tuple(round(0.1 * i, 1) for i in range(11))  # e = 0, 0.1, ..., 1.0 m
DISTANCE_BINS = ((0.0, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.0), (2.0, 3.0))
DISTANCE_TOLERANCE = 0.5
ROTATION_BIN_DEG = 18.0  # one roll step of a 20-column descriptor: 360 / 20
EPSILON = 1e-6  # absorbs float noise in the tolerance comparisons


def ground_truth_places(query_xy: np.ndarray, map_xy: np.ndarray) -> np.ndarray:
    """Index of the map exemplar nearest in position to each query."""
    d = np.linalg.norm(query_xy[:, None, :] - map_xy[None, :, :], axis=-1)
    return d.argmin(axis=1)


def place_errors(predicted_xy: np.ndarray, truth_xy: np.ndarray) -> np.ndarray:
    """Metres between each predicted exemplar and the ground-truth one."""
    return np.linalg.norm(predicted_xy - truth_xy, axis=-1)


def correct_within(errors: np.ndarray, tolerances=TOLERANCES) -> np.ndarray:
    """(N, T) bool: query n's place error is within tolerance t.

    At e = 0 only the ground-truth exemplar itself counts (`EPSILON` absorbs float noise).
    """
    return np.asarray(errors)[:, None] <= np.asarray(tolerances, float)[None, :] + EPSILON


def recall_tolerance(
    predicted_xy: np.ndarray, truth_xy: np.ndarray, tolerances=TOLERANCES
) -> np.ndarray:
    """Share of queries whose prediction lies within e of the ground truth, for each e."""
    return correct_within(place_errors(predicted_xy, truth_xy), tolerances).mean(axis=0)


def distance_bin(distance: np.ndarray, bins=DISTANCE_BINS) -> np.ndarray:
    """(N,) index of each distance's bin, -1 outside every bin. A bin holds distances in
    [low, high), the last bin is closed."""
    distance = np.asarray(distance, float)
    index = np.full(len(distance), -1)
    for i, (low, high) in enumerate(bins):
        last = i == len(bins) - 1
        index[(distance >= low) & ((distance <= high) if last else (distance < high))] = i
    return index


def recall_distance(
    predicted_xy: np.ndarray,
    truth_xy: np.ndarray,
    query_xy: np.ndarray,
    bins=DISTANCE_BINS,
    tolerance: float = DISTANCE_TOLERANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Recall at a fixed tolerance within bins of the query's distance to its true place.

    Returns (recall per bin, count per bin); an empty bin's recall is NaN (`distance_bin`).
    """
    correct = correct_within(place_errors(predicted_xy, truth_xy), (tolerance,))[:, 0]
    index = distance_bin(np.linalg.norm(query_xy - truth_xy, axis=-1), bins)
    counts = np.asarray([int((index == i).sum()) for i in range(len(bins))])
    recalls = [float(correct[index == i].mean()) if n else float("nan")
               for i, n in enumerate(counts)]
    return np.asarray(recalls), counts


def angle_error_deg(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Absolute circular difference of angles in degrees, in [0, 180]."""
    diff = (np.asarray(predicted) - np.asarray(truth) + 180.0) % 360.0 - 180.0
    return np.abs(diff)


def rotation_accuracy(
    predicted_rotation: np.ndarray,
    query_yaw: np.ndarray,
    exemplar_yaw: np.ndarray,
    within_deg: float = ROTATION_BIN_DEG,
) -> float:
    """Share of queries whose estimated rotation to the predicted exemplar is within a bin.

    The true rotation is ``yaw_e - yaw_q`` (docs/CONVENTIONS.md).
    """
    return float(rotation_correct(predicted_rotation, query_yaw, exemplar_yaw, within_deg).mean())


def rotation_correct(
    predicted_rotation: np.ndarray,
    query_yaw: np.ndarray,
    exemplar_yaw: np.ndarray,
    within_deg: float = ROTATION_BIN_DEG,
) -> np.ndarray:
    """(N,) bool: the estimated rotation to the predicted exemplar is within a bin of the
    truth, ``yaw_e - yaw_q``."""
    truth = (np.asarray(exemplar_yaw) - np.asarray(query_yaw)) % 360.0
    return angle_error_deg(predicted_rotation, truth) <= within_deg
