"""Lifted structured loss (paper Eq. 3) and continuous lifted structured loss (Eq. 1-2).

Plain functions of descriptors and labels. Both share one shape: over positive pairs (i, j),

    J_ij = log(sum_{k in A_i} exp(a_ik) + sum_{l in A_j} exp(a_jl)) + pull_ij
    J = 1 / (2 |P|) * sum_{(i,j) in P} max(0, J_ij)^2

with the "push" sets A and the log-terms a given by each loss. A pair with an empty push set
(no negatives nor pseudo-negatives in the batch) has its log term omitted: J_ij = pull_ij.
A batch without positive pairs gives a loss of 0 (still attached to the graph).
"""

from __future__ import annotations

import torch
from ocnn_cli.models.ocnn import feature_distance, roll_distances
from torch import Tensor


def _lifted(log_terms: Tensor, push: Tensor, pull: Tensor, pairs: Tensor) -> Tensor:
    """The shared form. log_terms (B, B): a_ik; push (P, 2, B) bool: k in A_i, then l in A_j
    for each pair; pull (P,); pairs (P, 2) as (i, j)."""
    terms = torch.cat([log_terms[pairs[:, 0]], log_terms[pairs[:, 1]]], dim=1)  # (P, 2B)
    mask = push.flatten(1)
    has_push = mask.any(dim=1)
    # Empty rows get finite dummies so that neither the value nor the gradient is NaN.
    terms = terms.masked_fill(~mask, float("-inf")).masked_fill(~has_push[:, None], 0.0)
    log_part = torch.where(has_push, torch.logsumexp(terms, dim=1), torch.zeros_like(pull))
    hinge = torch.relu(log_part + pull)
    return (hinge * hinge).sum() / (2 * len(pairs))


def _positive_pairs(same: Tensor) -> Tensor:
    """(P, 2) index pairs i < j where `same` (B, B) holds."""
    return torch.nonzero(torch.triu(same, diagonal=1))


def _no_pairs(z: Tensor) -> Tensor:
    return z.sum() * 0.0


def lifted_structured_loss(
    z: Tensor, room_labels: Tensor, alpha: float = 1.0, roll: bool = False
) -> Tensor:
    """Song et al.'s lifted structured loss with room labels as classes (paper Eq. 3).

    z: (B, w * d) or (B, w, d). D is the plain distance (k = 0) when roll is off, the
    roll-minimised feature distance min_k ||z_k(i) - z_0(j)|| when on (needs (B, w, d)).
    Positives: same-room pairs; negatives of i: other-room samples.
    """
    if z.dim() == 2:
        if roll:
            raise ValueError("roll needs descriptors shaped (B, w, d)")
        z = z[:, None]
    distances = feature_distance(z, z, roll=roll)
    same = room_labels[:, None] == room_labels[None, :]
    pairs = _positive_pairs(same)
    if len(pairs) == 0:
        return _no_pairs(z)
    i, j = pairs[:, 0], pairs[:, 1]
    push = torch.stack([~same[i], ~same[j]], dim=1)
    return _lifted(alpha - distances, push, distances[i, j], pairs)


def circular_gaussian(centre_bins: Tensor, w: int, sigma_bins: float = 1.0) -> Tensor:
    """(P,) fractional bin centres -> (P, w) weights over the w roll bins, each row sums to 1."""
    bins = torch.arange(w, dtype=centre_bins.dtype, device=centre_bins.device)
    offset = torch.remainder(bins[None, :] - centre_bins[:, None] + w / 2, w) - w / 2
    return torch.softmax(-(offset**2) / (2 * sigma_bins**2), dim=1)


def continuous_lifted_loss(
    z: Tensor,
    rooms: Tensor,
    positions: Tensor,
    yaws_deg: Tensor,
    alpha: float = 1.0,
    sigma_bins: float = 1.0,
    positive_radius: float | None = 1.0,
    roll: bool = True,
) -> Tensor:
    """The paper's continuous lifted structured loss (Eq. 1-2).

    z (B, w, d); rooms (B,); positions (B, 2) metres; yaws_deg (B,).
    Positive pairs (i, j): same room and d_ij < positive_radius metres (None: every
    same-room pair). Push set of i for pair (i, j): other-room samples (negatives) and
    same-room k != i, j with d_ik >= d_ij (pseudo-negatives); likewise for j.
    With roll, every negative term sums exp(alpha - D^k) over all w roll branches and the
    pull is sum_k g(r_ij, k) D^k_ij, g a circular Gaussian (sigma_bins) around the true
    rotation r_ij = (yaw_j - yaw_i) * w / 360 bins; without roll, branch 0 only: D^0.
    """
    batch, w = z.shape[:2]
    # (B, B, branches): [i, k, r] = ||z_r(i) - z_0(k)||, r over all w rolls or just 0.
    branches = roll_distances(z, z) if roll else feature_distance(z, z, roll=False)[..., None]
    metres = torch.cdist(positions.double(), positions.double())
    same = rooms[:, None] == rooms[None, :]
    positive = same if positive_radius is None else same & (metres < positive_radius)
    pairs = _positive_pairs(positive)
    if len(pairs) == 0:
        return _no_pairs(z)
    i, j = pairs[:, 0], pairs[:, 1]
    if roll:
        rotation = torch.remainder(yaws_deg[j] - yaws_deg[i], 360.0) * (w / 360.0)
        weights = circular_gaussian(rotation.to(z.dtype), w, sigma_bins)
        pull = (weights * branches[i, j]).sum(dim=1)
    else:
        pull = branches[i, j, 0]
    # Pair-specific push sets: (P, B) for anchor i and for anchor j.
    d_pair = metres[i, j][:, None]
    not_pair = torch.ones(len(pairs), batch, dtype=torch.bool, device=z.device)
    not_pair[torch.arange(len(pairs)), i] = False
    not_pair[torch.arange(len(pairs)), j] = False
    push = torch.stack(
        [
            ~same[i] | (not_pair & (metres[i] >= d_pair)),
            ~same[j] | (not_pair & (metres[j] >= d_pair)),
        ],
        dim=1,
    )
    log_terms = torch.logsumexp(alpha - branches, dim=2)  # (B, B): log sum_r exp(alpha - D^r)
    return _lifted(log_terms, push, pull, pairs)
