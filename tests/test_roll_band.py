"""The roll band (db/roll_band.py): an orthonormal projection whose distance bounds the
feature distance at each roll from below, and equals it when every frequency is kept."""

from __future__ import annotations

import numpy as np
import pytest
from ocnn_cli.db.roll_band import band_dims, band_factors, band_frequencies, roll_band
from ocnn_cli.db.roll_key import roll_key


@pytest.mark.parametrize("w, d", [(20, 8), (7, 3), (4, 5), (1, 6)])
def test_every_frequency_kept_gives_the_distance_itself(w, d):
    rng = np.random.default_rng(w * d)
    a, b = rng.normal(size=(2, w, d))
    frequencies = band_frequencies(w, d, max_dims=10**6)
    assert band_dims(w, d, max_dims=10**6) == w * d
    apart = np.linalg.norm(roll_band(a, frequencies) - roll_band(b, frequencies))
    np.testing.assert_allclose(apart, np.linalg.norm(a - b), rtol=1e-5)


def test_a_capped_band_bounds_every_roll_from_below_and_keeps_the_phases():
    rng = np.random.default_rng(0)
    w, d = 20, 160
    assert band_frequencies(w, d) == 6 and band_dims(w, d) == 1760  # 2,000 at most
    frequencies = band_frequencies(w, d)
    a, b = rng.normal(size=(2, w, d))
    for k in range(w):
        turned = np.roll(a, -k, axis=0)
        assert (np.linalg.norm(roll_band(turned, frequencies) - roll_band(b, frequencies))
                <= np.linalg.norm(turned - b) + 1e-9)
    # a turn moves the band (the key would not move): it is not rotation-invariant
    turned = np.roll(a, -3, axis=0)
    assert np.linalg.norm(roll_band(turned, frequencies) - roll_band(a, frequencies)) > 1.0
    assert np.allclose(roll_key(turned), roll_key(a), atol=1e-5)


def test_smooth_descriptors_lose_little_to_the_cap():
    """A descriptor that varies slowly with heading (as O-CNN's do) keeps nearly all its
    energy in the band, so the bound is tight; white noise keeps only its share."""
    w, d = 20, 160
    rng = np.random.default_rng(1)
    angle = 2 * np.pi * np.arange(w)[:, None] / w
    smooth = np.cos(angle + rng.uniform(0, 2 * np.pi, d)) + 0.5 * np.cos(
        2 * angle + rng.uniform(0, 2 * np.pi, d))
    frequencies = band_frequencies(w, d)
    assert np.linalg.norm(roll_band(smooth, frequencies)) == pytest.approx(
        np.linalg.norm(smooth), rel=1e-5)
    noise = rng.normal(size=(w, d))
    kept = np.linalg.norm(roll_band(noise, frequencies)) ** 2 / np.linalg.norm(noise) ** 2
    assert 0.45 < kept < 0.65  # 11 of 20 values a channel


@pytest.mark.parametrize("w, d", [(20, 160), (7, 3), (4, 5)])
def test_factored_bands_are_each_rows_band(w, d):
    """A descriptor's rolls factor into 2 columns a block mixed by each roll's phase; other
    rows (one roll perturbed) into themselves: either way each row's band comes back."""
    rng = np.random.default_rng(w)
    frequencies = band_frequencies(w, d)
    z = rng.normal(size=(w, d)).astype(np.float32)
    rolls = np.stack([np.roll(z, -k, axis=0).ravel() for k in range(w)])
    not_rolls = rolls.copy()
    not_rolls[3, 0] += 1e-3
    for rows, columns in ((rolls, 2), (not_rolls, w)):
        own, mixing = band_factors(rows, w, frequencies)
        assert own.shape[2] == columns
        bands = np.einsum("bdj,bjr->rbd", own, mixing).reshape(w, -1)
        np.testing.assert_allclose(bands, roll_band(rows.reshape(w, w, d), frequencies),
                                   atol=1e-5)
