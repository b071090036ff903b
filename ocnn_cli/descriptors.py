"""Embedders: anything that turns panoramas into roll-able (w, d) descriptors.

The map and the query path only see this interface, so the O-CNN checkpoints and the
``pixels`` floor baseline share one code path for search and rotation. A checkpoint's network
runs in ONNX Runtime (no torch), or in torch with ``backend="torch"`` (models/runtime.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ocnn_cli.defaults import DEFAULT_MODEL
from ocnn_cli.models.images import resize
from ocnn_cli.models.netvlad_card import NetVLADCard
from ocnn_cli.models.ocnn_card import VARIANTS, OCNNCard
from ocnn_cli.models.openset import OpenSetRule
from ocnn_cli.models.runtime import OnnxNetwork, TorchNetwork, load_network
from ocnn_cli.models.zoo import CheckpointError, load_card, resolve
from ocnn_cli.timing import stage


@dataclass
class Embedder:
    """Base: ``embed`` maps uint8 panoramas to L2-normalised (N, w, d) float32 descriptors,
    ``batch_size`` at a time: ``prepare`` (resize, to the network's input), then ``forward``."""

    name: str
    sha256: str
    w: int
    d: int
    roll: bool
    input_size: tuple[int, int]
    calibration: dict[str, list[float]] | None = None
    openset: OpenSetRule | None = None  # the card's "not in the map" rule, if it has one
    meta: dict = field(default_factory=dict)
    source: str = ""  # what `load_embedder` was given: a name, or a resolved path
    batch_size: int = 32  # panoramas resized at a time (the memory a batch holds)

    @property
    def dim(self) -> int:
        return self.w * self.d

    def prepare(self, images: list[np.ndarray] | np.ndarray) -> Any:
        raise NotImplementedError

    @property
    def fine_shape(self) -> tuple[int, int] | None:
        """(columns, values a column) of the fine map the re-rank compares (ocnn_cli/rerank.py),
        or None where the embedder has none (pixels, a graph exported before it had one)."""
        return None

    def forward(self, batch: Any) -> tuple[np.ndarray, np.ndarray | None]:
        """(B, w, d) descriptors and (B, *fine_shape) fine maps (None: no fine map)."""
        raise NotImplementedError

    def embed(self, images: list[np.ndarray] | np.ndarray,
              timings: dict[str, float] | None = None) -> np.ndarray:
        """(N, w, d) descriptors; ``timings`` (ocnn_cli/timing.py) gets prepare and network."""
        return self.embed_with_fine(images, timings)[0]

    def embed_with_fine(self, images: list[np.ndarray] | np.ndarray,
                        timings: dict[str, float] | None = None
                        ) -> tuple[np.ndarray, np.ndarray | None]:
        """`embed`, and the (N, *fine_shape) float32 fine maps (None: the embedder has none)."""
        out, fine = [], []
        for i in range(0, len(images), self.batch_size):
            with stage(timings, "prepare"):
                batch = self.prepare(images[i : i + self.batch_size])
            with stage(timings, "network"):
                z, maps = self.forward(batch)
            out.append(z)
            fine.append(maps)
        if not out:
            empty = None if self.fine_shape is None else np.zeros((0, *self.fine_shape),
                                                                   np.float32)
            return np.zeros((0, self.w, self.d), np.float32), empty
        return np.concatenate(out), None if fine[0] is None else np.concatenate(fine)

    def metres(self, feature_distance: float) -> float | None:
        """Estimated metres for a feature distance, from the checkpoint's calibration."""
        if not self.calibration:
            return None
        return float(
            np.interp(feature_distance, self.calibration["feature"], self.calibration["metres"])
        )


@dataclass
class ModelEmbedder(Embedder):
    """A checkpoint (O-CNN or NetVLAD): resize to its input size, then its network."""

    network: OnnxNetwork | TorchNetwork | None = None

    def prepare(self, images: list[np.ndarray] | np.ndarray) -> np.ndarray:
        """uint8 (B, H, W, 3) panoramas -> the network's (B, 3, H', W') float32 in [0, 1]."""
        batch = np.stack([resize(image, self.input_size) for image in images])
        return batch.transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0)

    @property
    def fine_shape(self) -> tuple[int, int] | None:
        shape = self.network.fine_shape  # (W', h, C)
        return None if shape is None else (int(shape[0]), int(np.prod(shape[1:])))

    def forward(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        z, fine = self.network(batch)
        fine = None if fine is None else fine.reshape(len(fine), *self.fine_shape)
        return z.reshape(-1, self.w, self.d), fine  # NetVLAD's (B, K * D): w = 1


@dataclass
class PixelEmbedder(Embedder):
    """The ``pixels`` floor: grey thumbnails, zero-mean and unit-norm, one column a bin."""

    def prepare(self, images: list[np.ndarray] | np.ndarray) -> list[np.ndarray]:
        return [cv2.cvtColor(resize(image, self.input_size), cv2.COLOR_RGB2GRAY)
                for image in images]

    def forward(self, batch: list[np.ndarray]) -> tuple[np.ndarray, None]:
        out = np.empty((len(batch), self.w, self.d), np.float32)
        for i, grey in enumerate(batch):
            z = grey.astype(np.float32).T  # (columns, rows): a roll of the image rolls z
            z -= z.mean()
            out[i] = z / max(float(np.linalg.norm(z)), 1e-8)
        return out, None  # the thumbnail is all it has: nothing finer to re-rank by


def pixel_embedder(height: int = 16, width: int = 32) -> PixelEmbedder:
    return PixelEmbedder(
        name="pixels",
        sha256=f"pixels-{height}x{width}",
        w=width,
        d=height,
        roll=True,
        input_size=(height, width),
        source="pixels",
    )


def _rule(stored: dict | None) -> OpenSetRule | None:
    return None if stored is None else OpenSetRule.from_json(stored)


def _ocnn_embedder(card: OCNNCard, network: OnnxNetwork | TorchNetwork,
                   **names: str) -> ModelEmbedder:
    config = card.config
    return ModelEmbedder(
        sha256=card.sha256,
        w=config.w,
        d=config.d,
        roll=VARIANTS[config.variant].roll,
        input_size=tuple(config.input_size),
        calibration=card.calibration or None,
        openset=_rule(card.openset),
        meta={"variant": config.variant, "backbone": config.backbone},
        network=network,
        **names,
    )


def _netvlad_embedder(card: NetVLADCard, network: OnnxNetwork | TorchNetwork,
                      **names: str) -> ModelEmbedder:
    return ModelEmbedder(
        sha256=card.sha256,
        w=1,
        d=int(np.prod(network.output_shape)),
        roll=False,
        input_size=tuple(card.config.input_size),
        calibration=None,
        openset=_rule(card.openset),
        meta={"variant": "netvlad", "backbone": card.config.backbone},
        network=network,
        **names,
    )


# Embedders without a checkpoint, by name; and those of checkpoints, by their card's format.
UNTRAINED: dict[str, Callable[[], Embedder]] = {"pixels": pixel_embedder}
BY_FORMAT: dict[str, Callable[..., Embedder]] = {
    OCNNCard.FORMAT: _ocnn_embedder,
    NetVLADCard.FORMAT: _netvlad_embedder,
}


def load_embedder(name: str = DEFAULT_MODEL, backend: str | None = None) -> Embedder:
    """``pixels``, a shipped model's name (``ocnn-clcr``, ``netvlad``), or a checkpoint path;
    its network on ``backend`` ("onnx" or "torch"; default ``$OCNN_BACKEND`` or "onnx").

    The checkpoint's card says which kind of embedder it is; one that is not an embedder
    (a PoseNet) is refused with CheckpointError.
    """
    if name in UNTRAINED:
        return UNTRAINED[name]()
    weights = resolve(name)
    card = load_card(weights)
    if card.FORMAT not in BY_FORMAT:
        raise CheckpointError(f"{name}: a {card.FORMAT} checkpoint is not an embedder")
    network = load_network(weights, card, tuple(card.config.input_size), backend)
    source = str(Path(name).resolve()) if Path(name).exists() else name
    return BY_FORMAT[card.FORMAT](card, network, name=Path(name).stem, source=source)
