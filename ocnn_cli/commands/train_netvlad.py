"""`ocnn train netvlad`: train the NetVLAD baseline on a world training set."""

from __future__ import annotations

import shlex
from pathlib import Path

import typer
from rich.console import Console

from models.netvlad_training import NetVLADTrainConfig, train_netvlad
from ocnn_cli.commands.common import fail, progress_bar, user_errors

console = Console(highlight=False)
DEFAULTS = NetVLADTrainConfig()  # the shipped models/weights/netvlad was trained with these


def netvlad(
    data: Path = typer.Option(..., help="World training set (ocnn world generate --split train)."),
    out: Path = typer.Option(..., help="Checkpoint path (.safetensors; a .json card beside it)."),
    iterations: int = typer.Option(DEFAULTS.iterations, help="Training steps."),
    queries_per_batch: int = typer.Option(
        DEFAULTS.queries_per_batch,
        help=f"Queries a step, each with 1 positive and {DEFAULTS.negatives} hard negatives.",
    ),
    lr: float = typer.Option(DEFAULTS.lr, help="AdamW learning rate (constant)."),
    clusters: int = typer.Option(DEFAULTS.clusters, help="NetVLAD clusters K."),
    seed: int = typer.Option(DEFAULTS.seed),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Train NetVLAD (triplet ranking loss, positional hard-negative mining); resumable."""
    if iterations < 1:
        fail(f"--iterations {iterations}: must be at least 1")
    if queries_per_batch < 1:
        fail(f"--queries-per-batch {queries_per_batch}: must be at least 1")
    if not lr > 0:
        fail(f"--lr {lr}: must be positive")
    if clusters < 2:
        fail(f"--clusters {clusters}: must be at least 2")
    if not (data / "poses.csv").exists():
        fail(f"{data}: no poses.csv (make one with `ocnn world generate DIR --split train`)")
    config = NetVLADTrainConfig(
        iterations=iterations,
        queries_per_batch=queries_per_batch,
        lr=lr,
        clusters=clusters,
        seed=seed,
    )
    # The full command with every setting spelled out, so the card reproduces the run.
    command = shlex.join(
        ["ocnn", "train", "netvlad", "--data", str(data), "--out", str(out),
         "--iterations", str(iterations), "--queries-per-batch", str(queries_per_batch),
         "--lr", str(lr), "--clusters", str(clusters), "--seed", str(seed)]
    )
    with user_errors(), progress_bar("training netvlad", iterations, quiet) as update:
        try:
            card = train_netvlad(
                data,
                out,
                command=command,
                config=config,
                on_step=lambda step, loss: update(step, iterations),
            )
        except ValueError as exc:  # a training set the mining cannot use
            fail(" ".join(str(exc).split()))
    if not quiet:
        console.print(
            f"saved {Path(out).with_suffix('.safetensors')} (netvlad, K={clusters}, "
            f"{card.iterations} iterations, final loss {card.final_loss:.4f})"
        )
