"""`ocnn train disloc-vocabulary`: learn DisLoc's visual vocabulary from the training scenes."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ocnn_cli.commands.common import fail, progress_bar, user_errors


def disloc_vocabulary(
    out: Path | None = typer.Option(
        None, help="Output .npz.", show_default="the shipped models/weights/disloc-vocabulary.npz"
    ),
    words: int = typer.Option(4096, help="Visual words (k-means clusters)."),
    poses_per_scene: int = typer.Option(40, help="Random poses rendered a training scene."),
    nfov_size: int = typer.Option(128, help="Side of the four NFoV views, pixels."),
    kmeans_sample: int = typer.Option(100_000, help="Descriptors k-means sees."),
    iterations: int = typer.Option(12, help="k-means iterations."),
    seed: int = typer.Option(0),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Render NFoV views of the training scenes, learn the vocabulary and Hamming embedding,
    save them (the shipped file was built with the defaults, on one thread: `ocnn --threads
    1 train disloc-vocabulary`)."""
    import cv2
    import faiss
    import torch

    from ocnn_cli.lab.disloc_vocabulary import SHIPPED, VocabularyConfig, build_vocabulary

    config = VocabularyConfig(words=words, poses_per_scene=poses_per_scene, nfov_size=nfov_size,
                              kmeans_sample=kmeans_sample, iterations=iterations, seed=seed)
    if min(words, poses_per_scene, kmeans_sample, iterations) < 1 or nfov_size < 16:
        fail("--words, --poses-per-scene, --kmeans-sample and --iterations must be at least 1, "
             "--nfov-size at least 16")
    threads = torch.get_num_threads()  # `ocnn --threads N`: the whole process's count
    cv2.setNumThreads(threads)
    faiss.omp_set_num_threads(threads)
    with user_errors(), progress_bar("rendering training scenes", 1, quiet) as update:
        summary = build_vocabulary(out or SHIPPED, config, progress=update)
    if not quiet:
        typer.echo(json.dumps(summary, indent=1))
