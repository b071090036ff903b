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
map's panoramas: ocnn_cli/lab/posenet_maps.py); this module never imports ocnn_cli.
Checkpoints are those of models/zoo.py, with a `PoseNetCard`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from ocnn_cli.models.efficientnet import EfficientNetLite0
from ocnn_cli.models.training_loop import Loop, TrainingLog, adamw
from ocnn_cli.models.training_loop import run as run_loop
from ocnn_cli.models.zoo import Card, package_version, register
from torch import Tensor, nn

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
    log_path: Path | None = None,
) -> tuple[PoseNet, dict]:
    """Train a PoseNet on labelled NFoV views; return it (eval mode) and a summary.

    images: (N, S, S, 3) uint8 views at ``config.nfov_size``; positions: (N, 2) metres of
    the camera; yaws: (N,) compass heading of each view's optical axis in degrees.
    ``state_path``: where to keep a resumable training state (None: not resumable);
    ``log_path``: a JSON line a step (None: no log).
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
    optimizer = adamw(model, config.lr, config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, functools.partial(warmup_cosine, total=config.iterations)
    )
    rng = np.random.default_rng(config.seed)
    generator = torch.Generator().manual_seed(config.seed + 1)
    epoch = {"order": np.zeros(0, np.int64), "cursor": 0}  # a seeded permutation, and where
    all_xy = torch.from_numpy(positions)
    all_u = heading_vector(yaws)

    def loss(step: int) -> Tensor:
        # Epochs of a seeded permutation: every view once an epoch.
        if epoch["cursor"] + config.batch > len(epoch["order"]):
            epoch["order"], epoch["cursor"] = rng.permutation(len(images)), 0
        index = epoch["order"][epoch["cursor"] : epoch["cursor"] + config.batch]
        epoch["cursor"] += config.batch
        batch = jitter(to_tensor(images[index]), config.jitter, generator)
        out = model(batch)
        return posenet_loss(
            model.to_metres(out[:, :2]), out[:, 2:], all_xy[index], all_u[index], config.beta
        )

    def restore(state: dict) -> None:
        epoch["order"], epoch["cursor"] = state["order"].numpy(), int(state["cursor"])

    loop = Loop(
        model, optimizer, loss, generators={"rng": rng, "generator": generator},
        scheduler=scheduler, settings=config.as_dict(),
        extra_state=lambda: {"order": torch.from_numpy(np.asarray(epoch["order"], np.int64)),
                             "cursor": epoch["cursor"]},
        restore_extra=restore,
    )
    with TrainingLog(log_path) as log:
        summary = run_loop(loop, config.iterations, state_path, log, STATE_EVERY_S, on_step)
    recalibrate_batchnorm(model, images)  # leaves eval mode
    return model, {**summary, "views": int(len(images))}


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
    return f"{package_version()}+posenet{POSENET_CODE_VERSION}"


@dataclass
class PoseNetCard(Card):
    """A PoseNet checkpoint's card: the config nested, the map frame, a training summary."""

    FORMAT = "ocnn-posenet-card/1"

    config: PoseNetConfig
    centre: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    scale: float = 1.0
    summary: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def for_model(cls, model: PoseNet, **values) -> PoseNetCard:
        return cls(config=model.config, centre=[float(v) for v in model.centre],
                   scale=float(model.scale), **values)

    @classmethod
    def default_code_version(cls) -> str:
        return code_version()

    def build_model(self) -> PoseNet:
        self.config.validate()
        return PoseNet(self.config, self.centre, self.scale, pretrained=False)

    def to_json(self) -> dict:
        return {"format": self.FORMAT, "config": self.config.as_dict(), **self.fields_json()}

    @classmethod
    def from_json(cls, data: dict) -> PoseNetCard:
        return cls(config=PoseNetConfig.from_dict(data["config"]), **cls.fields_from_json(data))


register(PoseNetCard)
PoseNet.CARD = PoseNetCard
