"""`ocnn train`: train an O-CNN variant on a world training set; `ocnn train netvlad|posenet`
train the learnt baselines (their commands live beside this one)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from ocnn_cli.commands.common import fail, parse_size, progress_bar, user_errors
from ocnn_cli.lab.command_line import command_line, parsed_settings
from ocnn_cli.models.ocnn import BACKBONES, VARIANTS
from ocnn_cli.models.recipes import DEFAULT_RECIPE, OCNN_RECIPES, OCNN_SETTINGS, TRAIN_DATA_COMMAND
from ocnn_cli.models.training import TrainConfig, TrainingSetError, ocnn_config, train_ocnn

console = Console(highlight=False)
ROOMS_PER_BATCH = 4

app = typer.Typer(
    help="Train O-CNN (`ocnn train --recipe ocnn-clcr --out PATH`) or a baseline.",
    add_completion=False,
)
_FROM_RECIPE = "[default: the recipe's]"


@app.callback(invoke_without_command=True)
def train(
    ctx: typer.Context,
    recipe: str = typer.Option(
        DEFAULT_RECIPE, help=f"A named recipe: {', '.join(OCNN_RECIPES)} (models/recipes.py)."
    ),
    out: Path | None = typer.Option(
        None, help="Checkpoint path (.safetensors; a .json card beside it). Required."
    ),
    data: Path | None = typer.Option(
        None, help=f"World training set (`{TRAIN_DATA_COMMAND}`) {_FROM_RECIPE}."
    ),
    variant: str | None = typer.Option(None, help=f"One of {', '.join(VARIANTS)} {_FROM_RECIPE}."),
    backbone: str | None = typer.Option(
        None, help=f"One of {', '.join(BACKBONES)} {_FROM_RECIPE}."
    ),
    size: str | None = typer.Option(None, help="Model input HxW [default: the CPU default]."),
    w: int | None = typer.Option(
        None, "--w", min=1, help="Descriptor columns (roll bins); the input width must be a "
        "multiple of w x stride [default: the CPU default]."
    ),
    d: int | None = typer.Option(
        None, "--d", min=1, help="Descriptor channels [default: the CPU default]."
    ),
    rows: int | None = typer.Option(
        None, "--rows", min=1, help="Bands of the feature map's height kept in the descriptor, "
        f"each d / rows channels {_FROM_RECIPE}."
    ),
    iterations: int | None = typer.Option(None, min=1, help=f"Training steps {_FROM_RECIPE}."),
    batch: int | None = typer.Option(
        None, help=f"Batch size: 4 rooms x places x samples a place {_FROM_RECIPE}."
    ),
    samples_per_place: int | None = typer.Option(
        None, min=1, help=f"Samples of each place in a batch {_FROM_RECIPE}."
    ),
    lr: float | None = typer.Option(None, help=f"Peak one-cycle learning rate {_FROM_RECIPE}."),
    distance_scale: float | None = typer.Option(
        None, help=f"Descriptor scale inside the loss (distances lie in [0, 2]) {_FROM_RECIPE}."
    ),
    positive_radius: float | None = typer.Option(
        None, min=0.0,
        help=f"Continuous loss: same-room pairs closer than this (m) are positives {_FROM_RECIPE}.",
    ),
    seed: int | None = typer.Option(None, help=f"Random seed {_FROM_RECIPE}."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar and no summary."),
) -> None:
    """Train an O-CNN recipe (or change its settings: a custom run), calibrate feature
    distance to metres, save a checkpoint (resumable). `ocnn train netvlad --help` and
    `ocnn train posenet --help` for the baselines."""
    if ctx.invoked_subcommand is not None:
        return
    if recipe not in OCNN_RECIPES:
        fail(f"--recipe {recipe!r}: choose from {', '.join(OCNN_RECIPES)}")
    if out is None:
        fail("ocnn train: --out is required (or name a baseline: netvlad, posenet)")
    chosen = OCNN_RECIPES[recipe]
    given = {k: v for k, v in parsed_settings(ctx).items() if k in OCNN_SETTINGS and v is not None}
    settings = {**chosen.settings(), **given}
    data = Path(chosen.data) if data is None else data
    if settings["variant"] not in VARIANTS:
        fail(f"--variant {settings['variant']!r}: choose from {', '.join(VARIANTS)}")
    if settings["backbone"] not in BACKBONES:
        fail(f"--backbone {settings['backbone']!r}: choose from {', '.join(BACKBONES)}")
    per_room = ROOMS_PER_BATCH * settings["samples_per_place"]
    if settings["batch"] % per_room or settings["batch"] < 2 * per_room:
        fail(f"--batch {settings['batch']}: must be a multiple of {per_room} (4 rooms x "
             f"{settings['samples_per_place']} samples a place) and at least {2 * per_room}")
    input_size = parse_size(settings["size"]) if settings["size"] else None
    try:
        model_config = ocnn_config(settings["backbone"], input_size, settings["w"], settings["d"],
                                   settings["rows"])
    except ValueError as exc:
        fail(f"--size/--w/--d/--rows: {exc}")
    if not (data / "poses.csv").exists():
        fail(f"{data}: no poses.csv (make one with `ocnn world generate DIR --split train`)")
    config = TrainConfig(
        iterations=settings["iterations"],
        lr=settings["lr"],
        rooms_per_batch=ROOMS_PER_BATCH,
        places_per_room=settings["batch"] // per_room,
        samples_per_place=settings["samples_per_place"],
        distance_scale=settings["distance_scale"],
        positive_radius=settings["positive_radius"],
        seed=settings["seed"],
    )
    custom = settings != chosen.settings()
    command = command_line(["train"], {"recipe": recipe, **settings, "data": data, "out": out})
    total = config.iterations
    with user_errors(), progress_bar(f"training {recipe}", total, quiet) as update:
        try:
            card = train_ocnn(
                settings["variant"],
                data,
                out,
                command=command,
                config=config,
                model_config=model_config,
                recipe="" if custom else recipe,
                on_step=lambda step, loss: update(step, total),
            )
        except TrainingSetError as exc:
            fail(f"{exc}; generate a training set with at least 2 places a room "
                 f"(`ocnn world generate DIR --split train --places 2` or more)")
    if not quiet:
        console.print(
            f"saved {Path(out).with_suffix('.safetensors')} ({recipe}"
            f"{' with changed settings' if custom else ''}, variant {settings['variant']}, "
            f"{card.iterations} iterations, final loss {card.final_loss:.4f})"
        )


def _mount_baselines() -> None:
    from ocnn_cli.commands.train_disloc import disloc_vocabulary
    from ocnn_cli.commands.train_netvlad import netvlad
    from ocnn_cli.commands.train_openset import open_set
    from ocnn_cli.commands.train_posenet import posenet

    app.command("netvlad")(netvlad)
    app.command("posenet")(posenet)
    app.command("disloc-vocabulary")(disloc_vocabulary)
    app.command("open-set")(open_set)


_mount_baselines()
