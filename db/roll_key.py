"""The rotation-invariant key of a roll-branched descriptor: |DFT| of z along the roll axis.

Rolling z (w, d) by k columns multiplies each frequency f of its DFT along the roll axis by
``exp(-2 pi i f k / w)``, so the magnitudes do not change with the camera's heading. Each
of the ``w // 2 + 1`` magnitudes of ``rfft`` is weighted by ``sqrt(m_f / w)`` (``m_f`` = 1
for f = 0 and, w even, f = w / 2; 2 for the others, which stand for their conjugates too), so
that by Parseval ``||key(z)|| = ||z||`` and, by the triangle inequality on each frequency,
``||key(a) - key(b)|| <= min_k ||roll(a, k) - b||``: the key's distance is a lower bound of
the feature distance D (docs/CONVENTIONS.md), and equals it when a is b rolled.
"""

from __future__ import annotations

import math

import numpy as np


def roll_key(z: np.ndarray) -> np.ndarray:
    """The key of descriptors ``z`` (..., w, d): float32 (..., (w // 2 + 1) * d)."""
    z = np.asarray(z, np.float64)
    w = z.shape[-2]
    weights = np.full(w // 2 + 1, 2.0)
    weights[0] = 1.0
    if w % 2 == 0:
        weights[-1] = 1.0
    magnitudes = np.abs(np.fft.rfft(z, axis=-2)) * np.sqrt(weights / w)[:, None]
    return magnitudes.reshape(*z.shape[:-2], -1).astype(np.float32)


# Exemplars a key search shortlists for k exact answers (re-scored at all rolls, db/hits.py),
# chosen on the validation split (home-01 and office-01 mapped every 0.1 m, 298 and 347
# exemplars; 8,000 queries of both conditions; ocnn-clcr; benchmarks/key_shortlist.py): the
# best exemplar equalled the exhaustive search's for 99.875% of queries at 128 and for all
# at 192; at 256, k = 32 (the rows the open-set rule reads), the best, the top 5, in_map and
# the confidence did for all (the whole top 32 for 93.4%). Measured once afterwards on the
# evaluation split (19,000 queries, maps of 353 to 578): 99.989%, 99.932% (top 5), 100%
# (in_map) and 99.921% (confidence).
SHORTLIST_FACTOR = 8
SHORTLIST_MIN = 192
# A share of the map, for large maps: the key drops the phases, so the exemplars that tie
# with the true best under it grow with the map. On synthetic maps drawn from the validation
# split's descriptors (`benchmarks/fleet.py keydepth`, 300 queries), the exhaustive best was
# in the key's top 192 for 92.3% (10k exemplars) and 76.3% (50k) of queries; in its top
# tenth for 99.7% at both sizes; in its top fifth for all of them at both.
SHORTLIST_SHARE = 0.2


def shortlist_depth(k: int, size: int = 0) -> int:
    """How many exemplars to shortlist by key distance for the k best by feature distance, in
    a map of ``size`` exemplars."""
    return max(SHORTLIST_MIN, SHORTLIST_FACTOR * k, math.ceil(SHORTLIST_SHARE * size))
