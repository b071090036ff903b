"""An O-CNN checkpoint's card and the settings that fix its architecture, without torch.

The card, the variants' switches and the shape check load on the query path (a map's model,
`ocnn query`), which never imports torch; the network itself is models/ocnn.py.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import TYPE_CHECKING

import numpy as np
from ocnn_cli.models.openset import check_rule
from ocnn_cli.models.zoo import Card, register

if TYPE_CHECKING:
    from ocnn_cli.models.ocnn import OCNN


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
    EXPORTED = True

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
        from ocnn_cli.models.ocnn import OCNN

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


register(OCNNCard)
