"""The roll-key shortlist of the embedded store: a FAISS flat index over the exemplars' keys.

A query searched as its w rolls would cost w searches of the whole map (w x N x dim). The
key (db/roll_key.py) is one vector an exemplar whose distance is a lower bound of the
min-over-rolls distance, so one key search (N x key_dim; 1,760 against 20 x 3,200 floats an
exemplar for the default model) shortlists the exemplars, and `rescore` ranks them exactly
at all rolls (db/hits.py).

The keys are computed from the stored vectors (never stored: a map's files stay as they
were), when a map is first searched, and kept up to date by the store's adds and removals.
"""

from __future__ import annotations

import faiss
import numpy as np
from ocnn_cli.db.hits import Hit
from ocnn_cli.db.index import excluding, rescore_candidates
from ocnn_cli.db.roll_key import roll_key, shortlist_depth


class KeyIndex:
    """The keys of a map's vectors (N, w * d) under the map's ids, in memory."""

    def __init__(self, w: int, dim: int) -> None:
        self.w = w
        self.d = dim // w
        self._index = faiss.IndexIDMap2(faiss.IndexFlatL2((w // 2 + 1) * self.d))

    @classmethod
    def of(cls, ids: np.ndarray, vectors: np.ndarray, w: int) -> KeyIndex:
        """The keys of ``vectors`` (N, dim) under ``ids``."""
        keys = cls(w, vectors.shape[1])
        keys.add(ids, vectors)
        return keys

    def __len__(self) -> int:
        return int(self._index.ntotal)

    def keys(self, vectors: np.ndarray) -> np.ndarray:
        """(N, key_dim) float32 keys of (N, dim) vectors."""
        return roll_key(np.asarray(vectors).reshape(len(vectors), self.w, self.d))

    def add(self, ids: np.ndarray, vectors: np.ndarray) -> None:
        for start in range(0, len(ids), _ADD_CHUNK):  # float64 FFT: a bounded batch at a time
            part = slice(start, start + _ADD_CHUNK)
            self._index.add_with_ids(self.keys(vectors[part]), np.asarray(ids[part], np.int64))

    def remove(self, ids: np.ndarray) -> None:
        self._index.remove_ids(np.ascontiguousarray(ids, dtype=np.int64))

    def nearest(self, query_keys: np.ndarray, m: int,
                selector: faiss.IDSelector | None = None) -> np.ndarray:
        """(B, m) ids of the ``m`` nearest keys of each query key (B, key_dim), nearest first,
        among the ids ``selector`` keeps; id -1 pads a short result."""
        params = None if selector is None else faiss.SearchParameters(sel=selector)
        return self._index.search(query_keys, m, params=params)[1]


_ADD_CHUNK = 4096
_CHUNK = 64  # queries per FAISS call in a batch search


def are_rolls(queries: np.ndarray, w: int) -> bool:
    """Whether each query's rows (B, R, w * d) are its first row rolled left by 0 .. w - 1
    columns (a roll-branched query, docs/CONVENTIONS.md), so that the key stands for them."""
    b, r, dim = queries.shape
    if r != w or w < 2:
        return False
    columns = (np.arange(w)[:, None] + np.arange(w)[None, :]) % w  # [k, c] = (c + k) % w
    z = queries[:, 0].reshape(b, w, dim // w)
    return bool(np.array_equal(queries, z[:, columns].reshape(b, w, dim)))


def search_keys(keys: KeyIndex, index: faiss.Index, queries: np.ndarray, k: int,
                exclude: np.ndarray | None = None) -> list[list[Hit]]:
    """Top-k exemplars under min-over-rolls distance for each query (B, w, dim) given as its
    rolls (`are_rolls`), the ids in ``exclude`` left out: the `shortlist_depth` (k) nearest
    keys, re-scored at all rolls from the vectors in ``index``.

    The key's distance bounds the feature distance from below, but is coarser (it drops the
    phases): an exemplar outside the shortlist can be nearer than one inside it. The depth
    is chosen so that the answers equal an exhaustive search's on real descriptors
    (benchmarks/key_shortlist.py); a map no larger than it is searched exhaustively.
    """
    m = min(shortlist_depth(k, len(keys)), len(keys))
    selector = excluding(exclude)
    results: list[list[Hit]] = []
    for start in range(0, len(queries), _CHUNK):
        chunk = queries[start : start + _CHUNK]
        labels = keys.nearest(keys.keys(chunk[:, 0]), m, selector)
        results += rescore_candidates(index, chunk, labels, k)
    return results
