"""`ocnn train netvlad`: train the NetVLAD baseline on a world training set."""

from __future__ import annotations

import dataclasses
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
    seed: int = typer.Option(DEFAULTS.seed, help="Seed of the initial weights and batches."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar and no summary."),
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
    run_netvlad(data, out, config, command_line(["train", "netvlad"], parsed_settings(ctx)),
                quiet)


def run_netvlad(data: Path, out: Path, config: NetVLADTrainConfig, command: str,
                quiet: bool) -> None:
    """Train and save; the card names the recipe when only the seed differs from it."""
    if not (data / "poses.csv").exists():
        fail(f"{data}: no poses.csv (make one with `ocnn world generate DIR --split train`)")
    same = dataclasses.replace(config, seed=RECIPE.config.seed) == RECIPE.config
    with user_errors(), progress_bar("training netvlad", config.iterations, quiet) as update:
        try:
            card = train_netvlad(
                data,
                out,
                command=command,
                config=config,
                recipe=RECIPE.name if same else "",
                on_step=lambda step, loss: update(step, config.iterations),
            )
        except ValueError as exc:  # a training set the mining cannot use
            fail(" ".join(str(exc).split()))
    if not quiet:
        console.print(
            f"saved {Path(out).with_suffix('.safetensors')} and its .onnx (netvlad, "
            f"K={config.clusters}, {card.iterations} iterations, final loss "
            f"{card.final_loss:.4f})"
        )
