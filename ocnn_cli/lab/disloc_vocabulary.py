"""Learn the DisLoc visual vocabulary and Hamming embedding from the training scenes.

`ocnn train disloc-vocabulary` (defaults: the shipped models/weights/disloc-vocabulary.npz).
Renders the four NFoV views at random free poses of every training scene (random yaw and
query-time look, so the words see the lighting changes queries have), takes their RootSIFT
descriptors, runs FAISS k-means on a sample, and learns the per-word medians of the
Hamming embedding on all of them (models/disloc.py). Evaluation scenes are never rendered.
It lives in ocnn_cli/ because it renders the world (models/ never imports ocnn_cli).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ocnn_cli.lab.world.render import Appearance, render_nfov
from ocnn_cli.lab.world.scenes import TRAIN_SCENES, load_scene
from ocnn_cli.models.disloc import learn_vocabulary, popcount, sift_descriptors
from ocnn_cli.models.zoo import WEIGHTS_DIR

SHIPPED = WEIGHTS_DIR / "disloc-vocabulary.npz"
BATCH = 16  # poses rendered at once


@dataclass(frozen=True)
class VocabularyConfig:
    """The settings of the shipped vocabulary."""

    words: int = 4096
    poses_per_scene: int = 40
    nfov_size: int = 128  # NFoV side in pixels
    kmeans_sample: int = 100_000  # descriptors k-means sees (all of them learn the medians)
    iterations: int = 12
    seed: int = 0


def training_descriptors(config: VocabularyConfig,
                         progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """RootSIFT descriptors of the NFoV views of random poses in every training scene."""
    rng = np.random.default_rng(config.seed)
    size = config.nfov_size
    out = []
    for done, scene_id in enumerate(TRAIN_SCENES, start=1):
        scene = load_scene(scene_id)
        xy = scene.sample_free(rng, config.poses_per_scene)
        poses = np.c_[xy, rng.uniform(0, 360, len(xy))]
        for start in range(0, len(poses), BATCH):
            batch = poses[start:start + BATCH]
            looks = [Appearance.random(rng) for _ in batch]
            views = render_nfov(scene, batch, size, looks)
            out += [sift_descriptors(v) for v in views.reshape(-1, size, size, 3)]
        if progress is not None:
            progress(done, len(TRAIN_SCENES))
    return np.concatenate(out)


def build_vocabulary(out: Path, config: VocabularyConfig = VocabularyConfig(),
                     progress: Callable[[int, int], None] | None = None) -> dict:
    """Learn the vocabulary, save it at ``out`` (.npz); return what was done and measured."""
    start = time.perf_counter()
    descriptors = training_descriptors(config, progress)
    rendered = time.perf_counter()
    info = {"scenes": list(TRAIN_SCENES), "poses_per_scene": config.poses_per_scene,
            "nfov_size": config.nfov_size, "descriptors": len(descriptors),
            "kmeans_sample": min(config.kmeans_sample, len(descriptors)),
            "iterations": config.iterations, "seed": config.seed, "descriptor": "RootSIFT"}
    vocab = learn_vocabulary(descriptors, config.words, config.iterations, config.seed,
                             config.kmeans_sample, info)
    learnt = time.perf_counter()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    vocab.save(out)
    words = vocab.assign(descriptors)
    bits = popcount(vocab.embed(descriptors, words)).mean() / 64
    return {**info, "settings": asdict(config), "out": str(out), "bytes": out.stat().st_size,
            "render_sift_s": round(rendered - start, 1), "learn_s": round(learnt - rendered, 1),
            "mean_bit_rate": round(float(bits), 4),
            "empty_words": int(config.words - len(np.unique(words)))}
