"""The roll-band shortlist of the embedded store: a FAISS flat index over the exemplars' bands.

A query searched at its w rolls over the whole map costs w x N x dim. Each exemplar's band
(db/roll_band.py: its lowest harmonics along the roll axis, 1,760 values against 3,200 for
the default model) bounds the feature distance at each roll from below, and keeps the
phases, so each roll's few nearest bands shortlist the exemplars (`shortlist_sizes`), and
`rescore` ranks them exactly at all rolls (db/hits.py). The database map does the same in
SQL (db/pg_store.py).

The bands are computed from the stored vectors (never stored: a map's files stay as they
were), when a map is first searched, and kept up to date by the store's adds and removals.
"""

from __future__ import annotations

import faiss
import numpy as np
from ocnn_cli.db.hits import Hit
from ocnn_cli.db.index import excluding, rescore_candidates, search_rows
from ocnn_cli.db.roll_band import (
    band_dims,
    band_frequencies,
    merge_rolls,
    roll_band,
    shortlist_sizes,
)


class BandIndex:
    """The bands of a map's vectors (N, w * d) under the map's ids, in memory."""

    def __init__(self, w: int, dim: int) -> None:
        self.w = w
        self.d = dim // w
        self.frequencies = band_frequencies(w, self.d)
        self._index = faiss.IndexIDMap2(faiss.IndexFlatL2(band_dims(w, self.d)))

    @classmethod
    def of(cls, ids: np.ndarray, vectors: np.ndarray, w: int) -> BandIndex:
        """The bands of ``vectors`` (N, dim) under ``ids``."""
        bands = cls(w, vectors.shape[1])
        bands.add(ids, vectors)
        return bands

    def __len__(self) -> int:
        return int(self._index.ntotal)

    def bands(self, rows: np.ndarray) -> np.ndarray:
        """(..., band_dims) float32 bands of rows (..., dim)."""
        rows = np.asarray(rows)
        return roll_band(rows.reshape(*rows.shape[:-1], self.w, self.d), self.frequencies)

    def add(self, ids: np.ndarray, vectors: np.ndarray) -> None:
        for start in range(0, len(ids), _ADD_CHUNK):  # float64 FFT: a bounded batch at a time
            part = slice(start, start + _ADD_CHUNK)
            self._index.add_with_ids(self.bands(vectors[part]), np.asarray(ids[part], np.int64))

    def remove(self, ids: np.ndarray) -> None:
        self._index.remove_ids(np.ascontiguousarray(ids, dtype=np.int64))

    def shortlist(self, queries: np.ndarray, per_roll: int, depth: int,
                  selector: faiss.IDSelector | None = None) -> np.ndarray:
        """(B, depth) candidate ids of queries (B, R, dim), -1 padding: each row's
        ``per_roll`` nearest bands among the ids ``selector`` keeps, merged (`merge_rolls`)."""
        b, r, _ = queries.shape
        per_roll = min(per_roll, len(self))
        distances, labels = search_rows(self._index, self.bands(queries).reshape(b * r, -1),
                                        per_roll, None, selector)
        out = np.full((b, depth), -1, np.int64)
        for i in range(b):
            part = slice(i * r, (i + 1) * r)
            merged = merge_rolls(distances[part], labels[part], depth)
            out[i, : len(merged)] = merged
        return out


_ADD_CHUNK = 4096
_CHUNK = 64  # queries per FAISS call in a batch search


def search_bands(bands: BandIndex, index: faiss.Index, queries: np.ndarray, k: int,
                 exclude: np.ndarray | None = None) -> list[list[Hit]]:
    """Top-k exemplars under min-over-rolls distance for each query (B, R, dim), the ids in
    ``exclude`` left out: the band shortlist (`shortlist_sizes`), re-scored at all rolls from
    the vectors in ``index``.

    The band's distance bounds the feature distance at each roll from below, but is coarser
    (it drops the high frequencies): an exemplar outside the shortlist can be nearer than one
    inside it. The depths are chosen so that the answers equal an exhaustive search's on
    real descriptors and on large synthetic maps (benchmarks/fleet.py).
    """
    per_roll, depth = shortlist_sizes(k)
    selector = excluding(exclude)
    results: list[list[Hit]] = []
    for start in range(0, len(queries), _CHUNK):
        chunk = queries[start : start + _CHUNK]
        results += rescore_candidates(index, chunk, bands.shortlist(chunk, per_roll, depth,
                                                                    selector), k)
    return results
