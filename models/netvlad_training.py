"""Training the NetVLAD baseline: positional mining, hard negatives, triplet ranking loss.

The paper's weak supervision (Arandjelovic et al., Sec. 4) adapted to the virtual world:

- potential positives of a query: samples of the same scene within POSITIVE_RADIUS metres
  (the evaluation's largest tolerance); the positive used is the one nearest the query in
  feature space (the paper's min over positives);
- negatives: samples of the same scene farther than NEGATIVE_RADIUS, or of any other scene
  (positions are only comparable within a scene); between the two radii nothing is used;
- hard negatives: a descriptor cache of the whole training set, recomputed every
  `cache_every` steps (pytorch-NetVlad recomputes it per epoch); for each query a random
  pool of `negative_pool` negatives, of which the `negatives` nearest in the cache are used;
- loss: sum over the negatives of max(0, d^2(q, p) + m - d^2(q, n)), m = 0.1, mean over
  queries (`models.netvlad.triplet_loss`);
- centroids: spherical k-means (FAISS) on backbone features of `kmeans_images` random
  training images, conv weights alpha * c_k (`NetVLAD.init_from_clusters`);
- every image of a tuple is rolled by a random number of columns (a turned camera).

Batch norm stays in eval mode (ImageNet statistics, trainable affine): a batch is a few
queries' tuples, far from i.i.d., and the cache is computed in eval mode too.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from ocnn_cli.models.netvlad import (
    MARGIN,
    NETVLAD_DEFAULT,
    NetVLADCard,
    NetVLADConfig,
    NetVLADModel,
    triplet_loss,
)
from ocnn_cli.models.training import TrainingSet, augment_rolls, load_training_set, to_tensor
from ocnn_cli.models.training_loop import Loop, TrainingLog, adamw
from ocnn_cli.models.training_loop import run as run_loop
from ocnn_cli.models.zoo import save_checkpoint
from torch import nn

POSITIVE_RADIUS = 1.0  # metres: potential positives (the evaluation's largest tolerance)
NEGATIVE_RADIUS = 3.0  # metres: same-scene negatives lie beyond this


@dataclass
class NetVLADTrainConfig:
    """The training settings (the defaults trained the shipped models/weights/netvlad)."""

    iterations: int = 500
    queries_per_batch: int = 4
    negatives: int = 10  # hard negatives a query (the paper's 10)
    negative_pool: int = 1000  # random negatives a query to mine them from
    lr: float = 1e-4
    weight_decay: float = 1e-4
    margin: float = MARGIN
    positive_radius: float = POSITIVE_RADIUS
    negative_radius: float = NEGATIVE_RADIUS
    clusters: int = 64
    cache_every: int = 250  # steps between recomputations of the descriptor cache
    kmeans_images: int = 500
    kmeans_per_image: int = 100  # local descriptors sampled per image for k-means
    seed: int = 0
    checkpoint_every_s: float = 180.0
    batch_size: int = 64  # images per forward pass when computing the cache

    def validate(self) -> None:
        """ValueError naming the first setting out of its range."""
        for name in ("iterations", "queries_per_batch", "negatives", "cache_every",
                     "kmeans_images", "kmeans_per_image", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.clusters < 2:
            raise ValueError(f"clusters must be at least 2, got {self.clusters}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.negative_pool < self.negatives:
            raise ValueError(f"negative_pool {self.negative_pool} < negatives {self.negatives}")


class Mining:
    """Positional positives and negatives over a training set (scene-local positions)."""

    def __init__(
        self,
        scenes: np.ndarray,
        positions: np.ndarray,
        positive_radius: float = POSITIVE_RADIUS,
        negative_radius: float = NEGATIVE_RADIUS,
    ) -> None:
        if negative_radius < positive_radius:
            raise ValueError("the negative radius must not be below the positive radius")
        _, self.scene_ids = np.unique(np.asarray(scenes), return_inverse=True)
        self.positions = np.asarray(positions, np.float64)
        self.negative_radius = negative_radius
        self.positives: list[np.ndarray] = [np.zeros(0, np.int64)] * len(self.positions)
        for scene in np.unique(self.scene_ids):
            index = np.flatnonzero(self.scene_ids == scene)
            xy = self.positions[index]
            near = np.linalg.norm(xy[:, None] - xy[None], axis=2) <= positive_radius
            np.fill_diagonal(near, False)
            for row, i in enumerate(index):
                self.positives[i] = index[near[row]]
        self.queries = np.asarray([i for i, p in enumerate(self.positives) if len(p)], np.int64)
        if not len(self.queries):
            raise ValueError(f"no sample has another within {positive_radius} m of it")

    def negatives(self, query: int) -> np.ndarray:
        """Other scenes, or the same scene beyond the negative radius."""
        far = np.linalg.norm(self.positions - self.positions[query], axis=1)
        other = self.scene_ids != self.scene_ids[query]
        return np.flatnonzero(other | (far > self.negative_radius))


def _train_with_frozen_bn(model: nn.Module) -> None:
    """Training mode, batch norms kept in eval mode (see the module docstring)."""
    model.train()
    _eval_bn(model)


def _eval_bn(model: nn.Module) -> None:
    for module in model.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.eval()


@torch.no_grad()
def embed_images(model: NetVLADModel, images: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """(N, K*D) float32 descriptors for uint8 images already at the model's input size."""
    was_training = model.training
    model.eval()
    out = [
        model(to_tensor(images[i : i + batch_size])).numpy()
        for i in range(0, len(images), batch_size)
    ]
    model.train(was_training)
    if was_training:
        _eval_bn(model)
    return np.concatenate(out).astype(np.float32)


@torch.no_grad()
def kmeans_init(
    model: NetVLADModel, data: TrainingSet, config: NetVLADTrainConfig, rng: np.random.Generator
) -> dict:
    """Spherical FAISS k-means on normalised backbone features; initialise the layer."""
    import faiss

    model.eval()
    pick = rng.choice(len(data), size=min(config.kmeans_images, len(data)), replace=False)
    samples = []
    for i in range(0, len(pick), config.batch_size):
        features = model.features(to_tensor(data.images[np.sort(pick[i : i + config.batch_size])]))
        local = nn.functional.normalize(features, dim=1).flatten(2).transpose(1, 2).numpy()
        for image in local:  # (positions, D)
            take = rng.choice(len(image), size=min(config.kmeans_per_image, len(image)),
                              replace=False)
            samples.append(image[take])
    descriptors = np.ascontiguousarray(np.concatenate(samples), np.float32)
    kmeans = faiss.Kmeans(
        descriptors.shape[1], model.pool.clusters, niter=100, spherical=True,
        seed=int(config.seed) + 1234, verbose=False,
    )
    kmeans.train(descriptors)
    alpha = model.pool.init_from_clusters(kmeans.centroids, descriptors)
    return {"kmeans_descriptors": len(descriptors), "alpha": alpha}


def mine(
    cache: np.ndarray,
    mining: Mining,
    queries: np.ndarray,
    config: NetVLADTrainConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """(Q, 2 + J) tuples [query, best positive, J hardest negatives] from the cache."""
    tuples = []
    for q in queries:
        positives = mining.positives[q]
        d_pos = ((cache[positives] - cache[q]) ** 2).sum(axis=1)
        negatives = mining.negatives(q)
        pool = rng.choice(negatives, size=min(config.negative_pool, len(negatives)),
                          replace=False)
        d_neg = ((cache[pool] - cache[q]) ** 2).sum(axis=1)
        hardest = pool[np.argsort(d_neg, kind="stable")[: config.negatives]]
        if len(hardest) < config.negatives:
            raise ValueError(f"sample {q} has only {len(hardest)} negatives")
        tuples.append([q, positives[int(np.argmin(d_pos))], *hardest])
    return np.asarray(tuples, np.int64)


def train_netvlad(
    data_dir: Path,
    out: Path,
    command: str,
    config: NetVLADTrainConfig,
    on_step: Callable[[int, float], None] | None = None,
    model_config: NetVLADConfig | None = None,
    pretrained: bool = True,
    fp16: bool = True,
    recipe: str = "",
) -> NetVLADCard:
    """Train NetVLAD on a world training set and save OUT.safetensors + OUT.json.

    Resumable: ``OUT.state.pt`` (plain tensors and dicts) is written every
    ``checkpoint_every_s`` seconds and at the end; ``OUT.log.jsonl`` gets a line a step.
    """
    config.validate()
    out = Path(out).with_suffix(".safetensors")
    out.parent.mkdir(parents=True, exist_ok=True)
    state_path, log_path = out.with_suffix(".state.pt"), out.with_suffix(".log.jsonl")
    torch.manual_seed(config.seed)
    model_config = model_config or dataclasses.replace(NETVLAD_DEFAULT, clusters=config.clusters)
    model = NetVLADModel(model_config, pretrained=pretrained)
    data = load_training_set(data_dir, model.config.input_size)
    mining = Mining(data.scenes, data.positions, config.positive_radius, config.negative_radius)
    rng = np.random.default_rng(config.seed)  # queries and negative pools
    aug_rng = np.random.default_rng(config.seed + 1)  # rolls
    optimizer = adamw(model, config.lr, config.weight_decay)
    run: dict = {"info": {}, "cache": None}  # k-means facts; the hard-negative cache
    log = TrainingLog(log_path)

    def loss(step: int) -> torch.Tensor:
        if step % config.cache_every == 0 or run["cache"] is None:
            run["cache"] = embed_images(model, data.images, config.batch_size)
            log.write(event="cache", step=step)
        queries = rng.choice(mining.queries, size=config.queries_per_batch, replace=False)
        tuples = mine(run["cache"], mining, queries, config, rng)
        index = tuples.reshape(-1)
        images, _ = augment_rolls(data.images[index], data.yaws[index], aug_rng)
        z = model(to_tensor(images)).view(len(tuples), tuples.shape[1], -1)
        return triplet_loss(z[:, 0], z[:, 1], z[:, 2:], config.margin)

    def restore(state: dict) -> None:
        run["info"], run["cache"] = json.loads(state["info"]), state["cache"].numpy()

    loop = Loop(
        model, optimizer, loss, generators={"rng": rng, "aug_rng": aug_rng},
        extra_state=lambda: {"info": json.dumps(run["info"]),
                             "cache": torch.from_numpy(run["cache"])},
        restore_extra=restore, train_mode=_train_with_frozen_bn,
    )
    with log:
        if not state_path.exists():
            run["info"] = kmeans_init(model, data, config, np.random.default_rng(config.seed + 2))
            log.write(event="kmeans", **run["info"])
        summary = run_loop(loop, config.iterations, state_path, log, config.checkpoint_every_s,
                           on_step)
    training = {
        **{k: v for k, v in dataclasses.asdict(config).items() if k != "checkpoint_every_s"},
        **run["info"],
        "seconds": summary["seconds"],
        "threads": torch.get_num_threads(),
    }
    return save_checkpoint(
        model,
        out,
        command=command,
        recipe=recipe,
        data_fingerprint=data.fingerprint,
        iterations=config.iterations,
        final_loss=summary["final_loss"],
        training=training,
        fp16=fp16,
    )
