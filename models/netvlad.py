"""NetVLAD baseline (Arandjelovic et al., CVPR 2016), written from the paper.

The pooling layer: local descriptors x_i (D channels at each of the N = h x w positions of
a feature map), L2-normalised along channels; a soft assignment of every x_i to K clusters
by a 1x1 convolution (no bias, the paper's "vladv1" form, w_k = alpha c_k) and a softmax
over k; then V(k) = sum_i a_k(x_i) (x_i - c_k), intra-normalised (per cluster L2),
flattened and L2-normalised: a unit vector of K x D.

`NetVLADModel` puts it on the shipped O-CNN default's backbone (EfficientNet-Lite0 to stage
4 at stride 8, stem and stages 1-2 frozen) with ZERO padding, as the paper's baseline is an
ordinary CNN: 80 x 160 input -> 10 x 20 x 80 feature map -> 64 x 80 = 5120-D descriptor.
It has no rotation search: a panorama is one descriptor.

Checkpoints are those of models/zoo.py, with a `NetVLADCard` (the shipped one:
models/weights/netvlad).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from ocnn_cli.models.efficientnet import EfficientNetLite0
from ocnn_cli.models.fine import fine_map
from ocnn_cli.models.netvlad_card import NETVLAD_DEFAULT, NetVLADCard, NetVLADConfig
from torch import Tensor, nn

# The paper's triplet ranking loss margin, on squared distances of unit vectors (Sec. 4).
MARGIN = 0.1


class NetVLAD(nn.Module):
    """(B, D, H, W) local features -> (B, K * D) unit VLAD vectors."""

    def __init__(self, clusters: int = 64, dim: int = 80, alpha: float = 100.0) -> None:
        super().__init__()
        self.clusters, self.dim = clusters, dim
        self.assign = nn.Conv2d(dim, clusters, kernel_size=1, bias=False)
        self.centroids = nn.Parameter(torch.rand(clusters, dim))
        with torch.no_grad():  # a usable start before k-means: w_k = alpha * unit c_k
            self.assign.weight.copy_(
                alpha * F.normalize(self.centroids, dim=1)[:, :, None, None]
            )

    def soft_assignment(self, x: Tensor) -> Tensor:
        """(B, D, H, W) -> (B, K, H * W): softmax over clusters of the normalised features."""
        x = F.normalize(x, dim=1)
        return self.assign(x).flatten(2).softmax(dim=1)

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[1] != self.dim:
            raise ValueError(f"NetVLAD expects {self.dim} channels, got {x.shape[1]}")
        x = F.normalize(x, dim=1)
        a = self.assign(x).flatten(2).softmax(dim=1)  # (B, K, N)
        x = x.flatten(2)  # (B, D, N)
        # sum_i a_k(x_i) (x_i - c_k) = sum_i a_k(x_i) x_i - c_k sum_i a_k(x_i)
        vlad = a @ x.transpose(1, 2) - self.centroids[None] * a.sum(dim=2, keepdim=True)
        vlad = F.normalize(vlad, dim=2)  # intra-normalisation
        return F.normalize(vlad.flatten(1), dim=1)

    @torch.no_grad()
    def init_from_clusters(self, centroids: np.ndarray, descriptors: np.ndarray) -> float:
        """Centroids from (spherical) k-means; w_k = alpha * c_k / ||c_k||. Returns alpha.

        alpha = -log(0.01) / mean(best dot - second-best dot) over the training descriptors
        (the pytorch-NetVlad recipe): a descriptor's nearest centroid then gets about 100x
        the weight of its second, and each centroid's own direction is assigned to it.
        """
        centroids = np.asarray(centroids, np.float32)
        descriptors = np.asarray(descriptors, np.float32)
        if centroids.shape != (self.clusters, self.dim) or descriptors.shape[1] != self.dim:
            raise ValueError(
                f"centroids {centroids.shape} / descriptors {descriptors.shape} do not fit "
                f"K={self.clusters}, D={self.dim}"
            )
        unit = centroids / np.linalg.norm(centroids, axis=1, keepdims=True).clip(1e-12)
        descriptors = descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True).clip(
            1e-12
        )
        dots = np.sort(unit @ descriptors.T, axis=0)[::-1]  # (K, M), descending per column
        gap = float(np.mean(dots[0] - dots[1]))
        alpha = float(-np.log(0.01) / max(gap, 1e-6))
        self.centroids.copy_(torch.from_numpy(centroids))
        self.assign.weight.copy_(torch.from_numpy(alpha * unit)[:, :, None, None])
        return alpha


class NetVLADModel(nn.Module):
    """Images (B, 3, H, W) float in [0, 1] -> (B, K * D) unit NetVLAD descriptors."""

    CARD = NetVLADCard

    def __init__(self, config: NetVLADConfig = NETVLAD_DEFAULT, pretrained: bool = True) -> None:
        super().__init__()
        if config.backbone != "efficientnet-lite0":
            raise ValueError(f"unknown backbone {config.backbone!r} (efficientnet-lite0 only)")
        if config.padding not in ("zero", "circular"):
            raise ValueError(f"padding must be 'zero' or 'circular', got {config.padding!r}")
        if config.clusters < 1:
            raise ValueError(f"clusters must be positive, got {config.clusters}")
        self.config = config
        self.backbone = EfficientNetLite0(
            config.padding,
            frozen_stages=config.frozen_stages,
            pretrained=pretrained,
            last_stage=config.last_stage,
            output_stride=config.output_stride,
        )
        height, width = config.input_size
        if height % self.backbone.stride or width % self.backbone.stride:
            raise ValueError(
                f"input {height}x{width} must be a multiple of the stride {self.backbone.stride}"
            )
        mean, std = (
            torch.tensor(v).view(1, 3, 1, 1) for v in (self.backbone.mean, self.backbone.std)
        )
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)
        self.pool = NetVLAD(config.clusters, self.backbone.out_channels)

    @property
    def dim(self) -> int:
        return self.pool.clusters * self.pool.dim

    def features(self, images: Tensor) -> Tensor:
        """The backbone's local features (B, D, h, w), before NetVLAD's normalisation."""
        if tuple(images.shape[-2:]) != tuple(self.config.input_size):
            raise ValueError(
                f"input {tuple(images.shape[-2:])} != model input size {self.config.input_size}"
            )
        return self.backbone((images - self.mean) / self.std)

    def forward(self, images: Tensor) -> Tensor:
        return self.pool(self.features(images))

    def forward_with_fine(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """(VLAD vector, fine map): the descriptor and the trunk's un-pooled map that the
        re-rank compares (models/fine.py), from one pass of the trunk."""
        features = self.features(images)
        return self.pool(features), fine_map(features)


def triplet_loss(q: Tensor, pos: Tensor, negs: Tensor, margin: float = MARGIN) -> Tensor:
    """The paper's weakly supervised triplet ranking loss, averaged over queries.

    q, pos: (B, M); negs: (B, J, M). Per query: sum_j max(0, ||q - p||^2 + m - ||q - n_j||^2)
    (the best positive is chosen before, by the caller's mining).
    """
    d_pos = (q - pos).pow(2).sum(dim=1)  # (B,)
    d_neg = (q[:, None] - negs).pow(2).sum(dim=2)  # (B, J)
    return F.relu(d_pos[:, None] + margin - d_neg).sum(dim=1).mean()
