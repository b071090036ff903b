"""The roll band of a roll-branched descriptor: its lowest harmonics along the roll axis, phases
kept. The first stage of both stores' search (db/band_index.py, db/pg_store.py).

The band is a linear, orthonormal projection of z (w, d): the real and imaginary parts of
``rfft`` along the roll axis for the frequencies 0 .. F, each weighted by ``sqrt(m_f / w)``
(``m_f`` = 1 for f = 0 and, w even, f = w / 2; 2 for the others, which stand for their
conjugates too). By Parseval, ``||band(a) - band(b)|| <= ||a - b||``, with equality when
every frequency is kept: the band's distance to a query's roll k is a lower bound of the
feature distance at that roll. Unlike the rotation-invariant key (db/roll_key.py), which
drops the phases and so bounds only the minimum over rolls, the band of each of a query's
rolls is searched on its own, and an exemplar is shortlisted only if it lies near the query
at one heading. O-CNN's descriptors keep almost all their energy, and their differences
97.8% of theirs, in the six lowest frequencies (the shipped card on the training scenes'
maps), so the band of 1,760 values is a tight bound where the key's is loose.
"""

from __future__ import annotations

import numpy as np

MAX_DIMS = 2000  # pgvector 0.6 indexes vectors of up to 2,000 dimensions (IVFFlat, HNSW)


def _sizes(w: int) -> np.ndarray:
    """Values a frequency 0 .. w // 2 takes in the band: 1 for the real ones, else 2."""
    sizes = np.full(w // 2 + 1, 2)
    sizes[0] = 1
    if w % 2 == 0:
        sizes[-1] = 1
    return sizes


def band_frequencies(w: int, d: int, max_dims: int = MAX_DIMS) -> int:
    """How many frequencies (0 .. F - 1) a band of descriptors (w, d) keeps: as many as fit in
    ``max_dims`` values, at least the mean (f = 0)."""
    fits = np.cumsum(_sizes(w)) * d <= max_dims
    return max(1, int(fits.sum()))


def band_dims(w: int, d: int, max_dims: int = MAX_DIMS) -> int:
    """The length of the band of descriptors (w, d)."""
    return int(_sizes(w)[: band_frequencies(w, d, max_dims)].sum()) * d


def roll_band(z: np.ndarray, frequencies: int) -> np.ndarray:
    """The band of descriptors ``z`` (..., w, d), keeping ``frequencies``: float32 (...,
    band_dims)."""
    z = np.asarray(z, np.float64)
    w = z.shape[-2]
    sizes = _sizes(w)[:frequencies]
    spectrum = np.fft.rfft(z, axis=-2)[..., :frequencies, :]
    spectrum = spectrum * np.sqrt(np.where(sizes == 1, 1.0, 2.0) / w)[:, None]
    parts = [spectrum.real[..., :1, :]]
    for f in range(1, frequencies):
        parts.append(spectrum.real[..., f : f + 1, :])
        if sizes[f] == 2:
            parts.append(spectrum.imag[..., f : f + 1, :])
    band = np.concatenate(parts, axis=-2)
    return band.reshape(*z.shape[:-2], -1).astype(np.float32)


def band_factors(rows: np.ndarray, w: int, frequencies: int) -> tuple[np.ndarray, np.ndarray]:
    """The bands of a query's rows (R, w * d) in factored form: (columns (blocks, d, J),
    mixing (blocks, J, R)), so that block b (d values) of row r's band is
    ``columns[b] @ mixing[b, :, r]``, and a map's inner products with every row's band cost
    J products a stored value instead of R.

    A descriptor's w rolls (row k: z rolled left by k columns, as models/rolls.py's
    `roll_branches` gives the query path) need J = 2: rolling z left by k turns each
    frequency f of its spectrum by the phase 2 pi f k / w, so each (real, imaginary) block
    pair of a roll's band is the descriptor's own pair and its quarter-turn partner
    (-imaginary, real), mixed by that phase's cosine and sine. Any other rows are their own
    bands (J = R, mixing the identity).
    """
    rows = np.asarray(rows, np.float32)
    d = rows.shape[1] // w
    sizes = _sizes(w)[:frequencies]
    turned = (np.arange(w)[:, None] + np.arange(w)[None]) % w  # [k, c]: column (c + k) % w
    if len(rows) != w or w == 1 or not np.array_equal(
            rows, rows[0].reshape(w, d)[turned].reshape(w, -1)):
        bands = roll_band(rows.reshape(len(rows), w, d), frequencies)
        blocks = bands.reshape(len(rows), -1, d).transpose(1, 2, 0)
        mixing = np.broadcast_to(np.eye(len(rows), dtype=np.float32),
                                 (len(blocks), len(rows), len(rows)))
        return np.ascontiguousarray(blocks), mixing
    own = roll_band(rows[:1].reshape(1, w, d), frequencies)[0].reshape(-1, d)
    partner = np.zeros_like(own)
    frequency = np.repeat(np.arange(frequencies), sizes)  # of each block
    for b in np.flatnonzero(np.diff(frequency, prepend=-1) == 0):  # the imaginary blocks
        partner[b - 1], partner[b] = -own[b], own[b - 1]
    phase = 2 * np.pi * frequency[:, None] * np.arange(w)[None] / w  # (blocks, w)
    columns = np.stack([own, partner], axis=2)
    mixing = np.stack([np.cos(phase), np.sin(phase)], axis=1).astype(np.float32)
    return columns, mixing


# The first stage's depths, for both stores (db/band_index.py, db/pg_store.py): each of a
# query's rolls shortlists its PER_ROLL nearest bands, and the SHORTLIST nearest of those by
# band distance are re-scored exactly at all rolls. Chosen on the validation split (README
# "One map for a fleet"; benchmarks/fleet.py depth and scale).
PER_ROLL = 10
SHORTLIST = 50


def shortlist_sizes(k: int, per_roll: int = PER_ROLL, shortlist: int = SHORTLIST
                    ) -> tuple[int, int]:
    """(bands a roll shortlists, candidates re-scored) for the k best."""
    return max(per_roll, k), max(shortlist, 2 * k)


def merge_rolls(distances: np.ndarray, labels: np.ndarray, depth: int) -> np.ndarray:
    """One query's candidates from its rolls' nearest bands (``distances``, ``labels`` of the
    same shape, label -1 for none): the ``depth`` distinct labels nearest at any roll,
    nearest first (ties by label)."""
    distances, labels = distances.ravel(), labels.ravel()
    found = labels >= 0
    distances, labels = distances[found], labels[found]
    order = np.lexsort((labels, distances))
    _, first = np.unique(labels[order], return_index=True)
    return labels[order[np.sort(first)]][:depth]
