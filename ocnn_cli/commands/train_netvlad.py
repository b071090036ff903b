"""`ocnn train netvlad`: train the NetVLAD baseline on a world training set."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from ocnn_cli.commands.common import fail, progress_bar, user_errors
from ocnn_cli.lab.command_line import command_line, parsed_settings
from ocnn_cli.models.netvlad_training import NetVLADTrainConfig, train_netvlad
from ocnn_cli.models.recipes import RECIPES

console = Console(highlight=False)
RECIPE = RECIPES["netvlad"]  # the shipped models/weights/netvlad's
DEFAULTS = RECIPE.config


def netvlad(
    ctx: typer.Context,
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
    config = NetVLADTrainConfig(
        iterations=iterations,
        queries_per_batch=queries_per_batch,
        lr=lr,
        clusters=clusters,
        seed=seed,
    )
    try:
        config.validate()  # the settings' ranges: one rule, the library's
    except ValueError as exc:
        fail(f"invalid settings: {exc}")
    if not (data / "poses.csv").exists():
        fail(f"{data}: no poses.csv (make one with `ocnn world generate DIR --split train`)")
    command = command_line(["train", "netvlad"], parsed_settings(ctx))
    with user_errors(), progress_bar("training netvlad", iterations, quiet) as update:
        try:
            card = train_netvlad(
                data,
                out,
                command=command,
                config=config,
                recipe=RECIPE.name if config == RECIPE.config else "",
                on_step=lambda step, loss: update(step, iterations),
            )
        except ValueError as exc:  # a training set the mining cannot use
            fail(" ".join(str(exc).split()))
    if not quiet:
        console.print(
            f"saved {Path(out).with_suffix('.safetensors')} and its .onnx (netvlad, K={clusters}, "
            f"{card.iterations} iterations, final loss {card.final_loss:.4f})"
        )
