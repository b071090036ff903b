"""O-CNN (paper Sec. III-B): backbone -> w x d column descriptor; roll branching; distances.

Descriptor and roll conventions are those of docs/CONVENTIONS.md: z has shape (w, d) and unit
Frobenius norm; z_k is z rolled left by k columns; D(q, e) = min_k ||z_k(q) - z_0(e)||_2 and
the best k * 360 / w is the relative rotation yaw_e - yaw_q. The distances here are torch's,
for the losses' gradients; the query path's (numpy, and the rotation) are models/rolls.py.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from ocnn_cli.models.efficientnet import EfficientNetLite0
from ocnn_cli.models.fine import fine_map
from ocnn_cli.models.inception import GoogLeNet
from ocnn_cli.models.ocnn_card import VARIANTS, ModelConfig, OCNNCard, check_shape
from torch import Tensor, nn


def _depth(config: ModelConfig) -> dict[str, int]:
    """The truncation and stride a config sets (the backbone's defaults where None)."""
    names = ("last_stage", "output_stride")
    return {k: getattr(config, k) for k in names if getattr(config, k) is not None}


def _efficientnet(config: ModelConfig, padding: str, pretrained: bool) -> EfficientNetLite0:
    if config.width != 1.0:
        raise ValueError("efficientnet-lite0 has fixed channel counts (width must be 1.0)")
    return EfficientNetLite0(
        padding, frozen_stages=config.frozen_stages, pretrained=pretrained, **_depth(config)
    )


def _googlenet(config: ModelConfig, padding: str, pretrained: bool) -> GoogLeNet:
    # No trained GoogLeNet weights exist on the registries: always from scratch, so nothing
    # to freeze and `pretrained` has no effect.
    if config.frozen_stages:
        raise ValueError("googlenet trains from scratch: frozen_stages must be 0")
    return GoogLeNet(padding, config.width, **_depth(config))


# Backbones by name: (config, padding kind, pretrained) -> module with .stride,
# .out_channels, .mean and .std, mapping (B, 3, H, W) to (B, C, H / stride, W / stride).
BACKBONES: dict[str, Callable[[ModelConfig, str, bool], nn.Module]] = {
    "efficientnet-lite0": _efficientnet,
    "googlenet": _googlenet,
}


# The Lite0 trunk's base configuration, which every Lite0 recipe starts from and changes (it
# is not the default model: the default recipe, `ocnn-clcr` in models/recipes.py, sets d 160
# in 5 height bands): through its 80-channel stage 4, run at stride 1 (total stride 8), on
# 80 x 160 input -> 10 x 20 feature map -> 20 x 64 descriptor in one band; the stem and
# stages 1-2 stay at their ImageNet weights. Chosen with benchmarks/model.py (2-core CPU):
# one image ~9 ms, a batch-32 training step ~0.36 s on 2 idle cores (0.7-0.9 s on 1 thread).
LITE0_BASE = ModelConfig(
    variant="clcr", input_size=(80, 160), d=64, last_stage=4, output_stride=8, frozen_stages=2
)
# GoogLeNet's base configuration, the paper's backbone on the same budget: at half width
# through inception 4e, stride 8 (pool 3 at stride 1), 80 x 160 -> 10 x 20; from scratch (1.2 s
# a step, 1 thread).
GOOGLENET_BASE = ModelConfig(
    variant="lcr", backbone="googlenet", width=0.5, last_stage=4, output_stride=8
)
# The paper's setting: full GoogLeNet, 384 x 640 input, stride 32 -> 12 x 20 map.
PAPER = ModelConfig(variant="clcr", backbone="googlenet", input_size=(384, 640), d=128)
CONFIGS: dict[str, ModelConfig] = {
    "lite0-base": LITE0_BASE,
    "googlenet-base": GOOGLENET_BASE,
    "paper": PAPER,
}


class OCNN(nn.Module):
    """Images (B, 3, H, W) float in [0, 1] -> descriptors z (B, w, d), ||z_b||_F = 1.

    Backbone -> mean over height -> average over w groups of columns -> 1x1 projection to d.
    With circular padding, rolling the input left by W / w columns rolls z left by one.
    """

    CARD = OCNNCard

    def __init__(self, config: ModelConfig, pretrained: bool = True) -> None:
        super().__init__()
        if config.variant not in VARIANTS:
            raise ValueError(f"unknown variant {config.variant!r}; choose from {list(VARIANTS)}")
        if config.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {config.backbone!r}; choose from {list(BACKBONES)}")
        self.config = config
        self.switches = VARIANTS[config.variant]
        self.backbone = BACKBONES[config.backbone](config, self.switches.padding, pretrained)
        check_shape(config, self.backbone.stride)
        mean, std = (
            torch.tensor(v).view(1, 3, 1, 1) for v in (self.backbone.mean, self.backbone.std)
        )
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)
        self.project = nn.Linear(self.backbone.out_channels, config.d // config.rows)

    @property
    def w(self) -> int:
        return self.config.w

    def forward(self, images: Tensor) -> Tensor:
        return self.descriptor(self.features(images))

    def forward_with_fine(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """(z, fine map): the descriptor and the un-pooled map the re-rank compares
        (models/fine.py), from one pass of the backbone."""
        features = self.features(images)
        return self.descriptor(features), fine_map(features)

    def features(self, images: Tensor) -> Tensor:
        """The backbone's feature map (B, C, h, W') of images (B, 3, H, W)."""
        if tuple(images.shape[-2:]) != tuple(self.config.input_size):
            raise ValueError(
                f"input {tuple(images.shape[-2:])} != model input size {self.config.input_size}"
            )
        return self.backbone((images - self.mean) / self.std)

    def descriptor(self, features: Tensor) -> Tensor:
        """Feature map (B, C, h, W') -> z (B, w, d): bands, column groups, projection."""
        batch, channels, height, width = features.shape
        rows = self.config.rows
        bands = features.unflatten(2, (rows, height // rows)).mean(dim=3)  # (B, C, rows, W')
        cells = F.avg_pool1d(bands.flatten(1, 2), width // self.w)  # (B, C * rows, w)
        z = self.project(cells.view(batch, channels, rows * self.w).transpose(1, 2))
        z = z.view(batch, rows, self.w, -1).transpose(1, 2).flatten(2)  # (B, w, d)
        return F.normalize(z.flatten(1), dim=1).view_as(z)


def build_model(
    variant: str,
    backbone: str = "efficientnet-lite0",
    input_size: tuple[int, int] = LITE0_BASE.input_size,
    w: int = 20,
    d: int = LITE0_BASE.d,
    width: float = 1.0,
    last_stage: int | None = None,
    output_stride: int | None = None,
    frozen_stages: int = 0,
    pretrained: bool = True,
) -> OCNN:
    """An O-CNN for a variant name; `last_stage` / `output_stride` None = the full backbone."""
    config = ModelConfig(
        variant=variant,
        backbone=backbone,
        input_size=(int(input_size[0]), int(input_size[1])),
        w=w,
        d=d,
        width=width,
        last_stage=last_stage,
        output_stride=output_stride,
        frozen_stages=frozen_stages,
    )
    return OCNN(config, pretrained=pretrained)


def roll_branches(z: Tensor) -> Tensor:
    """(B, w, d) -> (B, w, w * d): row k is z rolled left by k columns, flattened.

    The paper's roll-branching output; a query is searched in the map as these w rows.
    """
    w = z.shape[1]
    index = (torch.arange(w)[:, None] + torch.arange(w)[None, :]) % w  # [k, c] = (c + k) % w
    return z[:, index].flatten(2)


def _euclidean(a: Tensor, b: Tensor) -> Tensor:
    """(B, M), (N, M) -> (B, N) L2 distances; float64 Gram, so exact matches give ~1e-8."""
    a64, b64 = a.double(), b.double()
    squared = (a64 * a64).sum(1)[:, None] + (b64 * b64).sum(1)[None, :] - 2 * a64 @ b64.T
    # The clamp keeps sqrt's gradient finite where a distance is (numerically) zero.
    return squared.clamp_min(1e-18).sqrt().to(a.dtype)


def roll_distances(zq: Tensor, ze: Tensor) -> Tensor:
    """(B, w, d), (N, w, d) -> (B, N, w): entry k = ||roll_left(zq, k) - ze||_2."""
    batch, w = zq.shape[:2]
    rolled = roll_branches(zq).flatten(0, 1)  # (B * w, w * d)
    return _euclidean(rolled, ze.flatten(1)).view(batch, w, -1).transpose(1, 2)


def feature_distance(zq: Tensor, ze: Tensor, roll: bool = True) -> Tensor:
    """(B, w, d), (N, w, d) -> (B, N): min over rolls k, or k = 0 only when roll is off."""
    if roll:
        return roll_distances(zq, ze).min(dim=2).values
    return _euclidean(zq.flatten(1), ze.flatten(1))
