"""O-CNN (paper Sec. III-B): backbone -> w x d column descriptor; roll branching; distances.

Descriptor and roll conventions are those of docs/CONVENTIONS.md: z has shape (w, d) and unit
Frobenius norm; z_k is z rolled left by k columns; D(q, e) = min_k ||z_k(q) - z_0(e)||_2 and
the best k * 360 / w is the relative rotation yaw_e - yaw_q. The distance functions take
tensors or numpy arrays and answer in kind.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch
import torch.nn.functional as F
from ocnn_cli.models.efficientnet import EfficientNetLite0
from ocnn_cli.models.inception import GoogLeNet
from ocnn_cli.models.openset import check_rule
from ocnn_cli.models.zoo import Card, register
from torch import Tensor, nn


@dataclass(frozen=True)
class Switches:
    """What a variant name sets: the loss, the padding kind, and roll branching."""

    loss: str  # "lifted" | "continuous"
    padding: str  # "zero" | "circular"
    roll: bool  # False: only k = 0 (no rotation search)


VARIANTS: dict[str, Switches] = {
    "l": Switches("lifted", "zero", False),
    "lc": Switches("lifted", "circular", False),
    "lcr": Switches("lifted", "circular", True),
    "cl": Switches("continuous", "zero", False),
    "clc": Switches("continuous", "circular", False),
    "clr": Switches("continuous", "zero", True),
    "clcr": Switches("continuous", "circular", True),
}


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes an O-CNN's architecture (and so its checkpoint's tensors).

    `last_stage` / `output_stride`: backbone truncation and total stride, None = the full
    backbone at its own stride (see the backbones); `frozen_stages`: leading EfficientNet
    stages kept at their ImageNet weights during training. `rows`: bands of the feature map's
    height kept in the descriptor (the paper's roll branching takes an h x w x d map): each
    band is projected to d / rows channels and a column's bands are concatenated, so z is
    still (w, d); 1 pools the whole height.
    """

    variant: str
    backbone: str = "efficientnet-lite0"
    input_size: tuple[int, int] = (80, 160)  # (H, W)
    w: int = 20
    d: int = 64
    width: float = 1.0
    last_stage: int | None = None
    output_stride: int | None = None
    frozen_stages: int = 0
    rows: int = 1

    def as_dict(self) -> dict:
        return {**asdict(self), "input_size": list(self.input_size)}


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


def check_shape(config: ModelConfig, stride: int) -> None:
    """ValueError unless the input splits into exact column groups and height bands: W a
    multiple of w x stride (exact roll equivariance), H of the stride, and rows dividing both
    d and the feature map's height."""
    height, width = config.input_size
    if width % (config.w * stride) or height % stride:
        raise ValueError(f"input {height}x{width} with w = {config.w}: W must be a multiple of "
                         f"w x stride = {config.w * stride} and H of the stride {stride}")
    if config.rows < 1 or config.d % config.rows or (height // stride) % config.rows:
        raise ValueError(f"rows {config.rows}: must divide d = {config.d} and the feature "
                         f"map's height {height // stride}")


class OCNN(nn.Module):
    """Images (B, 3, H, W) float in [0, 1] -> descriptors z (B, w, d), ||z_b||_F = 1.

    Backbone -> mean over height -> average over w groups of columns -> 1x1 projection to d.
    With circular padding, rolling the input left by W / w columns rolls z left by one.
    """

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
        if tuple(images.shape[-2:]) != tuple(self.config.input_size):
            raise ValueError(
                f"input {tuple(images.shape[-2:])} != model input size {self.config.input_size}"
            )
        features = self.backbone((images - self.mean) / self.std)  # (B, C, h, W')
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


def _check_calibration(calibration: dict[str, list[float]]) -> dict[str, list[float]]:
    if not calibration:
        return {}
    feature = np.asarray(calibration["feature"], float)
    metres = np.asarray(calibration["metres"], float)
    if feature.shape != metres.shape or feature.ndim != 1 or len(feature) < 2:
        raise ValueError("calibration needs equal-length 'feature' and 'metres' lists (>= 2)")
    if np.any(np.diff(feature) < 0) or np.any(np.diff(metres) < 0):
        raise ValueError("calibration must be non-decreasing in both feature and metres")
    return {"feature": feature.tolist(), "metres": metres.tolist()}


@dataclass
class OCNNCard(Card):
    """An O-CNN checkpoint's card: the config flat at the top level, its variant's switches,
    and a monotone piecewise-linear calibration from feature distance to metres."""

    FORMAT = "ocnn-model-card/1"

    config: ModelConfig
    iterations: int = 0
    final_loss: float | None = None
    # Monotone piecewise-linear map: feature distance knots -> metres knots.
    calibration: dict[str, list[float]] = field(default_factory=dict)
    # The "not in the map" rule (models/openset.py), fitted on training scenes; None: none.
    openset: dict | None = None

    def __post_init__(self) -> None:
        self.iterations = int(self.iterations)
        self.final_loss = None if self.final_loss is None else float(self.final_loss)
        self.calibration = _check_calibration(self.calibration or {})
        self.openset = check_rule(self.openset)

    def build_model(self) -> OCNN:
        return OCNN(self.config, pretrained=False)

    def to_json(self) -> dict:
        return {"format": self.FORMAT, **self.config.as_dict(),
                "switches": asdict(VARIANTS[self.config.variant]), **self.fields_json()}

    @classmethod
    def from_json(cls, data: dict) -> OCNNCard:
        config = {k.name: data[k.name] for k in fields(ModelConfig) if k.name in data}
        config["input_size"] = tuple(config["input_size"])
        card = cls(config=ModelConfig(**config), **cls.fields_from_json(data))
        if "switches" in data and data["switches"] != asdict(VARIANTS[card.config.variant]):
            raise ValueError(
                f"switches {data['switches']} do not match variant {card.config.variant}"
            )
        return card


register(OCNNCard, OCNN)


def _accepts_arrays(fn: Callable[..., Tensor]) -> Callable[..., Tensor | np.ndarray]:
    """Let a tensor function take numpy arrays too, answering in numpy when it did."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        numpy_in = any(isinstance(a, np.ndarray) for a in args)
        args = tuple(torch.as_tensor(a) if isinstance(a, np.ndarray) else a for a in args)
        out = fn(*args, **kwargs)
        return out.detach().numpy() if numpy_in else out

    return wrapper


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


@_accepts_arrays
def roll_distances(zq: Tensor, ze: Tensor) -> Tensor:
    """(B, w, d), (N, w, d) -> (B, N, w): entry k = ||roll_left(zq, k) - ze||_2."""
    batch, w = zq.shape[:2]
    rolled = roll_branches(zq).flatten(0, 1)  # (B * w, w * d)
    return _euclidean(rolled, ze.flatten(1)).view(batch, w, -1).transpose(1, 2)


@_accepts_arrays
def feature_distance(zq: Tensor, ze: Tensor, roll: bool = True) -> Tensor:
    """(B, w, d), (N, w, d) -> (B, N): min over rolls k, or k = 0 only when roll is off."""
    if roll:
        return roll_distances(zq, ze).min(dim=2).values
    return _euclidean(zq.flatten(1), ze.flatten(1))


@_accepts_arrays
def rotation_from_roll_distances(distances: Tensor) -> Tensor:
    """(..., w) roll distances -> relative rotation in degrees [0, 360), below one bin.

    Best k refined by a parabola through the distances at k - 1, k, k + 1 (circularly).
    """
    w = distances.shape[-1]
    best = distances.argmin(dim=-1, keepdim=True)
    left = distances.gather(-1, (best - 1) % w)
    centre = distances.gather(-1, best)
    right = distances.gather(-1, (best + 1) % w)
    curvature = left - 2 * centre + right
    offset = torch.where(
        curvature > 0, 0.5 * (left - right) / curvature.clamp_min(1e-12), torch.zeros_like(left)
    ).clamp(-0.5, 0.5)
    return (((best + offset) * (360.0 / w)) % 360.0).squeeze(-1)


@_accepts_arrays
def relative_rotation_deg(zq: Tensor, ze: Tensor) -> Tensor:
    """(B, w, d), (N, w, d) -> (B, N) yaw_e - yaw_q in degrees [0, 360)."""
    return rotation_from_roll_distances(roll_distances(zq, ze))
