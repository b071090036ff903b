"""Learn the DisLoc visual vocabulary and Hamming embedding from the training scenes.

    .venv/bin/python benchmarks/disloc_vocabulary.py            # writes the shipped file
    .venv/bin/python benchmarks/disloc_vocabulary.py --words 1024 --out /tmp/v.npz

Renders the four NFoV views at random free poses of every training scene (random yaw and
query-time look, so the words see the lighting changes queries have), takes their RootSIFT
descriptors, runs FAISS k-means on a sample, and learns the per-word medians of the
Hamming embedding on all of them. Evaluation scenes are never rendered.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import faiss
import numpy as np
import torch

from models.disloc import learn_vocabulary, popcount, sift_descriptors
from ocnn_cli.world.render import Appearance, render_nfov
from ocnn_cli.world.scenes import TRAIN_SCENES, load_scene

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "models" / "weights" / "disloc-vocabulary.npz"
BATCH = 16  # poses rendered at once


def training_descriptors(poses_per_scene: int, size: int, seed: int) -> np.ndarray:
    """RootSIFT descriptors of the NFoV views of random poses in every training scene."""
    rng = np.random.default_rng(seed)
    out = []
    for scene_id in TRAIN_SCENES:
        scene = load_scene(scene_id)
        xy = scene.sample_free(rng, poses_per_scene)
        poses = np.c_[xy, rng.uniform(0, 360, len(xy))]
        for start in range(0, len(poses), BATCH):
            batch = poses[start:start + BATCH]
            looks = [Appearance.random(rng) for _ in batch]
            views = render_nfov(scene, batch, size, looks)
            out += [sift_descriptors(v) for v in views.reshape(-1, size, size, 3)]
        print(f"{scene_id}: {sum(len(d) for d in out)} descriptors so far", flush=True)
    return np.concatenate(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--words", type=int, default=4096)
    parser.add_argument("--poses-per-scene", type=int, default=40)
    parser.add_argument("--size", type=int, default=128, help="NFoV side in pixels")
    parser.add_argument("--sample", type=int, default=100_000,
                        help="descriptors k-means sees (all of them learn the medians)")
    parser.add_argument("--iterations", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    faiss.omp_set_num_threads(args.threads)

    start = time.perf_counter()
    descriptors = training_descriptors(args.poses_per_scene, args.size, args.seed)
    rendered = time.perf_counter()
    info = {"scenes": list(TRAIN_SCENES), "poses_per_scene": args.poses_per_scene,
            "nfov_size": args.size, "descriptors": len(descriptors),
            "kmeans_sample": min(args.sample, len(descriptors)), "iterations": args.iterations,
            "seed": args.seed, "descriptor": "RootSIFT"}
    vocab = learn_vocabulary(descriptors, args.words, args.iterations, args.seed, args.sample,
                             info)
    learnt = time.perf_counter()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    vocab.save(args.out)
    words = vocab.assign(descriptors)
    bits = popcount(vocab.embed(descriptors, words)).mean() / 64
    print(json.dumps({**info, "out": str(args.out), "bytes": args.out.stat().st_size,
                      "render_sift_s": round(rendered - start, 1),
                      "learn_s": round(learnt - rendered, 1), "mean_bit_rate": round(bits, 4),
                      "empty_words": int(args.words - len(np.unique(words)))}, indent=1))


if __name__ == "__main__":
    main()
