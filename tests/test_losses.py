"""Both losses against explicit loops over pairs (independent of the vectorised code)."""

import math

import numpy as np
import pytest
import torch
from ocnn_cli.models.losses import circular_gaussian, continuous_lifted_loss, lifted_structured_loss

W, D = 4, 3


def _batch(seed: int = 0):
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(4, W, D))
    z /= np.linalg.norm(z.reshape(4, -1), axis=1)[:, None, None]
    rooms = np.array([0, 0, 0, 1])
    positions = np.array([[0.0, 0.0], [0.5, 0.0], [2.0, 0.0], [9.0, 9.0]])
    yaws = np.array([0.0, 100.0, 250.0, 30.0])
    return z, rooms, positions, yaws


def _branch(z, i, j, k):
    """||z_k(i) - z_0(j)||: sample i rolled left by k columns."""
    return float(np.linalg.norm(np.roll(z[i], -k, axis=0) - z[j]))


def _tensors(z, rooms, positions, yaws):
    return (
        torch.tensor(z, dtype=torch.float32, requires_grad=True),
        torch.tensor(rooms),
        torch.tensor(positions, dtype=torch.float32),
        torch.tensor(yaws, dtype=torch.float32),
    )


def _lifted_by_hand(z, rooms, alpha, roll):
    n = len(z)

    def dist(i, j):
        return min(_branch(z, i, j, k) for k in range(W)) if roll else _branch(z, i, j, 0)

    total, pairs = 0.0, 0
    for i in range(n):
        for j in range(i + 1, n):
            if rooms[i] != rooms[j]:
                continue
            pairs += 1
            s = sum(math.exp(alpha - dist(i, k)) for k in range(n) if rooms[k] != rooms[i])
            s += sum(math.exp(alpha - dist(j, k)) for k in range(n) if rooms[k] != rooms[j])
            j_ij = (math.log(s) if s > 0 else 0.0) + dist(i, j)
            total += max(0.0, j_ij) ** 2
    return total / (2 * pairs)


def _continuous_by_hand(z, rooms, positions, yaws, alpha, sigma, radius, roll):
    n = len(z)
    branches = range(W) if roll else [0]

    def metres(a, b):
        return float(np.linalg.norm(positions[a] - positions[b]))

    def push_sum(a, other, d_ab):
        s = 0.0
        for k in range(n):
            negative = rooms[k] != rooms[a]
            pseudo = rooms[k] == rooms[a] and k not in (a, other) and metres(a, k) >= d_ab
            if negative or pseudo:
                s += sum(math.exp(alpha - _branch(z, a, k, r)) for r in branches)
        return s

    total, pairs = 0.0, 0
    for i in range(n):
        for j in range(i + 1, n):
            d_ij = metres(i, j)
            if rooms[i] != rooms[j] or (radius is not None and d_ij >= radius):
                continue
            pairs += 1
            if roll:
                centre = ((yaws[j] - yaws[i]) % 360) * W / 360
                g = [
                    math.exp(-(((k - centre + W / 2) % W - W / 2) ** 2) / (2 * sigma**2))
                    for k in range(W)
                ]
                pull = sum(gk / sum(g) * _branch(z, i, j, k) for k, gk in enumerate(g))
            else:
                pull = _branch(z, i, j, 0)
            s = push_sum(i, j, d_ij) + push_sum(j, i, d_ij)
            j_ij = (math.log(s) if s > 0 else 0.0) + pull
            total += max(0.0, j_ij) ** 2
    return total / (2 * pairs)


@pytest.mark.parametrize("roll", [False, True])
@pytest.mark.parametrize("alpha", [1.0, 0.2])
def test_lifted_matches_hand_computation(roll, alpha):
    z, rooms, positions, yaws = _batch()
    zt, rt, _, _ = _tensors(z, rooms, positions, yaws)
    loss = lifted_structured_loss(zt, rt, alpha=alpha, roll=roll)
    assert loss.item() == pytest.approx(_lifted_by_hand(z, rooms, alpha, roll), rel=1e-5)
    loss.backward()
    assert torch.isfinite(zt.grad).all() and zt.grad.abs().sum() > 0


def test_lifted_accepts_flat_descriptors():
    z, rooms, positions, yaws = _batch()
    zt, rt, _, _ = _tensors(z, rooms, positions, yaws)
    flat = lifted_structured_loss(zt.reshape(4, -1), rt)
    assert flat.item() == pytest.approx(lifted_structured_loss(zt, rt).item(), rel=1e-6)
    with pytest.raises(ValueError):
        lifted_structured_loss(zt.reshape(4, -1), rt, roll=True)


@pytest.mark.parametrize("roll", [False, True])
@pytest.mark.parametrize("radius", [None, 1.0])
def test_continuous_matches_hand_computation(roll, radius):
    z, rooms, positions, yaws = _batch()
    zt, rt, pt, yt = _tensors(z, rooms, positions, yaws)
    loss = continuous_lifted_loss(zt, rt, pt, yt, positive_radius=radius, roll=roll)
    expected = _continuous_by_hand(z, rooms, positions, yaws, 1.0, 1.0, radius, roll)
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    loss.backward()
    assert torch.isfinite(zt.grad).all() and zt.grad.abs().sum() > 0


def test_continuous_sigma_and_alpha_are_used():
    z, rooms, positions, yaws = _batch(1)
    zt, rt, pt, yt = _tensors(z, rooms, positions, yaws)
    loss = continuous_lifted_loss(zt, rt, pt, yt, alpha=0.5, sigma_bins=0.7, positive_radius=None)
    expected = _continuous_by_hand(z, rooms, positions, yaws, 0.5, 0.7, None, True)
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_pair_without_any_push_term_keeps_only_its_pull():
    # Two samples of one room: no negatives, no pseudo-negatives -> J_01 = pull.
    z, _, positions, yaws = _batch()
    z, positions, yaws = z[:2], positions[:2], yaws[:2]
    rooms = np.array([0, 0])
    zt, rt, pt, yt = _tensors(z, rooms, positions, yaws)
    loss = continuous_lifted_loss(zt, rt, pt, yt, roll=False)
    assert loss.item() == pytest.approx(_branch(z, 0, 1, 0) ** 2 / 2, rel=1e-5)
    lifted = lifted_structured_loss(zt, rt)
    assert lifted.item() == pytest.approx(_branch(z, 0, 1, 0) ** 2 / 2, rel=1e-5)
    (loss + lifted).backward()
    assert torch.isfinite(zt.grad).all()


def test_no_positive_pairs_gives_zero_with_a_graph():
    z, _, positions, yaws = _batch()
    zt, _, pt, yt = _tensors(z, np.zeros(4), positions, yaws)
    rooms = torch.arange(4)
    for loss in (lifted_structured_loss(zt, rooms), continuous_lifted_loss(zt, rooms, pt, yt)):
        assert loss.item() == 0.0
        loss.backward()


def test_identical_descriptors_give_finite_gradients():
    z, rooms, positions, yaws = _batch()
    z[1] = np.roll(z[0], 2, axis=0)  # the same view turned: one branch distance is 0
    z[2] = z[0]
    zt, rt, pt, yt = _tensors(z, rooms, positions, yaws)
    loss = continuous_lifted_loss(zt, rt, pt, yt, positive_radius=None)
    loss = loss + lifted_structured_loss(zt, rt, roll=True)
    loss.backward()
    assert torch.isfinite(zt.grad).all()


def test_circular_gaussian_is_normalised_and_wraps():
    g = circular_gaussian(torch.tensor([0.0, 19.5, 7.25]), 20, sigma_bins=1.0)
    assert torch.allclose(g.sum(dim=1), torch.ones(3))
    assert g[0].argmax() == 0 and g[0, 1] == pytest.approx(g[0, 19].item())
    assert g[1, 19] == pytest.approx(g[1, 0].item())  # centred between bins 19 and 0
    assert g[2].argmax() == 7
