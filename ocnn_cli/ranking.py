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
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ocnn_cli.db.hits import Hit
from ocnn_cli.db.interface import Store
from ocnn_cli.models.openset import TOP_K
from ocnn_cli.models.rolls import roll_branches
from ocnn_cli.rerank import RerankError, RerankSettings, reorder, settings_for
from ocnn_cli.timing import stage

if TYPE_CHECKING:  # descriptors loads a runtime: imported when a model is, not with this module
    from ocnn_cli.descriptors import Embedder


SEARCH, RERANKED = "search", "rerank"  # which stage decided a ranking's order
OLD_MAP = ("the map keeps no fine descriptors (built before they were, or with another "
           "network export): answered by the search alone; `ocnn map build --rebuild` "
           "embeds it again with them")
NO_FINE_MAP = "the model has no fine map to re-rank by: answered by the search alone"


@dataclass
class Ranked:
    """One query's nearest rows of the map, best first: the search hits and the map rows;
    after a re-rank, in its order, with the search's own ranking in ``coarse``."""

    hits: list[Hit]
    rows: list[dict[str, Any]]
    decided_by: str = SEARCH
    note: str | None = None  # why a re-rank that was asked for did not run
    coarse: Ranked | None = None
    # Re-ranked candidates' fine roll distances, by exemplar id (the rotation reads them).
    fine_rolls: dict[int, np.ndarray] = field(default_factory=dict)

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
        """What the "not in the map" rule reads (models/openset.py): the search's first
        `TOP_K` distances and positions, however many rows were asked for."""
        if self.coarse is not None:
            return self.coarse.decision_inputs()
        head = Ranked(self.hits[:TOP_K], self.rows[:TOP_K])
        return head.distances, head.positions


def query_rolls(z: np.ndarray, roll: bool) -> np.ndarray:
    """(B, w, d) descriptors -> (B, w, w*d): the rolls z_0 .. z_{w-1} of each
    (CONVENTIONS.md), or (B, 1, w*d): just z_0."""
    rolls = roll_branches(z)
    return rolls if roll else rolls[:, :1]


def search_depth(embedder: Embedder, top_k: int, rerank: int = 0) -> int:
    """How many rows to rank: ``top_k``, or the more that the model's rule or the re-rank
    (its depth ``rerank``) reads."""
    rule = TOP_K if embedder.openset is not None else 0
    return max(top_k, rule, rerank)


def rerank_depth(embedder: Embedder, rerank: str | int, name: str = "rerank") -> int:
    """The shortlist a query re-ranks: ``"auto"`` is the model's default (`settings_for`:
    O-CNN and NetVLAD checkpoints; 0 for those without a fine map), ``"none"`` 0 (the paper's
    single stage), a whole number that depth. ``name``: how errors spell the parameter."""
    if rerank == "auto":
        if embedder.fine_shape is None:
            return 0
        return settings_for(embedder.meta.get("variant")).depth
    if rerank == "none":
        return 0
    if isinstance(rerank, str) and rerank.isdigit():
        rerank = int(rerank)
    if isinstance(rerank, bool) or not isinstance(rerank, (int, np.integer)) or not (
            1 <= rerank <= TOP_K):
        raise RerankError(f"{name} must be auto, none or a depth from 1 to {TOP_K}, "
                         f"not {rerank!r}")
    return int(rerank)


def rank(store: Store, embedder: Embedder, z: np.ndarray, k: int,
         exclude: Iterable[int] = (), fine: np.ndarray | None = None, depth: int = 0,
         timings: dict[str, float] | None = None) -> list[Ranked]:
    """The ``k`` nearest rows of ``store`` for each descriptor of ``z`` (B, w, d), by
    min-over-rolls distance, leaving out the rows whose ids are in ``exclude``; with a
    ``depth``, the first ``depth`` of them re-ranked by the queries' ``fine`` maps
    (B, *fine_shape). ``timings`` gets the seconds of the search and of the re-rank."""
    with stage(timings, "search"):
        hits = store.search_batch(query_rolls(z, embedder.roll), k=k, exclude=exclude)
        ids = sorted({h.id for query in hits for h in query})
        rows = dict(zip(ids, store.get(ids))) if ids else {}
        ranked = [Ranked(query, [rows[h.id] for h in query]) for query in hits]
    with stage(timings, "rerank"):
        if not depth:
            return ranked
        if fine is None:
            return [Ranked(r.hits, r.rows, note=NO_FINE_MAP) for r in ranked]
        if store.fine_dim != int(np.prod(fine.shape[1:])):
            return [Ranked(r.hits, r.rows, note=OLD_MAP) for r in ranked]
        settings = settings_for(embedder.meta.get("variant"))
        return [_second_stage(store, r, f, depth, settings) for r, f in zip(ranked, fine)]


def _second_stage(store: Store, ranked: Ranked, fine: np.ndarray, depth: int,
                  settings: RerankSettings) -> Ranked:
    """One query's ranking re-ranked by its fine map (ocnn_cli/rerank.py)."""
    n = min(depth, len(ranked.hits))
    candidates = store.fine([h.id for h in ranked.hits[:n]])
    if candidates is None:  # an exemplar without one: `map verify` names it
        return Ranked(ranked.hits, ranked.rows, note=OLD_MAP)
    shape = (n, *fine.shape)
    done = reorder(ranked.hits, ranked.positions, fine, candidates.reshape(shape), settings)
    return Ranked([ranked.hits[i] for i in done.order], [ranked.rows[i] for i in done.order],
                  decided_by=RERANKED, coarse=ranked,
                  fine_rolls={ranked.hits[i].id: done.fine_rolls[i] for i in range(n)})
