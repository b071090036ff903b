"""The PoseNet baseline (Kendall et al., ICCV 2015): regress the camera pose from one view.

What the paper's PoseNet is, and what is kept or changed here:

- A pretrained classification backbone with its classifier replaced by pose regressors
  (PoseNet: GoogLeNet from Places/ImageNet, a 2048-d fully connected layer, then affine
  regressors for position x and orientation q). Here: the same ImageNet-pretrained
  EfficientNet-Lite0 the shipped O-CNN uses (zero padding: NFoV views are ordinary
  pinhole images), truncated for CPU speed, global average pool, FC 256 + ReLU, dropout
  0.5, then affine regressors to position (x, y) and orientation (cos yaw, sin yaw).
- Orientation: the world is planar and the camera's only rotation is its yaw, so the
  quaternion is replaced by the 2-d unit vector u = (cos yaw, sin yaw) (yaw = compass
  heading, docs/CONVENTIONS.md); like PoseNet's q, the prediction is normalised inside the
  loss and at test time, and the heading is atan2(u_1, u_0).
- Loss (PoseNet Eq. 2): ||x - x_hat||_2 + beta * ||u - u_hat / ||u_hat|| ||_2, positions
  in metres. PoseNet chose beta so the expected position and orientation errors are about
  equal after training (250-2000 outdoors in metres; its quaternion distance is ~theta / 2
  for an error of theta radians). Here the unit-vector distance is ~theta, indoor position
  errors are of the order of a metre and heading errors of the order of 30-60 degrees
  (0.5-1 in the vector), so BETA = 1 m balances the two terms; the bench only uses
  positions (nearest map node), so orientation must not dominate either.
- Positions are regressed normalised, (x - centre) / scale, with the map's centre and
  scale stored in the model (buffers, saved with the weights), so the regressor's targets
  are O(1) in any map; the loss is taken in metres.
- Optimiser: AdamW, linear warm-up then cosine decay (PoseNet used SGD for hours on a GPU; Adam
  gets there in minutes on a CPU), seeded; light brightness/contrast jitter.

`train_posenet` takes NFoV views already cut and labelled (the caller cuts them from the
map's panoramas: ocnn_cli/posenet_maps.py); this module never imports ocnn_cli.
Checkpoints are safetensors + a JSON card (format POSENET_CARD_FORMAT); loading never
unpickles and refuses weights unlike their card.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import importlib.metadata
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.efficientnet import EfficientNetLite0
from models.zoo import (
    CheckpointError,
    _card_path,
    _sha256,
    load_weights_into,
    read_weights,
    write_card,
    write_weights,
)

POSENET_CARD_FORMAT = "ocnn-posenet-card/1"
# Bump when training or the architecture changes so that cached models are retrained.
POSENET_CODE_VERSION = "1"
STATE_EVERY_S = 120.0  # how often training saves its resumable state
BETA = 1.0  # metres per unit of orientation-vector distance (see the module docstring)


@dataclass(frozen=True)
class PoseNetConfig:
    """Architecture (first block) and training settings of a PoseNet.

    Defaults are what the bench uses: 64 px views, Lite0 through stage 5 (112 channels) at
    total stride 16 (a 4 x 4 map), stem and stages 1-3 frozen at their ImageNet weights.
    """

    nfov_size: int = 64
    last_stage: int = 5
    output_stride: int = 16
    frozen_stages: int = 3
    hidden: int = 256
    dropout: float = 0.5
    # training
    beta: float = BETA
    iterations: int = 1200
    batch: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    jitter: float = 0.2  # brightness and contrast jitter amplitude
    seed: int = 0

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PoseNetConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown PoseNet setting(s) {unknown}")
        return cls(**data)

    def validate(self) -> None:
        if self.nfov_size < 16:
            raise ValueError(f"nfov_size must be at least 16, got {self.nfov_size}")
        if self.iterations < 1 or self.batch < 2:
            raise ValueError("iterations must be >= 1 and batch >= 2")
        if not (self.lr > 0 and self.beta >= 0 and 0 <= self.dropout < 1 and self.jitter >= 0):
            raise ValueError("lr must be > 0, beta >= 0, dropout in [0, 1), jitter >= 0")


def heading_vector(yaw_deg: Tensor | np.ndarray) -> Tensor:
    """Compass headings in degrees -> (..., 2) unit vectors (cos yaw, sin yaw)."""
    rad = torch.deg2rad(torch.as_tensor(yaw_deg, dtype=torch.float32))
    return torch.stack([torch.cos(rad), torch.sin(rad)], dim=-1)


def vector_heading(u: Tensor) -> Tensor:
    """(..., 2) (cos, sin) vectors, any length -> headings in degrees [0, 360)."""
    return torch.rad2deg(torch.atan2(u[..., 1], u[..., 0])) % 360.0


class PoseNet(nn.Module):
    """NFoV views (B, 3, S, S) float in [0, 1] -> (B, 4): normalised (x, y), raw (cos, sin).

    `predict` answers in the world's units: positions in metres, headings in degrees.
    """

    def __init__(
        self,
        config: PoseNetConfig = PoseNetConfig(),
        centre: Sequence[float] = (0.0, 0.0),
        scale: float = 1.0,
        pretrained: bool = True,
    ) -> None:
        super().__init__()
        self.config = config
        self.backbone = EfficientNetLite0(
            "zero",
            last_stage=config.last_stage,
            output_stride=config.output_stride,
            frozen_stages=config.frozen_stages,
            pretrained=pretrained,
        )
        for name, value in (("mean", self.backbone.mean), ("std", self.backbone.std)):
            self.register_buffer(name, torch.tensor(value).view(1, 3, 1, 1), persistent=False)
        if not scale > 0:
            raise ValueError(f"position scale must be positive, got {scale}")
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float32).view(2))
        self.register_buffer("scale", torch.tensor([float(scale)], dtype=torch.float32))
        self.fc = nn.Linear(self.backbone.out_channels, config.hidden)
        self.dropout = nn.Dropout(config.dropout)
        self.position = nn.Linear(config.hidden, 2)
        self.orientation = nn.Linear(config.hidden, 2)

    def forward(self, images: Tensor) -> Tensor:
        size = self.config.nfov_size
        if tuple(images.shape[-2:]) != (size, size):
            raise ValueError(f"input {tuple(images.shape[-2:])} != model view size {size}x{size}")
        features = self.backbone((images - self.mean) / self.std).mean(dim=(2, 3))
        hidden = self.dropout(F.relu(self.fc(features)))
        return torch.cat([self.position(hidden), self.orientation(hidden)], dim=1)

    def to_metres(self, normalised: Tensor) -> Tensor:
        return normalised * self.scale + self.centre

    @torch.no_grad()
    def predict(self, views: np.ndarray, batch_size: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """uint8 views (N, S, S, 3) -> positions (N, 2) metres, headings (N,) degrees."""
        self.eval()
        xy, yaw = [], []
        for start in range(0, len(views), batch_size):
            out = self(to_tensor(views[start : start + batch_size]))
            xy.append(self.to_metres(out[:, :2]).numpy())
            yaw.append(vector_heading(out[:, 2:]).numpy())
        if not xy:
            return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
        return np.concatenate(xy), np.concatenate(yaw)


def to_tensor(images: np.ndarray) -> Tensor:
    """uint8 (N, H, W, 3) -> float (N, 3, H, W) in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)


def posenet_loss(
    xy_hat: Tensor, u_hat: Tensor, xy: Tensor, u: Tensor, beta: float = BETA
) -> Tensor:
    """PoseNet's loss, batch mean of ||x - x_hat||_2 + beta * ||u - u_hat / ||u_hat|| ||_2.

    xy, xy_hat: (B, 2) positions (metres); u: (B, 2) unit heading vectors; u_hat: (B, 2)
    predicted vectors of any length (normalised here, as PoseNet normalises q_hat).
    """
    position = torch.linalg.vector_norm(xy - xy_hat, dim=1)
    orientation = torch.linalg.vector_norm(u - F.normalize(u_hat, dim=1, eps=1e-8), dim=1)
    return (position + beta * orientation).mean()


def map_frame(positions: np.ndarray) -> tuple[tuple[float, float], float]:
    """The centre of the positions' bounding box and half its larger side (at least 1 m)."""
    positions = np.asarray(positions, np.float64)
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    centre = (lo + hi) / 2
    return (float(centre[0]), float(centre[1])), float(max((hi - lo).max() / 2, 1.0))


def jitter(images: Tensor, amplitude: float, generator: torch.Generator) -> Tensor:
    """Random brightness (+- amplitude / 2) and contrast (x (1 +- amplitude)) per image."""
    if amplitude <= 0:
        return images
    count = images.shape[0]
    contrast = 1 + amplitude * (2 * torch.rand(count, 1, 1, 1, generator=generator) - 1)
    bright = amplitude / 2 * (2 * torch.rand(count, 1, 1, 1, generator=generator) - 1)
    mean = images.mean(dim=(1, 2, 3), keepdim=True)
    return ((images - mean) * contrast + mean + bright).clamp_(0, 1)


def warmup_cosine(step: int, total: int, warmup: float = 0.1) -> float:
    """The learning-rate factor at ``step``: linear warm-up over 10% of the run, cosine decay."""
    ramp = max(1, round(warmup * total))
    return min(1.0, (step + 1) / ramp) * 0.5 * (1 + math.cos(math.pi * min(step, total) / total))


def train_posenet(
    images: np.ndarray,
    positions: np.ndarray,
    yaws: np.ndarray,
    config: PoseNetConfig = PoseNetConfig(),
    on_step: Callable[[int, float], None] | None = None,
    state_path: Path | None = None,
    pretrained: bool = True,
) -> tuple[PoseNet, dict]:
    """Train a PoseNet on labelled NFoV views; return it (eval mode) and a summary.

    images: (N, S, S, 3) uint8 views at ``config.nfov_size``; positions: (N, 2) metres of
    the camera; yaws: (N,) compass heading of each view's optical axis in degrees.
    ``state_path``: where to keep a resumable training state (None: not resumable).
    """
    config.validate()
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[1:] != (config.nfov_size, config.nfov_size, 3):
        raise ValueError(
            f"views must be (N, {config.nfov_size}, {config.nfov_size}, 3), got {images.shape}"
        )
    positions = np.asarray(positions, np.float32)
    yaws = np.asarray(yaws, np.float32)
    if positions.shape != (len(images), 2) or yaws.shape != (len(images),):
        raise ValueError("positions must be (N, 2) and yaws (N,) for N views")
    torch.manual_seed(config.seed)
    centre, scale = map_frame(positions)
    model = PoseNet(config, centre, scale, pretrained=pretrained)
    optimizer = torch.optim.AdamW(
        [p for p in model.parameters() if p.requires_grad],
        lr=config.lr,
        weight_decay=config.weight_decay,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, functools.partial(warmup_cosine, total=config.iterations)
    )
    rng = np.random.default_rng(config.seed)
    generator = torch.Generator().manual_seed(config.seed + 1)
    start, elapsed, recent = 0, 0.0, []
    state_path = None if state_path is None else Path(state_path)
    if state_path is not None and state_path.exists():
        state = torch.load(state_path, weights_only=True)
        if state.get("config") != json.dumps(config.as_dict(), sort_keys=True):
            raise CheckpointError(f"{state_path}: training state of other settings")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        rng.bit_generator.state = json.loads(state["rng"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        order, cursor = state["order"].numpy(), int(state["cursor"])
        start, elapsed = int(state["step"]), float(state["elapsed"])
        recent = [float(v) for v in state["recent"]]
    else:
        order, cursor = np.zeros(0, np.int64), 0
    all_xy = torch.from_numpy(positions)
    all_u = heading_vector(yaws)
    began = time.monotonic() - elapsed
    last_save = time.monotonic()
    model.train()
    for step in range(start, config.iterations):
        # Epochs of a seeded permutation: every view once an epoch.
        if cursor + config.batch > len(order):
            order, cursor = rng.permutation(len(images)), 0
        index = order[cursor : cursor + config.batch]
        cursor += config.batch
        batch = jitter(to_tensor(images[index]), config.jitter, generator)
        out = model(batch)
        loss = posenet_loss(
            model.to_metres(out[:, :2]), out[:, 2:], all_xy[index], all_u[index], config.beta
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        value = float(loss.detach())
        recent = (recent + [value])[-50:]
        if on_step is not None:
            on_step(step + 1, value)
        done = step + 1 == config.iterations
        if state_path is not None and (done or time.monotonic() - last_save >= STATE_EVERY_S):
            _save_state(state_path, config, model, optimizer, scheduler, (rng, generator),
                        (order, cursor), step + 1, time.monotonic() - began, recent)
            last_save = time.monotonic()
    recalibrate_batchnorm(model, images)  # leaves eval mode
    summary = {
        "iterations": config.iterations,
        "views": int(len(images)),
        "final_loss": float(np.mean(recent)) if recent else float("nan"),
        "seconds": round(time.monotonic() - began, 1),
    }
    return model, summary


@torch.no_grad()
def recalibrate_batchnorm(model: PoseNet, images: np.ndarray, batch_size: int = 64) -> None:
    """Set the trainable batch norms' running statistics to the exact mean and variance over
    ``images`` under the final weights; leave the model in eval mode.

    Lite0's TF-style momentum (0.01) lags the weights by ~100 steps, which in a short run
    leaves eval-mode features off the training distribution; one pass fixes it.
    """
    model.train()  # frozen stages stay in eval mode (EfficientNetLite0.train)
    norms = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d) and m.training]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the batches below
    for start in range(0, len(images), batch_size):
        model(to_tensor(images[start : start + batch_size]))
    for m, momentum in zip(norms, momenta):
        m.momentum = momentum
    model.eval()


def _save_state(path, config, model, optimizer, scheduler, rngs, epoch, step, elapsed,
                recent) -> None:
    """Everything a resumed run needs to continue as an uninterrupted one (tensors only)."""
    rng, generator = rngs
    state = {
        "config": json.dumps(config.as_dict(), sort_keys=True),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "rng": json.dumps(rng.bit_generator.state),
        "generator": generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "order": torch.from_numpy(np.asarray(epoch[0], np.int64)),
        "cursor": epoch[1],
        "step": step,
        "elapsed": elapsed,
        "recent": recent,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def mode_of_nodes(nodes: Sequence[int], scores: np.ndarray) -> int:
    """The map node most views were assigned; a tie goes to the tied node with the smallest
    distance summed over all views' predicted positions, then to the lowest index.

    nodes: (V,) the node each view's prediction is nearest to; scores: (V, E) the distance
    from each view's predicted position to every map node (lower is better).
    """
    nodes = np.asarray(nodes, np.int64)
    if not len(nodes):
        raise ValueError("mode_of_nodes needs at least one view")
    candidates, counts = np.unique(nodes, return_counts=True)
    tied = candidates[counts == counts.max()]
    total = np.asarray(scores, np.float64).sum(axis=0)[tied]
    return int(tied[np.lexsort((tied, total))[0]])


def nearest_nodes(
    predicted: np.ndarray, node_positions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(V, 2) predicted positions, (E, 2) nodes -> nearest node per view (V,), distances (V, E)."""
    gaps = np.linalg.norm(
        np.asarray(predicted, np.float64)[:, None] - np.asarray(node_positions)[None], axis=2
    )
    return gaps.argmin(axis=1), gaps


def locate(model: PoseNet, views: np.ndarray, node_positions: np.ndarray) -> int:
    """A query's views (V, S, S, 3) -> the map node index: the mode of the views' nodes."""
    xy, _ = model.predict(views)
    nodes, gaps = nearest_nodes(xy, node_positions)
    return mode_of_nodes(nodes, gaps)


# --- checkpoints -------------------------------------------------------------------------


def code_version() -> str:
    try:
        package = importlib.metadata.version("ocnn")
    except importlib.metadata.PackageNotFoundError:
        package = "unknown"
    return f"{package}+posenet{POSENET_CODE_VERSION}"


def save_posenet(
    model: PoseNet,
    path: str | Path,
    *,
    command: str,
    data_fingerprint: str,
    summary: dict | None = None,
) -> dict:
    """Write PATH.safetensors and PATH.json (both atomically); return the card."""
    weights = write_weights(model, path)
    card = {
        "format": POSENET_CARD_FORMAT,
        "config": model.config.as_dict(),
        "centre": [float(v) for v in model.centre],
        "scale": float(model.scale),
        "command": command,
        "data_fingerprint": data_fingerprint,
        "summary": summary or {},
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "code_version": code_version(),
        "sha256": _sha256(weights),
    }
    write_card(weights, card)
    return card


def load_posenet(
    path: str | Path, data_fingerprint: str | None = None
) -> tuple[PoseNet, dict]:
    """The network (eval mode) and its card. Refuses (CheckpointError) a card of another
    format, weights whose sha256 or tensors differ from the card, and, when
    ``data_fingerprint`` is given, a model trained on another map."""
    weights = Path(path).with_suffix(".safetensors")
    card_path = _card_path(weights)
    try:
        card = json.loads(card_path.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"{card_path}: model card missing") from exc
    except (ValueError, OSError) as exc:
        raise CheckpointError(f"{card_path}: unreadable model card: {exc}") from exc
    if not isinstance(card, dict) or card.get("format") != POSENET_CARD_FORMAT:
        found = card.get("format") if isinstance(card, dict) else None
        raise CheckpointError(f"{card_path}: not an {POSENET_CARD_FORMAT} card ({found!r})")
    if data_fingerprint is not None and card.get("data_fingerprint") != data_fingerprint:
        raise CheckpointError(
            f"{card_path}: trained on map {card.get('data_fingerprint')!r}, "
            f"not {data_fingerprint!r}"
        )
    tensors = read_weights(weights, card.get("sha256"))
    try:
        config = PoseNetConfig.from_dict(card["config"])
        config.validate()
        model = PoseNet(config, pretrained=False)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{card_path}: bad PoseNet config: {exc}") from exc
    load_weights_into(model, tensors, weights)
    if not (math.isfinite(float(model.scale)) and float(model.scale) > 0):
        raise CheckpointError(f"{weights}: position scale {float(model.scale)} is not positive")
    return model.eval(), card
