"""The FAISS side of a map: building, training, tuning, file I/O and roll search.

Two index kinds exist on disk:

- exact: `IndexIDMap2` over `IndexFlatL2`, the FAISS ids being the `exemplars.id` column;
- IVF: `IndexIVFFlat` with a hashtable direct map (so `reconstruct` and `remove_ids` work by
  id), `nlist = min(4 sqrt(N), N / 39)` lists trained by spherical k-means on the map's own
  vectors (descriptors are unit-norm, CONVENTIONS.md).

A map created with `index_type="ivf"` stays exact while it holds fewer than
`IVF_MIN_TRAIN` exemplars (exact search is still cheap there, and k-means needs data); the
add that reaches that size trains the IVF on all vectors and converts the index. It is
retrained the same way whenever the map has grown `RETRAIN_FACTOR` times since the last
training, so nlist follows sqrt(N). After every training `tune_nprobe` picks the smallest
nprobe (lists scanned per roll) whose leave-one-out recall@1, with sampled exemplars searched
as their own w rolls like real queries, is >= `NPROBE_RECALL`; if that takes more than
`MAX_PROBED_SHARE` of the lists, the data has no structure IVF can use and the map keeps (or
goes back to) the exact index until it has grown `RETRAIN_FACTOR` times.
IVF-PQ is not offered: it cannot reach recall@1 >= 0.99 without the raw vectors for
re-ranking, and a million 640-d float32 descriptors (2.6 GB) fit in memory as IVF-Flat.
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path
from typing import BinaryIO

import faiss
import numpy as np
from ocnn_cli.db.hits import Hit, rescore

IVF_MIN_TRAIN = 10_000
RETRAIN_FACTOR = 4
NPROBE_RECALL = 0.995
MAX_PROBED_SHARE = 1 / 8  # per roll; scanning more lists than that is slower than exact
TUNE_SAMPLE = 200
_CHUNK = 64  # queries per FAISS call in a batch search
_BLAS_ROWS = 16  # from this many query rows on, FAISS should use BLAS (see search_rows)
_HASH_BLOCK = 1 << 24


def new_flat(dim: int) -> faiss.Index:
    """An empty exact index with explicit ids."""
    return faiss.IndexIDMap2(faiss.IndexFlatL2(dim))


def is_ivf(index: faiss.Index) -> bool:
    """Whether `index` is an IVF (approximate) index."""
    return isinstance(index, faiss.IndexIVF)


def describe(index: faiss.Index) -> str:
    """A short factory-style name of the index, e.g. `IDMap2,Flat` or `IVF400,Flat`."""
    return f"IVF{index.nlist},Flat" if is_ivf(index) else "IDMap2,Flat"


def ivf_nlist(n: int) -> int:
    """Number of IVF lists for `n` vectors: ~4 sqrt(n), at least 39 training points a list."""
    return max(1, min(round(4 * math.sqrt(n)), n // 39))


def needs_training(n_after: int, trained_n: int | None) -> bool:
    """Whether an IVF map reaching `n_after` vectors must be (re)trained now."""
    if trained_n is None:
        return n_after >= IVF_MIN_TRAIN
    return n_after >= RETRAIN_FACTOR * trained_n


def index_ids(index: faiss.Index) -> np.ndarray:
    """All ids stored in `index`, sorted."""
    if is_ivf(index):
        lists = index.invlists
        parts = [
            faiss.rev_swig_ptr(lists.get_ids(i), lists.list_size(i)).copy()
            for i in range(index.nlist)
            if lists.list_size(i) > 0
        ]
        ids = np.concatenate(parts) if parts else np.empty(0, dtype=np.int64)
    else:
        ids = faiss.vector_to_array(index.id_map)
    return np.sort(ids.astype(np.int64))


def all_vectors(index: faiss.Index) -> tuple[np.ndarray, np.ndarray]:
    """(ids, vectors) of everything in `index`, ids sorted."""
    ids = index_ids(index)
    if len(ids) == 0:
        return ids, np.empty((0, index.d), dtype=np.float32)
    return ids, index.reconstruct_batch(ids)


def build_ivf(ids: np.ndarray, vectors: np.ndarray) -> faiss.IndexIVFFlat:
    """Train an IVF-Flat index on `vectors` and fill it with them under `ids`."""
    n, dim = vectors.shape
    ivf = faiss.IndexIVFFlat(faiss.IndexFlatL2(dim), dim, ivf_nlist(n))
    ivf.cp.niter = 10
    ivf.cp.max_points_per_centroid = 40  # k-means on a sample of 40 points a list: plenty
    # Unit centroids: plain k-means leaves a few centroids near the origin whose lists grow
    # huge and catch the rolls that match nothing, making every search scan them.
    ivf.cp.spherical = True
    ivf.train(vectors)
    ivf.set_direct_map_type(faiss.DirectMap.Hashtable)
    ivf.add_with_ids(vectors, ids)
    return ivf


def tune_nprobe(
    ivf: faiss.IndexIVFFlat, ids: np.ndarray, vectors: np.ndarray, w: int
) -> int | None:
    """Smallest nprobe with leave-one-out recall@1 >= NPROBE_RECALL on a sample of the map.

    None when that would scan more than MAX_PROBED_SHARE of the lists: such data (say,
    near-random vectors) has no cluster structure to exploit, and exact search is faster.

    A sampled stored vector, searched as its `w` rolls (viewed as a (w, dim / w) descriptor,
    CONVENTIONS.md) like a real query, must find its nearest *other* exemplar under the
    min-over-rolls distance, which an exact brute-force search supplies. Real queries lie
    nearer their exemplar than exemplars lie to each other, so this errs on the safe side.
    """
    n, dim = vectors.shape
    rows = np.random.default_rng(0).choice(n, size=min(TUNE_SAMPLE, n), replace=False)
    sample = vectors[rows].reshape(len(rows), w, dim // w)
    queries = np.stack([np.roll(sample, -k, axis=1) for k in range(w)], axis=1).reshape(-1, dim)
    true_d, true_i = faiss.knn(queries, vectors, 2)
    truth = _nearest_other(true_d, true_i, rows, w)
    tolerance = 1e-4 * np.maximum(truth, 1e-3)
    nprobe = 1
    while nprobe <= MAX_PROBED_SHARE * ivf.nlist:
        d, labels = search_rows(ivf, queries, 2, nprobe)
        if np.mean(_nearest_other(d, labels, ids[rows], w) <= truth + tolerance) >= NPROBE_RECALL:
            return nprobe
        nprobe = max(nprobe + 1, round(nprobe * math.sqrt(2)))
    return None


def _nearest_other(d: np.ndarray, labels: np.ndarray, own: np.ndarray, w: int) -> np.ndarray:
    """Per sample, the smallest distance over its w rolls' results that is not itself."""
    d = np.where((labels == np.repeat(own, w)[:, None]) | (labels < 0), np.inf, d)
    return d.reshape(len(own), -1).min(axis=1)


def write_index(index: faiss.Index, path: Path) -> tuple[str, int]:
    """Write `index` to `path`, fsync it, and return (sha256 hex, size in bytes)."""
    digest = hashlib.sha256()
    with open(path, "wb") as f:

        def sink(chunk: bytes) -> None:
            digest.update(chunk)
            f.write(chunk)

        writer = faiss.PyCallbackIOWriter(sink)
        faiss.write_index(index, writer)
        del writer
        f.flush()
        os.fsync(f.fileno())
        size = f.tell()
    return digest.hexdigest(), size


def _hash_stream(f: BinaryIO) -> str:
    digest = hashlib.sha256()
    while block := f.read(_HASH_BLOCK):
        digest.update(block)
    return digest.hexdigest()


def file_sha256(path: Path) -> str:
    """sha256 hex of a file, read in blocks."""
    with open(path, "rb") as f:
        return _hash_stream(f)


def read_index(path: Path, sha256: str, size: int) -> faiss.Index:
    """Read an index file after checking its size and sha256 (so FAISS never parses garbage).

    The file is opened once, so the bytes FAISS parses are the bytes that were checked even
    if a writer replaces the file meanwhile. Raises ValueError naming the problem; OSError
    passes through.
    """
    with open(path, "rb") as f:
        actual = os.fstat(f.fileno()).st_size
        if actual != size:
            raise ValueError(f"index file is truncated or replaced ({actual} bytes, not {size})")
        if _hash_stream(f) != sha256:
            raise ValueError("index file is corrupt (its sha256 differs from the one in map.db)")
        f.seek(0)
        try:
            return faiss.read_index(faiss.PyCallbackIOReader(f.read, _HASH_BLOCK))
        except RuntimeError as e:
            raise ValueError(f"FAISS cannot read the index file ({str(e).splitlines()[0]})") from e


def search_rows(
    index: faiss.Index, rows: np.ndarray, k: int, nprobe: int | None,
    selector: faiss.IDSelector | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One FAISS search of all roll rows (B * R, dim), k neighbours each, nprobe lists a roll,
    among the ids ``selector`` keeps (all without one).

    FAISS computes flat L2 distances with BLAS only for large query batches (its threshold is
    128000 rows in 1.16) and otherwise streams the whole database once per row: for the 20
    rolls of one query that is 6x slower, in the exact index and in the IVF coarse quantizer
    alike. The threshold is lowered for the duration of the call.
    """
    if is_ivf(index):
        params = faiss.SearchParametersIVF(nprobe=nprobe, sel=selector)
    else:
        params = None if selector is None else faiss.SearchParameters(sel=selector)
    threshold = faiss.cvar.distance_compute_blas_threshold
    faiss.cvar.distance_compute_blas_threshold = _BLAS_ROWS
    try:
        return index.search(rows, k, params=params)
    finally:
        faiss.cvar.distance_compute_blas_threshold = threshold


# Neighbours each roll asks FAISS for at least, re-scored exactly: a float32 near-tie with the
# true nearest exemplar (an untrained model's descriptors lie within its rounding) stays in.
ROLL_CANDIDATES = 8


def excluding(exclude: np.ndarray | None) -> faiss.IDSelector | None:
    """A FAISS selector that keeps every id but those in ``exclude`` (None: keep all)."""
    if exclude is None or not len(exclude):
        return None
    excluded = faiss.IDSelectorBatch(np.ascontiguousarray(exclude, dtype=np.int64))
    selector = faiss.IDSelectorNot(excluded)
    selector.excluded = excluded  # IDSelectorNot holds a pointer: keep its target alive
    return selector


def _distinct(ids: np.ndarray) -> np.ndarray:
    """The sorted distinct values of ``ids`` (`np.unique` without its import of numpy.ma, a
    cold query's 10-20 ms)."""
    ids = np.sort(ids)
    return ids[np.concatenate(([True], ids[1:] != ids[:-1]))] if len(ids) else ids


def rescore_candidates(index: faiss.Index, queries: np.ndarray, labels: np.ndarray,
                       k: int) -> list[list[Hit]]:
    """The top k of each query's candidates, re-scored exactly against its rolls (`rescore`):
    ``queries`` (B, R, dim), ``labels`` (B, C) candidate ids from `index`, -1 for none."""
    known = _distinct(labels[labels >= 0])
    stored = index.reconstruct_batch(known)
    results = []
    for query, row in zip(queries, labels, strict=True):
        candidates = _distinct(row[row >= 0])
        mine = stored if len(candidates) == len(known) else stored[np.searchsorted(known,
                                                                                candidates)]
        results.append(rescore(query, candidates, mine, k))
    return results


def search_rolls(
    index: faiss.Index, queries: np.ndarray, k: int, nprobe: int | None,
    exclude: np.ndarray | None = None,
) -> list[list[Hit]]:
    """Top-k exemplars under min-over-rolls distance for each query of `queries` (B, R, dim),
    the ids in `exclude` left out (as if they were not in the index).

    All R rolls of a query go to FAISS in one batch, each asking for k neighbours. For an
    exact index that is already exact: if e is in the true top-k with best roll r, fewer than
    k exemplars are closer than e to roll r (each would beat e's minimum), so roll r's top-k
    contains e. The union of candidates is then re-scored against every roll from the stored
    vectors (in float64), which gives the distances, the best roll and the per-roll vector. For IVF,
    each roll scans `nprobe` lists. FAISS ranks in float32, whose rounding can swap exemplars
    nearly tied with the true one, so each roll asks for at least `ROLL_CANDIDATES`.
    """
    b, r, dim = queries.shape
    kk = min(max(k, ROLL_CANDIDATES), index.ntotal)
    selector = excluding(exclude)
    results: list[list[Hit]] = []
    for start in range(0, b, _CHUNK):
        chunk = queries[start : start + _CHUNK]
        _, labels = search_rows(index, chunk.reshape(-1, dim), kk, nprobe, selector)
        results += rescore_candidates(index, chunk, labels.reshape(len(chunk), r * kk), k)
    return results
