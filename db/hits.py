"""Exact re-scoring of candidate exemplars against a query's rolls: the last step of every
search, whatever shortlisted the candidates (FAISS over the rolls, a rotation-invariant
key, a database's ANN index)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Hit:
    """One search result: an exemplar and how well the query's rolls match it.

    `distance` is min over rolls of ||q_r - e||_2, reached at roll `best_roll`;
    `roll_distances[r]` is ||q_r - e||_2 for every roll r (exact: computed from the stored
    vector), so a caller can interpolate the rotation below one bin.
    """

    id: int
    distance: float
    best_roll: int
    roll_distances: np.ndarray


def rescore(query: np.ndarray, ids: np.ndarray, vectors: np.ndarray, k: int,
            squared_norms: np.ndarray | None = None) -> list[Hit]:
    """The ``k`` best of the candidates ``ids`` (M,) with stored ``vectors`` (M, dim) for one
    query's rolls ``query`` (R, dim), by min-over-rolls distance, ties broken by id.

    One matrix product in float64 (an exact match comes out ~1e-8), then float32 like the
    stored vectors: distances that agree to that precision tie. ``squared_norms`` are the
    vectors' squared norms when the caller already has them.
    """
    stored = np.asarray(vectors, np.float64)
    if squared_norms is None:
        squared_norms = np.einsum("nd,nd->n", stored, stored)
    q = np.asarray(query, np.float64)
    squared = squared_norms[:, None] + np.einsum("rd,rd->r", q, q)[None] - 2 * (stored @ q.T)
    per_roll = np.sqrt(np.maximum(squared, 0.0)).astype(np.float32)
    best = per_roll.min(axis=1)
    order = np.lexsort((ids, best))[:k]
    return [Hit(id=int(ids[j]), distance=float(best[j]), best_roll=int(per_roll[j].argmin()),
                roll_distances=per_roll[j].copy()) for j in order]
