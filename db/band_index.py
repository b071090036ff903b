"""The roll-band shortlist of the embedded store: the exemplars' bands in memory, block by block.

A query searched at its w rolls over the whole map costs w x N x dim. Each exemplar's band
(db/roll_band.py: its lowest harmonics along the roll axis, 1,760 values against 3,200 for
the default model) bounds the feature distance at each roll from below, and keeps the
phases, so each roll's few nearest bands shortlist the exemplars (`shortlist_sizes`), and
`rescore` ranks them exactly at all rolls (db/hits.py). The database map does the same in
SQL (db/pg_store.py).

The bands are kept block-major (blocks, N, d), so that the map's inner products with a
query's rolls are one batched matrix product with the query's factored bands
(`band_factors`: 2 columns a block for a descriptor's w rolls, not w): the band distances at
all 20 rolls cost two products a stored value. They are computed from the stored vectors
(never stored: a map's files stay as they were) when a map is first searched, and kept up
to date by the store's adds and removals.
"""

from __future__ import annotations

import faiss
import numpy as np
from ocnn_cli.db.hits import Hit
from ocnn_cli.db.index import rescore_candidates
from ocnn_cli.db.roll_band import (
    band_dims,
    band_factors,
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
        blocks = band_dims(w, self.d) // self.d
        self._blocks = np.empty((blocks, 0, self.d), np.float32)  # (blocks, capacity, d)
        self._norms = np.empty(0, np.float32)  # squared norms of the bands
        self._ids = np.empty(0, np.int64)
        self._n = 0

    @classmethod
    def of(cls, ids: np.ndarray, vectors: np.ndarray, w: int) -> BandIndex:
        """The bands of ``vectors`` (N, dim) under ``ids``."""
        bands = cls(w, vectors.shape[1])
        bands.add(ids, vectors)
        return bands

    def __len__(self) -> int:
        return self._n

    def add(self, ids: np.ndarray, vectors: np.ndarray) -> None:
        ids = np.asarray(ids, np.int64)
        self._reserve(self._n + len(ids))
        for start in range(0, len(ids), _ADD_CHUNK):  # float64 FFT: a bounded batch at a time
            part = slice(start, start + _ADD_CHUNK)
            rows = np.asarray(vectors[part])
            bands = roll_band(rows.reshape(len(rows), self.w, self.d), self.frequencies)
            at = slice(self._n, self._n + len(bands))
            self._blocks[:, at] = bands.reshape(len(bands), -1, self.d).transpose(1, 0, 2)
            self._norms[at] = np.einsum("nd,nd->n", bands, bands)
            self._ids[at] = ids[part]
            self._n += len(bands)

    def _reserve(self, n: int) -> None:
        """Room for ``n`` bands, growing by a quarter (an add of one copies only now and then,
        and a large map's first add holds a quarter more, not twice)."""
        if n <= len(self._ids):
            return
        capacity = max(n, len(self._ids) + len(self._ids) // 4, 64)
        blocks = np.empty((len(self._blocks), capacity, self.d), np.float32)
        blocks[:, : self._n] = self._blocks[:, : self._n]
        norms, ids = np.empty(capacity, np.float32), np.empty(capacity, np.int64)
        norms[: self._n], ids[: self._n] = self._norms[: self._n], self._ids[: self._n]
        self._blocks, self._norms, self._ids = blocks, norms, ids

    def remove(self, ids: np.ndarray) -> None:
        keep = np.flatnonzero(~_member(self._ids[: self._n], ids))
        self._blocks[:, : len(keep)] = self._blocks[:, keep]
        self._norms[: len(keep)], self._ids[: len(keep)] = self._norms[keep], self._ids[keep]
        self._n = len(keep)

    def shortlist(self, queries: np.ndarray, per_roll: int, depth: int,
                  exclude: np.ndarray) -> np.ndarray:
        """(B, depth) candidate ids of queries (B, R, dim), -1 padding: each row's
        ``per_roll`` nearest bands among the ids not in ``exclude``, merged (`merge_rolls`)."""
        n = self._n
        left_out = _member(self._ids[:n], exclude) if len(exclude) else None
        per_roll = min(per_roll, n - (0 if left_out is None else int(left_out.sum())))
        out = np.full((len(queries), depth), -1, np.int64)
        if per_roll <= 0:
            return out
        factors = [band_factors(rows, self.w, self.frequencies) for rows in queries]
        for group in _groups([f[0].shape[2] for f in factors], n):
            columns = np.concatenate([factors[i][0] for i in group], axis=2)
            products = np.matmul(self._blocks[:, :n], columns)  # (blocks, n, columns)
            first = 0
            for i in group:
                own, mixing = factors[i]
                mine = products[:, :, first : first + own.shape[2]]
                first += own.shape[2]
                inner = np.tensordot(mine, mixing, axes=([0, 2], [0, 1]))  # (n, R)
                bands = np.einsum("bdj,bjr->rbd", own, mixing)
                squared = self._norms[:n, None] + np.einsum("rbd,rbd->r", bands, bands) - 2 * inner
                if left_out is not None:
                    squared[left_out] = np.inf
                nearest = np.argpartition(squared, per_roll - 1, axis=0)[:per_roll]
                merged = merge_rolls(np.take_along_axis(squared, nearest, axis=0),
                                     self._ids[nearest], depth)
                out[i, : len(merged)] = merged
        return out


_ADD_CHUNK = 4096
_CHUNK = 64  # queries per call in a batch search
_PRODUCTS = 1 << 24  # floats of inner products one matrix product makes at most (64 MB)


def _groups(columns: list[int], n: int) -> list[list[int]]:
    """Consecutive queries whose columns (``columns[i]`` each) against ``n`` bands fit in one
    product of `_PRODUCTS` floats (a query alone where its own do not)."""
    groups: list[list[int]] = []
    held = 0
    for i, c in enumerate(columns):
        if groups and (held + c) * n <= _PRODUCTS:
            groups[-1].append(i)
            held += c
        else:
            groups.append([i])
            held = c
    return groups


def _member(values: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(len(values),) bool: which of ``values`` are in ``ids`` (`np.isin` without its import of
    numpy.ma, a cold query's 10-20 ms)."""
    ids = np.sort(np.asarray(ids, np.int64))
    if not len(ids):
        return np.zeros(len(values), bool)
    at = np.minimum(np.searchsorted(ids, values), len(ids) - 1)
    return ids[at] == values


def search_bands(bands: BandIndex, index: faiss.Index, queries: np.ndarray, k: int,
                 exclude: np.ndarray) -> list[list[Hit]]:
    """Top-k exemplars under min-over-rolls distance for each query (B, R, dim), the ids in
    ``exclude`` left out: the band shortlist (`shortlist_sizes`), re-scored at all rolls from
    the vectors in ``index``.

    The band's distance bounds the feature distance at each roll from below, but is coarser
    (it drops the high frequencies): an exemplar outside the shortlist can be nearer than one
    inside it. The depths are chosen so that the answers equal an exhaustive search's on
    real descriptors and on large synthetic maps (benchmarks/fleet.py).
    """
    per_roll, depth = shortlist_sizes(k)
    results: list[list[Hit]] = []
    for start in range(0, len(queries), _CHUNK):
        chunk = queries[start : start + _CHUNK]
        results += rescore_candidates(index, chunk, bands.shortlist(chunk, per_roll, depth,
                                                                    exclude), k)
    return results
