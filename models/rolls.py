"""Roll branching on descriptors in numpy: the query path's rolls, distances and rotation.

Conventions of docs/CONVENTIONS.md: z has shape (w, d); z_k is z rolled left by k columns;
D(q, e) = min_k ||z_k(q) - z_0(e)||_2, and the best k * 360 / w (refined below one bin) is
the relative rotation yaw_e - yaw_q. The training losses need gradients and use the torch
forms in models/ocnn.py (tested equal to these).
"""

from __future__ import annotations

import numpy as np


def roll_branches(z: np.ndarray) -> np.ndarray:
    """(B, w, d) -> (B, w, w * d): row k is z rolled left by k columns, flattened.

    The paper's roll-branching output; a query is searched in the map as these w rows.
    """
    w = z.shape[1]
    index = (np.arange(w)[:, None] + np.arange(w)[None, :]) % w  # [k, c] = (c + k) % w
    return z[:, index].reshape(z.shape[0], w, -1)


def _euclidean(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(B, M), (N, M) -> (B, N) L2 distances; float64 Gram, so exact matches give ~1e-8."""
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    squared = (a64 * a64).sum(1)[:, None] + (b64 * b64).sum(1)[None, :] - 2 * a64 @ b64.T
    return np.sqrt(np.maximum(squared, 1e-18)).astype(a.dtype)


def roll_distances(zq: np.ndarray, ze: np.ndarray) -> np.ndarray:
    """(B, w, d), (N, w, d) -> (B, N, w): entry k = ||roll_left(zq, k) - ze||_2."""
    batch, w = zq.shape[:2]
    rolled = roll_branches(zq).reshape(batch * w, -1)
    distances = _euclidean(rolled, ze.reshape(len(ze), -1))  # (B * w, N)
    return distances.reshape(batch, w, -1).transpose(0, 2, 1)


def feature_distance(zq: np.ndarray, ze: np.ndarray, roll: bool = True) -> np.ndarray:
    """(B, w, d), (N, w, d) -> (B, N): min over rolls k, or k = 0 only when roll is off."""
    if roll:
        return roll_distances(zq, ze).min(axis=2)
    return _euclidean(zq.reshape(len(zq), -1), ze.reshape(len(ze), -1))


def rotation_from_roll_distances(distances: np.ndarray) -> np.ndarray:
    """(..., w) roll distances -> relative rotation in degrees [0, 360), below one bin.

    Best k refined by a parabola through the distances at k - 1, k, k + 1 (circularly).
    """
    distances = np.asarray(distances)
    w = distances.shape[-1]
    best = distances.argmin(axis=-1)[..., None]
    left = np.take_along_axis(distances, (best - 1) % w, -1)
    centre = np.take_along_axis(distances, best, -1)
    right = np.take_along_axis(distances, (best + 1) % w, -1)
    curvature = left - 2 * centre + right
    offset = np.where(
        curvature > 0, 0.5 * (left - right) / np.maximum(curvature, 1e-12), 0.0
    ).clip(-0.5, 0.5)
    return (((best + offset) * (360.0 / w)) % 360.0)[..., 0]


def relative_rotation_deg(zq: np.ndarray, ze: np.ndarray) -> np.ndarray:
    """(B, w, d), (N, w, d) -> (B, N) yaw_e - yaw_q in degrees [0, 360)."""
    return rotation_from_roll_distances(roll_distances(zq, ze))
