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
        # The largest squared norm added (never lowered by a removal: an upper bound), which
        # bounds FAISS's float32 rounding of every key distance.
        self.max_sq_norm = 0.0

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
            keys = self.keys(vectors[part])
            self.max_sq_norm = max(self.max_sq_norm,
                                   float(np.einsum("nd,nd->n", keys, keys).max(initial=0)))
            self._index.add_with_ids(keys, np.asarray(ids[part], np.int64))

    def remove(self, ids: np.ndarray) -> None:
        self._index.remove_ids(np.ascontiguousarray(ids, dtype=np.int64))

    def nearest(self, query_keys: np.ndarray, m: int,
                selector: faiss.IDSelector | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(B, m) squared key distances (ascending) and ids of the ``m`` nearest keys of each
        query key (B, key_dim), among the ids ``selector`` keeps; id -1 pads a short result."""
        params = None if selector is None else faiss.SearchParameters(sel=selector)
        return self._index.search(query_keys, m, params=params)


_ADD_CHUNK = 4096
_CHUNK = 64  # queries per FAISS call in a batch search
_GROWTH = 4  # a shortlist the bound cannot prove is searched again this many times deeper
# FAISS's float32 squared distances are trusted to this share of (|q|^2 + |e|^2).
_ROUNDING = 1e-4


def are_rolls(queries: np.ndarray, w: int) -> bool:
    """Whether each query's rows (B, R, w * d) are its first row rolled by 0 .. w - 1 columns
    (what a roll-branched query is, docs/CONVENTIONS.md), so that the key stands for them."""
    b, r, dim = queries.shape
    if r != w or w < 2:
        return False
    z = queries[:, 0].reshape(b, w, dim // w)
    return all(np.array_equal(queries[:, k], np.roll(z, -k, axis=1).reshape(b, dim))
               for k in range(1, w))


def search_keys(keys: KeyIndex, index: faiss.Index, queries: np.ndarray, k: int,
                exclude: np.ndarray | None = None) -> list[list[Hit]]:
    """Top-k exemplars under min-over-rolls distance for each query (B, w, dim) given as its
    rolls (`are_rolls`), the ids in ``exclude`` left out, exactly as a search of every
    exemplar at all rolls would find them.

    The `shortlist_depth` nearest keys are re-scored at all rolls from the vectors in
    ``index``. Every exemplar left out has a key distance at least the shortlist's last,
    and its feature distance is at least its key distance: when that last key distance is
    above the k-th feature distance found, no exemplar left out can be among the k, and the
    answer is proven. Otherwise (rare on real descriptors: `benchmarks/key_shortlist.py`)
    that query's shortlist is made `_GROWTH` times deeper until it is, or holds every
    exemplar.
    """
    selector = excluding(exclude)
    results: list[list[Hit]] = []
    for start in range(0, len(queries), _CHUNK):
        chunk = queries[start : start + _CHUNK]
        query_keys = keys.keys(chunk[:, 0])
        m = shortlist_depth(k)
        hits = [[] for _ in chunk]
        todo = np.arange(len(chunk))
        while len(todo):
            m = min(m, len(keys))
            bound, labels = keys.nearest(query_keys[todo], m, selector)
            found = rescore_candidates(index, chunk[todo], labels, k)
            unproven = []
            for i, row, last, answer in zip(todo, labels, bound[:, -1], found, strict=True):
                hits[i] = answer
                if not _proven(answer, k, row, last, query_keys[i], keys.max_sq_norm, m,
                               len(keys)):
                    unproven.append(i)
            todo = np.array(unproven, np.int64)
            m *= _GROWTH
        results += hits
    return results


def _proven(answer: list[Hit], k: int, row: np.ndarray, last: float, query_key: np.ndarray,
            max_sq_norm: float, m: int, n: int) -> bool:
    """Whether a shortlist's answer is the exhaustive one (`search_keys`)."""
    if m >= n or row[-1] < 0:  # every exemplar (that the selector keeps) was re-scored
        return True
    if len(answer) < k:
        return False
    rounding = _ROUNDING * (float(query_key @ query_key) + max_sq_norm)
    return float(answer[-1].distance) ** 2 + rounding < last
