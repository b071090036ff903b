"""`ocnn train posenet`: train the PoseNet baseline on one map's exemplars.

Defaults are the settings the bench's `posenet` method uses, so a model trained here with
them is the one the bench would train (its card records the same command line).
"""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from ocnn_cli.commands.common import fail, progress_bar, user_errors
from ocnn_cli.lab.posenet_maps import exemplar_views, posenet_command, train_map_posenet
from ocnn_cli.models.posenet import PoseNetConfig

console = Console(highlight=False)
DEFAULT = PoseNetConfig()


def posenet(
    map_data: Path = typer.Option(
        ..., "--map-data", help="A mapping folder: panoramas + poses.csv."
    ),
    out: Path = typer.Option(..., help="Checkpoint path (.safetensors; a .json card beside it)."),
    iterations: int = typer.Option(DEFAULT.iterations, help="Training steps."),
    batch: int = typer.Option(DEFAULT.batch, help="Views a step."),
    lr: float = typer.Option(DEFAULT.lr, help="Peak learning rate (warm-up, then cosine decay)."),
    nfov_size: int = typer.Option(DEFAULT.nfov_size, help="Side of the square 90-degree views."),
    seed: int = typer.Option(DEFAULT.seed, help="Seed of the initial weights and batches."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar and no summary."),
) -> None:
    """Train PoseNet (pose regression from NFoV views) on a map and save a checkpoint."""
    config = PoseNetConfig(
        iterations=iterations, batch=batch, lr=lr, nfov_size=nfov_size, seed=seed
    )
    try:
        config.validate()  # the settings' ranges: one rule, the library's
    except ValueError as exc:
        fail(f"invalid settings: {exc}")
    if not map_data.is_dir():
        fail(f"--map-data {map_data}: no such folder")
    if not (map_data / "poses.csv").exists():
        fail(f"--map-data {map_data}: no poses.csv (a mapping folder: panoramas + poses.csv)")
    command = posenet_command(map_data, out, config)
    with user_errors():
        data = exemplar_views(map_data, nfov_size)
        if len(data.names) < 2:
            fail(f"--map-data {map_data}: PoseNet needs at least two exemplars")
        with progress_bar("training posenet", iterations, quiet) as update:
            _, card = train_map_posenet(
                map_data, out, config, command,
                on_step=lambda step, loss: update(step, iterations), data=data,
            )
    if not quiet:
        summary = card.summary
        console.print(
            f"saved {Path(out).with_suffix('.safetensors')} (posenet, {len(data.names)} "
            f"exemplars x 4 views, {summary['iterations']} iterations in "
            f"{summary['seconds']:.0f} s, final loss {summary['final_loss']:.3f})"
        )
