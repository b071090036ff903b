"""DisLoc baseline (paper Sec. V-B): SIFT bag of words with Hamming embedding, burstiness,
descriptor distinctiveness and geometric-burstiness re-ranking over the map's positions.

Arandjelovic & Zisserman, "DisLocation: Scalable descriptor distinctiveness for location
recognition" (ACCV 2014), improved with Sattler et al.'s place-level geometric burstiness
(CVPR 2016) as the O-CNN paper does. One database document is one map exemplar: the union
of the SIFT features of its four NFoV views, so a query view matches an exemplar whatever
the two headings are. A query's four views each retrieve one exemplar; the mode is the answer,
a tie going to the tied exemplar with the highest first-stage score summed over the views.

Scoring, per query view (feature q in word w, database feature j of exemplar e, Hamming
distance h between their 64-bit signatures, h <= `hamming_threshold`):

    m(q, j) = idf(w)^2 * exp(-h^2 / sigma^2) * max(0, 1 - h / delta_j)^2

- idf(w) = log(exemplars / exemplars holding w), learnt on the map.
- delta_j (DisLoc distinctiveness): the Hamming distance from j to its K-th nearest database
  descriptor of the same word that lies farther than `exclude_radius_m` from j's exemplar
  (nearer ones show the same scene point, not a confuser). A descriptor that looks like many
  others elsewhere has a small delta_j, so only very close matches count; one with K exact
  twins elsewhere (delta 0) never counts. It is computed once, offline, per database descriptor
  (one byte each), as in DisLoc; fewer than K confusers means delta = 64 (all bits).
- Burstiness (Jegou et al.): m is divided by the square root of the number of matches of q
  in e and by the square root of the number of query features matching j.
- Exemplar score: the sum of m over its matches, over sqrt(sum of idf^2 of its features)
  and the same for the query, so that scores of different views are comparable.
- Geometric burstiness (Sattler et al., inter-place): exemplars are grouped into places by
  position (greedy clusters of radius `place_radius_m`); the `shortlist` best exemplars are
  re-scored with each query feature's matches divided by the number of shortlisted places it
  matches, so a feature that fits several places speaks for none in particular. There is no
  RANSAC here: tentative Hamming matches play the role of Sattler's inliers.

The method has no notion of distance or rotation.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import faiss
import numpy as np

BITS = 64
SIFT_DIM = 128
MAX_FEATURES = 500  # per view: a rendered 128 px view gives ~50-100, real photos far more
HNSW_LINKS, HNSW_SEARCH = 16, 32  # ~4x faster than exhaustive; same words on 1343 tried
BLOCK = 1 << 22  # pairwise distances per block in the distinctiveness search


@dataclass(frozen=True)
class DislocSettings:
    """Retrieval settings. The HE threshold 24/64 and sigma 16 are those of Jegou et al. and
    DisLoc. Distinctiveness counts confusers only from exemplars over 4 m away: indoors a
    room's wall is seen from everywhere in it, and nearer "confusers" are mostly the same
    scene point seen by the true place's neighbours (K = 5 within 2 m did slightly worse on
    training scenes, within their noise). Places of 1 m radius group 3-5 exemplars of a
    0.5 m-spaced path; the shortlist of 20 spans several places. `burstiness` off is for
    ablation."""

    hamming_threshold: int = 24
    sigma: float = 16.0
    k_nearest: int = 10
    exclude_radius_m: float = 4.0
    place_radius_m: float = 1.0
    shortlist: int = 20
    burstiness: bool = True


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, then square root."""
    d = np.asarray(descriptors, np.float32)
    d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


@functools.cache
def _sift(max_features: int) -> cv2.SIFT:
    return cv2.SIFT_create(nfeatures=max_features)


def sift_descriptors(image: np.ndarray, max_features: int = MAX_FEATURES) -> np.ndarray:
    """RootSIFT descriptors (N, 128) float32 of an RGB (or grey) uint8 image (OpenCV's
    default detector settings: a lower contrast threshold, tried on training scenes, tripled
    the features and the time without better recall)."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    _, desc = _sift(max_features).detectAndCompute(grey, None)
    if desc is None:
        return np.zeros((0, SIFT_DIM), np.float32)
    return root_sift(desc)


def popcount(x: np.ndarray) -> np.ndarray:
    """Set bits of each uint64: the Hamming distance of a ^ b."""
    return np.bitwise_count(x)


def pack_bits(bits: np.ndarray) -> np.ndarray:
    """(N, 64) booleans to (N,) uint64, bit i of the word = column i."""
    packed = np.packbits(np.asarray(bits, bool), axis=1, bitorder="little")
    return np.ascontiguousarray(packed).view("<u8").reshape(-1)


@dataclass(frozen=True)
class Words:
    """Features as the inverted file reads them: each one's visual word and 64-bit Hamming
    signature. Quantizing a view once lets it be asked of many maps (precision-recall)."""

    words: np.ndarray  # (N,) int64
    signatures: np.ndarray  # (N,) uint64

    def __len__(self) -> int:
        return len(self.words)

    @classmethod
    def join(cls, parts: Sequence[Words]) -> Words:
        """One exemplar's views together."""
        return cls(np.concatenate([np.zeros(0, np.int64), *(p.words for p in parts)]),
                   np.concatenate([np.zeros(0, np.uint64), *(p.signatures for p in parts)]))


@dataclass(frozen=True)
class Vocabulary:
    """Visual words and the Hamming embedding: a fixed random orthogonal projection of the
    descriptor to 64 dimensions and, per word, the median of each projected dimension over
    the training descriptors of that word (so each bit splits the word's cell in two)."""

    centroids: np.ndarray  # (V, 128) float32
    projection: np.ndarray  # (64, 128) float32, orthonormal rows
    medians: np.ndarray  # (V, 64) float32
    info: str = "{}"  # JSON: how it was learnt

    @property
    def size(self) -> int:
        return len(self.centroids)

    @functools.cached_property
    def _index(self) -> faiss.IndexHNSWFlat:
        index = faiss.IndexHNSWFlat(self.centroids.shape[1], HNSW_LINKS)
        index.hnsw.efSearch = HNSW_SEARCH
        index.add(np.ascontiguousarray(self.centroids, np.float32))
        return index

    def assign(self, descriptors: np.ndarray) -> np.ndarray:
        """Nearest visual word of each descriptor, (N,) int64, found approximately (an HNSW
        graph over the words, the role of DisLoc's approximate k-means assignment)."""
        if len(descriptors) == 0:
            return np.zeros(0, np.int64)
        _, words = self._index.search(np.ascontiguousarray(descriptors, np.float32), 1)
        return words[:, 0]

    def embed(self, descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
        """64-bit Hamming signatures (N,) uint64 of descriptors in their words."""
        projected = np.asarray(descriptors, np.float32) @ self.projection.T
        return pack_bits(projected > self.medians[words])

    def quantize(self, features: np.ndarray | Words) -> Words:
        """Words and signatures of RootSIFT descriptors (N, 128); `Words` pass through."""
        if isinstance(features, Words):
            return features
        words = self.assign(features)
        return Words(words, self.embed(features, words))

    def save(self, path: str | Path) -> None:
        """Compressed .npz (float16 centroids and medians: half the size, same words)."""
        np.savez_compressed(path, centroids=self.centroids.astype(np.float16),
                            projection=self.projection.astype(np.float32),
                            medians=self.medians.astype(np.float16), info=np.array(self.info))

    @classmethod
    def load(cls, path: str | Path) -> Vocabulary:
        """Read a vocabulary written by `save`; never unpickles."""
        with np.load(path, allow_pickle=False) as data:
            return cls(centroids=data["centroids"].astype(np.float32),
                       projection=data["projection"].astype(np.float32),
                       medians=data["medians"].astype(np.float32), info=str(data["info"]))


def random_projection(seed: int, bits: int = BITS, dim: int = SIFT_DIM) -> np.ndarray:
    """bits x dim matrix with orthonormal rows: the Q of a Gaussian matrix's QR."""
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((dim, dim)))
    q = q * np.sign(np.diag(r))  # a unique Q: uniformly random rotation
    return q[:, :bits].T.astype(np.float32)


def learn_vocabulary(descriptors: np.ndarray, words: int = 4096, iterations: int = 12,
                     seed: int = 0, sample: int = 100_000, info: dict | None = None) -> Vocabulary:
    """FAISS k-means words on a random `sample` of the descriptors (enough for a few
    thousand words, and fast), then per-word medians of all projected descriptors.

    A word left with no descriptor uses the medians over all of them.
    """
    x = np.ascontiguousarray(descriptors, np.float32)
    if len(x) < words:
        raise ValueError(f"{len(x)} descriptors cannot make {words} words")
    rng = np.random.default_rng(seed)
    subset = x[np.sort(rng.permutation(len(x))[:sample])]
    kmeans = faiss.Kmeans(x.shape[1], words, niter=iterations, seed=seed,
                          max_points_per_centroid=len(subset) // words + 1)
    kmeans.train(subset)
    projection = random_projection(seed)
    centroids = kmeans.centroids.astype(np.float32)
    assigned = Vocabulary(centroids, projection, np.zeros((words, BITS), np.float32)).assign(x)
    projected = x @ projection.T
    medians = np.repeat(np.median(projected, axis=0)[None], words, axis=0)
    order = np.argsort(assigned, kind="stable")
    starts = np.searchsorted(assigned[order], np.arange(words + 1))
    for w in np.flatnonzero(np.diff(starts)):
        medians[w] = np.median(projected[order[starts[w]:starts[w + 1]]], axis=0)
    return Vocabulary(centroids, projection, medians.astype(np.float32), json.dumps(info or {}))


def cluster_places(positions: np.ndarray, radius: float) -> np.ndarray:
    """Place id per exemplar: greedy clusters in map order, each exemplar not yet taken
    starts a place and takes every free exemplar within `radius` of it. Unlike connected
    components, this cannot chain a whole 0.5 m-spaced path into one place."""
    xy = np.asarray(positions, np.float64).reshape(-1, 2)
    place = np.full(len(xy), -1, np.int64)
    count = 0
    for i in range(len(xy)):
        if place[i] >= 0:
            continue
        near = (np.linalg.norm(xy - xy[i], axis=1) <= radius) & (place < 0)
        place[near] = count
        count += 1
    return place


def mode_vote(answers: Sequence[int], scores: np.ndarray) -> int:
    """The exemplar most views voted for (answers < 0 abstain). A tie, common with four
    views, goes to the tied exemplar with the highest score summed over all views
    (`scores`: (views, E)), then to the lowest index; -1 if no view voted."""
    voted = np.asarray([a for a in answers if a >= 0], np.int64)
    if not len(voted):
        return -1
    candidates, counts = np.unique(voted, return_counts=True)
    tied = candidates[counts == counts.max()]
    total = np.asarray(scores, np.float64).sum(axis=0)[tied]
    return int(tied[np.lexsort((tied, -total))[0]])


@dataclass
class _Matches:
    """The matches of one query view that weigh: query feature, exemplar, weight (all (M,))."""

    query: np.ndarray
    exemplar: np.ndarray
    weight: np.ndarray
    query_norm: float


def _segments(starts: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every index of the ranges [start, start + length): (which range, index), in order."""
    owner = np.repeat(np.arange(len(starts)), lengths)
    shift = np.repeat(np.asarray(starts, np.int64) - (np.cumsum(lengths) - lengths), lengths)
    return owner, np.arange(len(owner)) + shift


class DislocIndex:
    """Inverted file over map exemplars: per word, contiguous arrays of exemplar ids, 64-bit
    signatures and DisLoc distinctiveness radii (uint8), found through word offsets."""

    def __init__(self, vocabulary: Vocabulary, exemplar_features: Sequence[np.ndarray | Words],
                 positions: np.ndarray, settings: DislocSettings = DislocSettings()) -> None:
        """exemplar_features[e]: exemplar e's views together, RootSIFT (N_e, 128) or already
        quantized; positions: (E, 2) map positions in metres (the geo-tags)."""
        self.vocabulary = vocabulary
        self.settings = settings
        self.positions = np.asarray(positions, np.float64).reshape(-1, 2)
        if len(self.positions) != len(exemplar_features) or not len(self.positions):
            raise ValueError("a map needs exemplars, each with one position")
        self.count = len(exemplar_features)
        self.places = cluster_places(self.positions, settings.place_radius_m)
        quantized = [vocabulary.quantize(f) for f in exemplar_features]
        exemplar = np.repeat(np.arange(self.count), [len(q) for q in quantized])
        joined = Words.join(quantized)
        word, sig = joined.words, joined.signatures
        order = np.lexsort((exemplar, word))
        self.exemplar, self.signature = exemplar[order], sig[order]
        self.word = word[order]
        self.offsets = np.searchsorted(self.word, np.arange(vocabulary.size + 1))
        run = np.flatnonzero(np.diff(self.word * self.count + self.exemplar, prepend=-1,
                                     append=-1))  # (word, exemplar) runs of the sorted file
        lengths = np.diff(run)
        self.run_start = np.repeat(run[:-1], lengths)
        self.run_stop = np.repeat(run[1:], lengths)
        held = np.unique(word * max(self.count, 1) + exemplar) // max(self.count, 1)
        holders = np.bincount(held, minlength=vocabulary.size)
        self.idf2 = np.where(holders > 0, np.log(self.count / np.maximum(holders, 1)), 0.0) ** 2
        self.norms = np.sqrt(np.bincount(exemplar, self.idf2[word], minlength=self.count))
        self.norms[self.norms == 0] = 1.0
        self.delta = self._distinctiveness()

    def _distinctiveness(self) -> np.ndarray:
        """Per database descriptor: Hamming distance to its K-th nearest descriptor of the
        same word from an exemplar farther than exclude_radius_m (BITS if fewer than K)."""
        k, radius = self.settings.k_nearest, self.settings.exclude_radius_m
        delta = np.full(len(self.exemplar), BITS, np.uint8)
        sizes = np.diff(self.offsets)
        for w in np.flatnonzero(sizes > k):
            lo, hi = self.offsets[w], self.offsets[w + 1]
            sig, xy = self.signature[lo:hi], self.positions[self.exemplar[lo:hi]]
            step = max(1, BLOCK // (hi - lo))
            for start in range(0, hi - lo, step):
                rows = slice(start, min(start + step, hi - lo))
                dist = popcount(sig[rows, None] ^ sig[None, :])
                gap2 = ((xy[rows, None, 0] - xy[None, :, 0]) ** 2
                        + (xy[rows, None, 1] - xy[None, :, 1]) ** 2)
                dist[gap2 <= radius**2] = BITS
                delta[lo + rows.start:lo + rows.stop] = np.partition(dist, k - 1, axis=1)[:, k - 1]
        return delta

    def _match(self, features: np.ndarray | Words) -> _Matches:
        """The matches of one view that weigh (m > 0), with their burstiness-normalised
        weights. Every candidate (same word) is compared once, but only the few with
        h < delta_j carry weight; their burstiness counts (matches of q in e, query features
        matching j, both within the Hamming threshold) are then counted over just their own
        (word, exemplar) run and word, not by sorting the millions of tentative matches."""
        s = self.settings
        view = self.vocabulary.quantize(features)
        words, sigs = view.words, view.signatures
        order = np.argsort(words, kind="stable")  # the view's features grouped by word
        query, entry, h = self._weighing(words, sigs, order)
        delta = self.delta[entry].astype(np.float64)
        weight = (self.idf2[words[query]] * np.exp(-(h**2) / s.sigma**2)
                  * (1.0 - h / delta) ** 2)
        if s.burstiness and len(query):
            weight = weight / np.sqrt(self._in_run(sigs[query], entry)
                                      * self._in_query(words[order], sigs[order], entry))
        query_norm = float(np.sqrt(self.idf2[words].sum())) or 1.0
        return _Matches(query, self.exemplar[entry], weight, query_norm)

    def _weighing(self, words: np.ndarray, sigs: np.ndarray, order: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(query feature, entry, Hamming distance) of every candidate with h within the
        threshold and under delta_j, query-major and in file order, as float distances.
        One block comparison per word the view holds (the file's word runs are contiguous);
        ``order`` sorts the view's features by word."""
        thr = self.settings.hamming_threshold
        held, first = np.unique(words[order], return_index=True)
        found = []
        for w, lo_q, hi_q in zip(held, first, [*first[1:], len(order)]):
            lo, hi = self.offsets[w], self.offsets[w + 1]
            if hi == lo:
                continue
            q = order[lo_q:hi_q]
            h = popcount(sigs[q, None] ^ self.signature[None, lo:hi])
            i, j = np.nonzero((h <= thr) & (h < self.delta[None, lo:hi]))
            found.append((q[i], lo + j, h[i, j]))
        if not found:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        query, entry, h = (np.concatenate(x) for x in zip(*found))
        back = np.lexsort((entry, query))
        return query[back], entry[back], h[back].astype(np.float64)

    def _in_run(self, sigs: np.ndarray, entry: np.ndarray) -> np.ndarray:
        """Per match (query signature, database entry j): how many features of j's exemplar
        in j's word lie within the threshold of the query feature (its matches in e)."""
        owner, run = _segments(self.run_start[entry], self.run_stop[entry] - self.run_start[entry])
        close = popcount(sigs[owner] ^ self.signature[run]) <= self.settings.hamming_threshold
        return np.bincount(owner[close], minlength=len(entry)).astype(np.float64)

    def _in_query(self, words: np.ndarray, sigs: np.ndarray, entry: np.ndarray) -> np.ndarray:
        """Per match: how many of the view's features (``words``, sorted, and their
        signatures) lie within the threshold of database entry j (query features matching j)."""
        lo = np.searchsorted(words, self.word[entry], side="left")
        hi = np.searchsorted(words, self.word[entry], side="right")
        owner, at = _segments(lo, hi - lo)
        close = (popcount(sigs[at] ^ self.signature[entry[owner]])
                 <= self.settings.hamming_threshold)
        return np.bincount(owner[close], minlength=len(entry)).astype(np.float64)

    def _scores(self, matches: _Matches, weight: np.ndarray | None = None) -> np.ndarray:
        w = matches.weight if weight is None else weight
        total = np.bincount(matches.exemplar, w, minlength=self.count)
        return total / (self.norms * matches.query_norm)

    def retrieve(self, features: np.ndarray | Words) -> tuple[int, np.ndarray]:
        """One view (RootSIFT descriptors or their `Words`): the best exemplar after
        place-level re-ranking (-1 if nothing matched; ties go to the higher first-stage
        score, then the lower index) and the first-stage scores of all exemplars, (E,)."""
        matches = self._match(features)
        base = self._scores(matches)
        if not (base > 0).any():
            return -1, base
        ranked = np.lexsort((np.arange(self.count), -base))
        shortlist = ranked[: self.settings.shortlist]
        shortlist = shortlist[base[shortlist] > 0]
        listed = np.zeros(self.count, bool)
        listed[shortlist] = True
        inside = listed[matches.exemplar] & (matches.weight > 0)
        place = self.places[matches.exemplar[inside]]
        query = matches.query[inside]
        n_places = int(self.places.max()) + 1
        places_per_query = np.bincount(np.unique(query * n_places + place) // n_places)
        weight = np.zeros_like(matches.weight)
        weight[inside] = matches.weight[inside] / places_per_query[query]
        rescored = self._scores(matches, weight)[shortlist]
        return int(shortlist[np.lexsort((shortlist, -base[shortlist], -rescored))[0]]), base

    def locate(self, views: Sequence[np.ndarray | Words]) -> int:
        """Exemplar index for a query given its views' descriptors: each view retrieves,
        the mode wins, ties by first-stage scores summed over the views (see `mode_vote`);
        with no match in any view, exemplar 0."""
        return self.locate_scored(views)[0]

    def locate_scored(self, views: Sequence[np.ndarray | Words]) -> tuple[int, float]:
        """`locate`, and how sure it is: the chosen exemplar's first-stage scores summed
        over the views (0 when nothing matched), the score "not in the map" thresholds."""
        results = [self.retrieve(d) for d in views]
        scores = np.array([s for _, s in results]).reshape(len(views), self.count)
        answer = max(mode_vote([a for a, _ in results], scores), 0)
        return answer, float(scores[:, answer].sum())
