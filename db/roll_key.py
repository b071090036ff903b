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
