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
    vectors' squared norms when the caller already has them. Many candidates are first
    narrowed in float32 (`_contenders`) to those that can be among the k.
    """
    ids = np.asarray(ids)
    if len(ids) > _NARROW_FROM * k:
        keep = _contenders(query, vectors, k)
        ids, vectors = ids[keep], np.asarray(vectors)[keep]
        squared_norms = None if squared_norms is None else np.asarray(squared_norms)[keep]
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


_NARROW_FROM = 2  # candidates a wanted answer, from which a float32 pass narrows them first


def _contenders(query: np.ndarray, vectors: np.ndarray, k: int) -> np.ndarray:
    """(M,) bool: the candidates that can be among the k best, from float32 distances.

    A float32 squared distance |e|^2 + |q|^2 - 2 e.q is within ``slack`` = 2 dim eps
    (|q|^2 + |e|^2) of the exact one (each of the three terms within dim eps of its
    magnitude), so every one of the exact k best lies within 2 slack of the float32 k-th:
    kept, and the float64 ranking of those kept is the ranking of all.
    """
    e = np.asarray(vectors, np.float32)
    q = np.asarray(query, np.float32)
    e_sq, q_sq = np.einsum("nd,nd->n", e, e), np.einsum("rd,rd->r", q, q)
    best = (e_sq[:, None] + q_sq[None] - 2 * (e @ q.T)).min(axis=1)
    slack = 2 * e.shape[1] * float(np.finfo(np.float32).eps) * (q_sq.max() + e_sq.max())
    return best <= np.partition(best, k - 1)[k - 1] + 2 * slack
