import numpy as np
import pytest
import torch
from ocnn_cli.models import ocnn
from ocnn_cli.models.rolls import (
    feature_distance,
    relative_rotation_deg,
    roll_branches,
    roll_distances,
    rotation_from_roll_distances,
)


def _unit(rng, n, w=20, d=8):
    z = rng.normal(size=(n, w, d)).astype(np.float32)
    return z / np.linalg.norm(z.reshape(n, -1), axis=1)[:, None, None]


def test_roll_branches_follow_the_convention():
    z = np.arange(20 * 2, dtype=np.float32).reshape(1, 20, 2)
    rows = roll_branches(z)
    for k in (0, 1, 7):
        np.testing.assert_array_equal(rows[0, k], np.roll(z[0], -k, axis=0).flatten())


def test_roll_distances_match_loops():
    rng = np.random.default_rng(0)
    zq, ze = _unit(rng, 3, w=6, d=4), _unit(rng, 2, w=6, d=4)
    r = roll_distances(zq, ze)
    assert isinstance(r, np.ndarray) and r.shape == (3, 2, 6)
    for b in range(3):
        for n in range(2):
            for k in range(6):
                expected = np.linalg.norm(np.roll(zq[b], -k, axis=0) - ze[n])
                assert r[b, n, k] == pytest.approx(expected, abs=1e-6)
    no_roll = feature_distance(zq, ze, roll=False)
    assert np.allclose(no_roll, r[..., 0], atol=1e-6)
    assert np.allclose(feature_distance(zq, ze), r.min(axis=2), atol=1e-6)


def test_rolled_descriptor_gives_54_degrees_and_zero_distance():
    rng = np.random.default_rng(1)
    ze = _unit(rng, 4)
    zq = np.roll(ze, 3, axis=1)  # rolling the query left by 3 matches the exemplar
    assert np.allclose(np.diagonal(feature_distance(zq, ze)), 0.0, atol=1e-6)
    rotation = np.diagonal(relative_rotation_deg(zq, ze))
    assert np.allclose(rotation, 54.0, atol=1e-4)


def test_rotation_is_refined_below_one_bin_and_wraps():
    k = np.arange(20, dtype=np.float64)
    parabola = (k - 3.3) ** 2  # exact parabola: its vertex is recovered
    assert rotation_from_roll_distances(parabola) == pytest.approx(3.3 * 18)
    wrapped = np.minimum((k + 0.25) ** 2, (k - 19.75) ** 2)  # minimum at -0.25 bins
    assert rotation_from_roll_distances(wrapped) == pytest.approx(360 - 0.25 * 18)
    plateau = np.ones(20)
    plateau[4:7] = 0  # flat bottom: the parabola through bins 3-5 puts its vertex at 4.5
    assert rotation_from_roll_distances(plateau) == pytest.approx(4.5 * 18)
    assert rotation_from_roll_distances(np.ones(20)) == 0.0  # no curvature


def test_the_losses_torch_distances_equal_the_query_paths():
    """Training's torch rolls and distances (with gradients) are the query path's numbers."""
    rng = np.random.default_rng(2)
    zq, ze = _unit(rng, 3, w=6, d=4), _unit(rng, 5, w=6, d=4)
    tq, te = torch.from_numpy(zq), torch.from_numpy(ze)
    np.testing.assert_array_equal(ocnn.roll_branches(tq).numpy(), roll_branches(zq))
    np.testing.assert_allclose(ocnn.roll_distances(tq, te).numpy(), roll_distances(zq, ze),
                               atol=1e-6)
    for roll in (True, False):
        np.testing.assert_allclose(ocnn.feature_distance(tq, te, roll=roll).numpy(),
                                   feature_distance(zq, ze, roll=roll), atol=1e-6)
