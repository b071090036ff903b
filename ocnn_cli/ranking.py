"""Ranking a map's rows for query descriptors: the one path from a descriptor to its nearest
exemplars, taken by the `Localizer`, the precision-recall benchmark and the fitting of the
"not in the map" rule alike.

A descriptor z (w, d) is searched as its w rolls (docs/CONVENTIONS.md): each row's distance
is the minimum over the rolls, and the per-roll distances give the relative rotation. Rows
can be left out by id (a room left out of a map, in the benchmark), which ranks as a map
built without them would.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ocnn_cli.db.hits import Hit
from ocnn_cli.db.interface import Store
from ocnn_cli.models.openset import TOP_K
from ocnn_cli.models.rolls import roll_branches

if TYPE_CHECKING:  # descriptors loads a runtime: imported when a model is, not with this module
    from ocnn_cli.descriptors import Embedder


@dataclass
class Ranked:
    """One query's nearest rows of the map, best first: the search hits and the map rows."""

    hits: list[Hit]
    rows: list[dict[str, Any]]

    @property
    def distances(self) -> np.ndarray:
        """(K,) feature distances, ascending."""
        return np.array([h.distance for h in self.hits], np.float64)

    @property
    def positions(self) -> np.ndarray | None:
        """(K, 2) positions of the rows, or None where one has none."""
        if any(r.get("x") is None for r in self.rows):
            return None
        return np.array([[r["x"], r["y"]] for r in self.rows], np.float64)

    def decision_inputs(self) -> tuple[np.ndarray, np.ndarray | None]:
        """What the "not in the map" rule reads (models/openset.py): the first `TOP_K`
        distances and positions, however many rows were asked for."""
        head = Ranked(self.hits[:TOP_K], self.rows[:TOP_K])
        return head.distances, head.positions


def query_rolls(z: np.ndarray, roll: bool) -> np.ndarray:
    """(B, w, d) descriptors -> (B, w, w*d): the rolls z_0 .. z_{w-1} of each
    (CONVENTIONS.md), or (B, 1, w*d): just z_0."""
    rolls = roll_branches(z)
    return rolls if roll else rolls[:, :1]


def search_depth(embedder: Embedder, top_k: int) -> int:
    """How many rows to rank: ``top_k``, or the more that the model's rule reads."""
    return max(top_k, TOP_K) if embedder.openset is not None else top_k


def rank(store: Store, embedder: Embedder, z: np.ndarray, k: int,
         exclude: Iterable[int] = ()) -> list[Ranked]:
    """The ``k`` nearest rows of ``store`` for each descriptor of ``z`` (B, w, d), by
    min-over-rolls distance, leaving out the rows whose ids are in ``exclude``."""
    hits = store.search_batch(query_rolls(z, embedder.roll), k=k, exclude=exclude)
    ids = sorted({h.id for query in hits for h in query})
    rows = dict(zip(ids, store.get(ids))) if ids else {}
    return [Ranked(query, [rows[h.id] for h in query]) for query in hits]
