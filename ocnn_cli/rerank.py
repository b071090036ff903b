"""The second stage of a query: re-ranking the search's shortlist by the fine maps.

The search (ocnn_cli/ranking.py) compares pooled descriptors, which average away the detail
that tells exemplars 0.1 m apart. Each exemplar's fine map (models/fine.py: one unit local
descriptor a cell of the backbone's feature map, columns first) is kept in the map; a query's
fine map is compared with each shortlisted exemplar's at every roll, as the descriptors are
(docs/CONVENTIONS.md: roll k turns the query left by k columns). For an equirectangular
panorama the geometric model between two nearby views is a circular column shift plus a
little parallax: ``tolerance`` lets each column of the exemplar match the query's within
that many columns of the roll (max-pooled), so one bin of parallax is not a mismatch.

The map keeps each fine map as int8 codes (`encode`: a quarter of float32's bytes, and
decoded ten times faster than float16); the similarity at roll k, s_k, is the cosine of the
query's rolled map and the exemplar's decoded one, so the codes' scale drops out. The fine
distance is sqrt(2 - 2 s_k), the L2 distance of unit maps like the coarse one.

The shortlist's first ``depth`` candidates are reordered by coarse + ``weight`` x fine
distance (or the fine distance alone, the product's choice), among those within
``radius_m`` of the coarse best (the rest keep their coarse
order after them): the re-rank moves the answer among neighbours of the search's own
answer, so a query that the search places well is not sent to a look-alike far away. The
relative rotation comes from the fine roll distances (a bin refined by a parabola,
models/rolls.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocnn_cli.db.store import Hit
from ocnn_cli.models.rolls import rotation_from_roll_distances


class RerankError(ValueError):
    """A ``rerank`` value that is not auto, none or a shortlist depth."""


@dataclass(frozen=True)
class RerankSettings:
    """How the second stage scores and fuses (each chosen on the validation split: the
    module `RERANK` constants below say which values, and docs/RESULTS.md how)."""

    depth: int  # the shortlist's first candidates that are re-ranked
    weight: float | None  # fused distance = coarse + weight * fine; None: fine alone
    radius_m: float | None  # only candidates this close to the coarse best (None: all)
    tolerance: int  # columns of parallax each exemplar column may match within


# The product's second stage, a model family's own: depth, weight, radius and tolerance each
# chosen on the validation split (benchmarks/rerank_choice.py; docs/RESULTS.md), never on
# the evaluation split, for the checkpoints shipped (the rule: the average over the three
# seeds of each recipe). Neither gains from a gate or a fused coarse distance.
RERANK = RerankSettings(depth=5, weight=None, radius_m=None, tolerance=0)
NETVLAD_RERANK = RerankSettings(depth=20, weight=None, radius_m=None, tolerance=1)


def settings_for(variant: str | None) -> RerankSettings:
    """The second stage's settings for a model of this variant (its card's; `map_meta`)."""
    return NETVLAD_RERANK if variant == "netvlad" else RERANK


def _roll_index(w: int) -> np.ndarray:
    """[k, c] = (c + k) % w: the query column that exemplar column c meets at roll k."""
    return (np.arange(w)[None, :] + np.arange(w)[:, None]) % w


CODE_MAX = 127  # int8 codes span -127 .. 127


def encode(fine: np.ndarray) -> np.ndarray:
    """(N, ...) fine maps -> (N, values) int8 codes, each map scaled by its own largest value
    (what the map keeps; `fine_similarities` reads them as they are)."""
    flat = np.asarray(fine, np.float32).reshape(len(fine), -1)
    scale = np.abs(flat).max(axis=1, keepdims=True).clip(1e-12)
    return np.rint(flat * (CODE_MAX / scale)).astype(np.int8)


def _cell_similarities(query: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """(W, V), (K, W, V) -> (K, W, W): [k, roll, c] = <query column c + roll, column c>,
    over the norms of the two maps (any scale of either: float maps or int8 codes)."""
    k, w, v = candidates.shape
    q = np.asarray(query, np.float32)
    e = np.asarray(candidates, np.float32).reshape(k * w, v)
    cells = (e @ q.T).reshape(k, w, w)  # [k, c, query column]
    norms = np.sqrt(np.einsum("kcv,kcv->k", e.reshape(k, w, v), e.reshape(k, w, v)))
    cells /= (norms * np.linalg.norm(q)).clip(1e-12)[:, None, None]
    return cells[:, np.arange(w)[None, :], _roll_index(w)]


def _tolerant(per_roll: np.ndarray, tolerance: int) -> np.ndarray:
    """Each exemplar column's best similarity within ``tolerance`` rolls of each roll."""
    if not tolerance:
        return per_roll
    return np.max([np.roll(per_roll, shift, axis=1)
                   for shift in range(-tolerance, tolerance + 1)], axis=0)


def fine_similarities(query: np.ndarray, candidates: np.ndarray,
                      tolerance: int = 0) -> np.ndarray:
    """(W, V) query fine map, (K, W, V) candidates' -> (K, W): the similarity at each roll k,
    sum over exemplar columns c of <query column c + k (+- tolerance, the best), column c>."""
    return _tolerant(_cell_similarities(query, candidates), tolerance).sum(axis=2)


def _distances(similarities: np.ndarray) -> np.ndarray:
    return np.sqrt(np.clip(2.0 - 2.0 * similarities, 0.0, None)).astype(np.float32)


def fine_roll_distances(query: np.ndarray, candidates: np.ndarray,
                        tolerance: int = 0) -> np.ndarray:
    """(K, W) fine distances at each roll: sqrt(2 - 2 s) of `fine_similarities`."""
    return _distances(fine_similarities(query, candidates, tolerance))


@dataclass
class Reordered:
    """What the re-rank did to a shortlist: the new order (indices into it, all of them) and
    each re-ranked candidate's fine roll distances without parallax tolerance (in the
    shortlist's order), which the rotation reads: the tolerance flattens their minimum."""

    order: np.ndarray  # (N,) a permutation of the shortlist
    fine_rolls: np.ndarray  # (n, W) for the first n = min(depth, N) candidates

    def rotation_deg(self, index: int) -> float | None:
        """The refined rotation of the shortlist's ``index``-th candidate (None: not re-ranked)."""
        if index >= len(self.fine_rolls):
            return None
        return float(rotation_from_roll_distances(self.fine_rolls[index]))


def reorder(hits: list[Hit], positions: np.ndarray | None, query_fine: np.ndarray,
            candidates_fine: np.ndarray, settings: RerankSettings) -> Reordered:
    """The shortlist ``hits`` (coarse order; positions (N, 2) or None) reordered by the fused
    distance of its first ``len(candidates_fine)`` (module docstring). Without positions (a
    map of unposed exemplars) the radius gate cannot apply, and all of them take part."""
    n = len(candidates_fine)
    cells = _cell_similarities(query_fine, candidates_fine)
    fine = _distances(_tolerant(cells, settings.tolerance).sum(axis=2)).min(axis=1)
    coarse = np.array([h.distance for h in hits[:n]], np.float64)
    if settings.weight is None:  # the fine distance alone; the coarse one breaks its ties
        fused = np.lexsort((coarse, fine)).argsort().astype(np.float64)
    else:
        fused = coarse + settings.weight * fine
    eligible = np.ones(n, bool)
    if settings.radius_m is not None and positions is not None:
        eligible = np.linalg.norm(positions[:n] - positions[0], axis=1) <= settings.radius_m
    inside = np.flatnonzero(eligible)
    head = inside[np.argsort(fused[inside], kind="stable")]
    order = np.concatenate([head, np.flatnonzero(~eligible), np.arange(n, len(hits))])
    return Reordered(order=order.astype(np.int64), fine_rolls=_distances(cells.sum(axis=2)))
