"""O-CNN training: pair-aware batches, the loss, calibration (the loop: training_loop.py).

Batch composition decides what the loss learns (DESIGN.md, "What a probe found"): a batch
holds several rooms, several places a room and several samples a place, so that every
positive pair has pseudo-negatives in its own room and negatives in the others.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from ocnn_cli.models.images import load_panorama, resize
from ocnn_cli.models.losses import continuous_lifted_loss, lifted_structured_loss
from ocnn_cli.models.ocnn import CONFIGS, OCNN, ModelConfig, OCNNCard, check_shape, roll_distances
from ocnn_cli.models.poses import PosesError, read_pose_rows
from ocnn_cli.models.training_loop import Loop, TrainingLog, adamw
from ocnn_cli.models.training_loop import run as run_loop
from ocnn_cli.models.zoo import save_checkpoint


class TrainingSetError(ValueError):
    """A training set that cannot train a model (too few rooms or places, no labels)."""


# The columns of a world training set's poses.csv that training reads.
TRAINING_COLUMNS = ("name", "scene", "room", "place", "x", "y", "yaw_deg")


@dataclass
class TrainingSet:
    """Training panoramas in memory with their labels (see `load_training_set`)."""

    images: np.ndarray  # (N, H, W, 3) uint8
    rooms: np.ndarray  # (N,) int room class over the whole set (scene and room)
    places: np.ndarray  # (N,) int place id, unique over the whole set
    positions: np.ndarray  # (N, 2) float32 metres
    yaws: np.ndarray  # (N,) float32 degrees
    fingerprint: str = ""
    scenes: np.ndarray | None = None  # (N,) scene ids (positions compare within a scene)

    def __len__(self) -> int:
        return len(self.images)


def load_training_set(directory: Path, size: tuple[int, int]) -> TrainingSet:
    """Read a world training set (images + poses.csv with a ``place`` column) at ``size``."""
    directory = Path(directory)
    poses = directory / "poses.csv"
    try:
        rows = read_pose_rows(poses, TRAINING_COLUMNS)
    except PosesError as exc:
        raise TrainingSetError(f"{exc} (not a training set)") from None
    if not rows:
        raise TrainingSetError(f"{poses}: no rows")
    room_ids: dict[tuple[str, str], int] = {}
    place_ids: dict[tuple[str, str], int] = {}
    height, width = size
    images = np.empty((len(rows), height, width, 3), np.uint8)
    for i, row in enumerate(rows):
        images[i] = resize(load_panorama(directory / row["name"], at_least=size), size)
        room_ids.setdefault((row["scene"], row["room"]), len(room_ids))
        place_ids.setdefault((row["scene"], row["place"]), len(place_ids))
    return TrainingSet(
        images=images,
        rooms=np.asarray([room_ids[(r["scene"], r["room"])] for r in rows], np.int64),
        places=np.asarray([place_ids[(r["scene"], r["place"])] for r in rows], np.int64),
        positions=np.asarray([[float(r["x"]), float(r["y"])] for r in rows], np.float32),
        yaws=np.asarray([float(r["yaw_deg"]) for r in rows], np.float32),
        fingerprint=hashlib.sha256(poses.read_bytes()).hexdigest()[:16],
        scenes=np.asarray([r["scene"] for r in rows]),
    )


@dataclass
class BatchSampler:
    """Draws ``rooms x places x samples`` indices: e.g. 4 rooms, 4 places, 2 samples = 32."""

    data: TrainingSet
    rooms_per_batch: int = 4
    places_per_room: int = 4
    samples_per_place: int = 2
    seed: int = 0
    _by_room: dict[int, dict[int, np.ndarray]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self._by_room = {}
        for index, (room, place) in enumerate(zip(self.data.rooms, self.data.places)):
            self._by_room.setdefault(int(room), {}).setdefault(int(place), []).append(index)
        self._by_room = {
            room: {p: np.asarray(ix) for p, ix in places.items()}
            for room, places in self._by_room.items()
            if len(places) >= 2
        }
        if len(self._by_room) < 2:
            raise TrainingSetError(
                f"training needs at least two rooms with two places each; this set has "
                f"{len(self._by_room)} such room(s) of {len(set(self.data.rooms.tolist()))}"
            )

    @property
    def batch_size(self) -> int:
        return self.rooms_per_batch * self.places_per_room * self.samples_per_place

    def sample(self) -> np.ndarray:
        rooms = list(self._by_room)
        chosen = self.rng.choice(rooms, size=min(self.rooms_per_batch, len(rooms)), replace=False)
        batch = []
        for room in chosen:
            places = list(self._by_room[room])
            count = min(self.places_per_room, len(places))
            for place in self.rng.choice(places, size=count, replace=False):
                members = self._by_room[room][place]
                take = self.rng.choice(
                    members,
                    size=self.samples_per_place,
                    replace=len(members) < self.samples_per_place,
                )
                batch.extend(int(i) for i in take)
        return np.asarray(batch)


def augment_rolls(
    images: np.ndarray, yaws: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Turn each panorama by a random whole number of columns, updating its yaw label.

    A turned camera at the same place is a free, exact new sample (CONVENTIONS.md).
    """
    width = images.shape[2]
    shifts = rng.integers(0, width, size=len(images))
    rolled = np.stack([np.roll(img, -int(s), axis=1) for img, s in zip(images, shifts)])
    return rolled, (yaws + shifts * 360.0 / width) % 360.0


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float (N, 3, H, W) in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)


def batch_loss(
    model: OCNN, batch: dict[str, torch.Tensor], positive_radius: float, distance_scale: float
) -> torch.Tensor:
    """The variant's loss on one batch of images and labels.

    Descriptors have unit norm, so distances lie in [0, 2] and with the paper's alpha = 1
    every negative pair stays inside the margin: the push terms then sum over all pairs
    alike. Scaling the descriptors for the loss alone (the map keeps unit norm) lets the
    margin separate hard negatives from easy ones.
    """
    z = model(batch["images"]) * distance_scale
    if model.switches.loss == "lifted":
        return lifted_structured_loss(z, batch["rooms"], roll=model.switches.roll)
    return continuous_lifted_loss(
        z,
        batch["rooms"],
        batch["positions"],
        batch["yaws"],
        roll=model.switches.roll,
        positive_radius=positive_radius,
    )


@dataclass
class TrainConfig:
    iterations: int = 3000
    lr: float = 3e-4
    weight_decay: float = 1e-4
    rooms_per_batch: int = 4
    places_per_room: int = 4
    samples_per_place: int = 2
    positive_radius: float = 1.0
    distance_scale: float = 1.0
    seed: int = 0
    checkpoint_every_s: float = 180.0


def one_cycle_warmup(iterations: int) -> float:
    """The one-cycle schedule's warm-up fraction: 5% of the run, and at least 1.5 steps.

    OneCycleLR divides by the warm-up's length in steps less one (pct * total - 1), which is
    zero for a 20-step run at 5%; from 30 steps on this is exactly 5%.
    """
    return max(0.05, min(1.5 / iterations, 0.75))


def train(
    model: OCNN,
    data: TrainingSet,
    config: TrainConfig,
    state_path: Path,
    log_path: Path,
    on_step: Callable[[int, float], None] | None = None,
) -> dict:
    """Train ``model`` in place, resumable from ``state_path``, logging a JSON line a step.

    Returns a summary: iterations, final loss (mean of the last 50 steps), seconds.
    """
    torch.manual_seed(config.seed)
    sampler = BatchSampler(
        data,
        config.rooms_per_batch,
        config.places_per_room,
        config.samples_per_place,
        seed=config.seed,
    )
    optimizer = adamw(model, config.lr, config.weight_decay)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=config.lr, total_steps=config.iterations,
        pct_start=one_cycle_warmup(config.iterations),
    )
    aug_rng = np.random.default_rng(config.seed + 1)

    def loss(step: int) -> torch.Tensor:
        index = sampler.sample()
        images, yaws = augment_rolls(data.images[index], data.yaws[index], aug_rng)
        batch = {
            "images": to_tensor(images),
            "rooms": torch.from_numpy(data.rooms[index]),
            "positions": torch.from_numpy(data.positions[index]),
            "yaws": torch.from_numpy(yaws.astype(np.float32)),
        }
        return batch_loss(model, batch, config.positive_radius, config.distance_scale)

    loop = Loop(model, optimizer, loss, generators={"rng": sampler.rng, "aug_rng": aug_rng},
                scheduler=scheduler)
    with TrainingLog(log_path) as log:
        return run_loop(loop, config.iterations, state_path, log, config.checkpoint_every_s,
                        on_step)


@torch.no_grad()
def embed(model: OCNN, images: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """Descriptors (N, w, d) float32 for uint8 panoramas already at the model's input size."""
    model.eval()
    out = [model(to_tensor(images[i : i + batch_size])).numpy() for i in range(0, len(images),
                                                                             batch_size)]
    return np.concatenate(out).astype(np.float32)


def _best_matches(feature: np.ndarray, allowed: np.ndarray,
                  positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every row with an allowed partner: the least feature distance and its metres."""
    feature = np.where(allowed, feature, np.inf)
    best = feature.argmin(axis=1)
    f = feature[np.arange(len(best)), best]
    m = np.linalg.norm(positions - positions[best], axis=1)
    keep = np.isfinite(f)
    return f[keep], m[keep]


def fit_distance_calibration(
    descriptors: np.ndarray,
    rooms: np.ndarray,
    positions: np.ndarray,
    roll: bool,
    places: np.ndarray | None = None,
    bins: int = 16,
) -> dict[str, list[float]]:
    """A monotone map from feature distance to metres, fitted on best-match pairs.

    Each sample is paired with its best match in feature space within its room, as a query
    is with the exemplar the map returns, in two ways: among all other samples (a dense map:
    short range), and, with `places`, the samples of odd places among those of even places
    only (a sparse map whose exemplars are not at the query's place: up to about 2-3 m).
    The pooled pairs are binned by feature distance, each bin's median metric distance is a
    knot, made non-decreasing; `np.interp` over the knots gives the estimate. (All same-room
    pairs instead over-estimate; dense best matches alone stop at about 1.2 m.)
    """
    z = torch.from_numpy(descriptors)
    dist = roll_distances(z, z)
    feature = (dist.min(dim=2).values if roll else dist[..., 0]).numpy().astype(np.float64)
    same = rooms[:, None] == rooms[None, :]
    f, m = _best_matches(feature, same & ~np.eye(len(rooms), dtype=bool), positions)
    if places is not None:
        exemplar = places % 2 == 0
        fs, ms = _best_matches(feature, same & exemplar[None, :] & ~exemplar[:, None], positions)
        f, m = np.r_[f, fs], np.r_[m, ms]
    edges = np.quantile(f, np.linspace(0, 1, bins + 1))
    knots_f, knots_m = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (f >= lo) & (f <= hi)
        if inside.any():
            knots_f.append(float(np.median(f[inside])))
            knots_m.append(float(np.median(m[inside])))
    knots_m = np.maximum.accumulate(np.asarray(knots_m)).tolist()
    return {"feature": knots_f, "metres": knots_m}


CALIBRATION_SAMPLES = 1500
BASE_CONFIGS = {"efficientnet-lite0": CONFIGS["lite0-base"],
                "googlenet": CONFIGS["googlenet-base"]}


def ocnn_config(backbone: str = "efficientnet-lite0", input_size: tuple[int, int] | None = None,
                w: int | None = None, d: int | None = None, rows: int = 1,
                variant: str = "clcr") -> ModelConfig:
    """The backbone's base configuration with these settings changed (None: keep its own),
    checked (`check_shape`, ValueError) before any network is built."""
    base = BASE_CONFIGS[backbone]
    config = dataclasses.replace(base, variant=variant,
                                 input_size=tuple(input_size or base.input_size),
                                 w=w or base.w, d=d or base.d, rows=rows)
    check_shape(config, config.output_stride)  # the CPU configs all set their stride
    return config


def train_ocnn(
    variant: str,
    data_dir: Path,
    out: Path,
    command: str,
    config: TrainConfig,
    model_config: ModelConfig | None = None,
    fp16: bool = True,
    recipe: str = "",
    on_step: Callable[[int, float], None] | None = None,
) -> OCNNCard:
    """Train a variant (on ``model_config``, the Lite0 base if None) on a world training
    set, calibrate metres, save the checkpoint.

    Progress and resume state live beside ``out``: ``OUT.log.jsonl`` and ``OUT.state.pt``.
    """
    out = Path(out).with_suffix(".safetensors")
    out.parent.mkdir(parents=True, exist_ok=True)
    model_config = dataclasses.replace(model_config or ocnn_config(), variant=variant)
    model = OCNN(model_config, pretrained=True)
    data = load_training_set(data_dir, model.config.input_size)
    summary = train(
        model,
        data,
        config,
        state_path=out.with_suffix(".state.pt"),
        log_path=out.with_suffix(".log.jsonl"),
        on_step=on_step,
    )
    rng = np.random.default_rng(config.seed)
    pick = rng.choice(len(data), size=min(CALIBRATION_SAMPLES, len(data)), replace=False)
    calibration = fit_distance_calibration(
        embed(model, data.images[pick]), data.rooms[pick], data.positions[pick],
        roll=model.switches.roll, places=data.places[pick],
    )
    return save_checkpoint(
        model,
        out,
        command=command,
        recipe=recipe,
        data_fingerprint=data.fingerprint,
        iterations=summary["iterations"],
        final_loss=summary["final_loss"],
        calibration=calibration,
        fp16=fp16,
    )
