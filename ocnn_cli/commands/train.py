"""`ocnn train`: train an O-CNN variant on a world training set; `ocnn train netvlad|posenet`
train the learnt baselines (their commands live beside this one)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from models.ocnn import BACKBONES, VARIANTS
from models.training import TrainConfig, train_ocnn
from ocnn_cli.command_line import command_line, parsed_settings
from ocnn_cli.commands.common import fail, parse_size, progress_bar, user_errors

console = Console(highlight=False)
ROOMS_PER_BATCH, SAMPLES_PER_PLACE = 4, 2

app = typer.Typer(
    help="Train O-CNN (`ocnn train --variant clcr --data DIR --out PATH`) or a baseline.",
    add_completion=False,
)


@app.callback(invoke_without_command=True)
def train(
    ctx: typer.Context,
    variant: str = typer.Option("clcr", help=f"One of {', '.join(VARIANTS)}."),
    data: Path | None = typer.Option(
        None, help="World training set (ocnn world generate --split train). Required."
    ),
    out: Path | None = typer.Option(
        None, help="Checkpoint path (.safetensors; a .json card beside it). Required."
    ),
    iterations: int = typer.Option(3000, min=1),
    batch: int = typer.Option(32, help="Batch size: 4 rooms x (batch/8) places x 2 samples."),
    lr: float = typer.Option(3e-4, help="Peak learning rate (one-cycle schedule)."),
    size: str | None = typer.Option(None, help="Model input HxW [default: the CPU default]."),
    backbone: str = typer.Option("efficientnet-lite0", help=f"One of {', '.join(BACKBONES)}."),
    distance_scale: float = typer.Option(
        8.0, help="Descriptor scale inside the loss (unit-norm distances lie in [0, 2])."
    ),
    positive_radius: float = typer.Option(
        1.0, min=0.0, help="Continuous loss: same-room pairs closer than this (m) are positives."
    ),
    seed: int = typer.Option(0),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Train an O-CNN variant, calibrate feature distance to metres, save a checkpoint
    (resumable). `ocnn train netvlad --help` and `ocnn train posenet --help` for the baselines."""
    if ctx.invoked_subcommand is not None:
        return
    if data is None or out is None:
        fail("ocnn train: --data and --out are required (or name a baseline: netvlad, posenet)")
    if variant not in VARIANTS:
        fail(f"--variant {variant!r}: choose from {', '.join(VARIANTS)}")
    if backbone not in BACKBONES:
        fail(f"--backbone {backbone!r}: choose from {', '.join(BACKBONES)}")
    per_room = ROOMS_PER_BATCH * SAMPLES_PER_PLACE
    if batch % per_room or batch < 2 * per_room:
        fail(f"--batch {batch}: must be a multiple of {per_room} and at least {2 * per_room}")
    if not (data / "poses.csv").exists():
        fail(f"{data}: no poses.csv (make one with `ocnn world generate DIR --split train`)")
    config = TrainConfig(
        iterations=iterations,
        lr=lr,
        rooms_per_batch=ROOMS_PER_BATCH,
        places_per_room=batch // per_room,
        samples_per_place=SAMPLES_PER_PLACE,
        distance_scale=distance_scale,
        positive_radius=positive_radius,
        seed=seed,
    )
    command = command_line(["train"], parsed_settings(ctx))
    with user_errors(), progress_bar(f"training {variant}", iterations, quiet) as update:
        card = train_ocnn(
            variant,
            data,
            out,
            command=command,
            config=config,
            backbone=backbone,
            input_size=parse_size(size) if size else None,
            on_step=lambda step, loss: update(step, iterations),
        )
    if not quiet:
        console.print(
            f"saved {Path(out).with_suffix('.safetensors')} (variant {variant}, "
            f"{card.iterations} iterations, final loss {card.final_loss:.4f})"
        )


def _mount_baselines() -> None:
    from ocnn_cli.commands.train_netvlad import netvlad
    from ocnn_cli.commands.train_openset import open_set
    from ocnn_cli.commands.train_posenet import posenet

    app.command("netvlad")(netvlad)
    app.command("posenet")(posenet)
    app.command("open-set")(open_set)


_mount_baselines()
