"""`ocnn train`: train an O-CNN variant on a world training set; `ocnn train netvlad|posenet`
train the learnt baselines (their commands live beside this one)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import typer
from rich.console import Console

from ocnn_cli.commands.common import fail, parse_size, progress_bar, user_errors
from ocnn_cli.lab.command_line import command_line, parsed_settings
from ocnn_cli.models.ocnn import BACKBONES, VARIANTS
from ocnn_cli.models.recipes import (
    DEFAULT_RECIPE,
    OCNN_RECIPES,
    OCNN_SETTINGS,
    RECIPES,
    TRAIN_DATA_COMMAND,
)
from ocnn_cli.models.training import TrainConfig, TrainingSetError, ocnn_config, train_ocnn

console = Console(highlight=False)
ROOMS_PER_BATCH = 4

app = typer.Typer(
    help="Train O-CNN (`ocnn train --recipe ocnn-clcr --out PATH`) or a baseline.",
    add_completion=False,
)


def _default_settings() -> dict:
    """The default recipe's settings, those it leaves to the backbone's base configuration
    (size, w) resolved, for the help texts."""
    recipe = OCNN_RECIPES[DEFAULT_RECIPE]
    base = ocnn_config(recipe.backbone, None, recipe.w, recipe.d, recipe.rows, recipe.variant)
    height, width = base.input_size
    return {**recipe.settings(), "size": f"{height}x{width}", "w": base.w, "data": recipe.data}


_DEFAULTS = _default_settings()


def _from_recipe(setting: str) -> str:
    """The default shown in --help for a recipe setting: the recipe's, and the default's."""
    return f"the recipe's; {DEFAULT_RECIPE}: {_DEFAULTS[setting]}"


@app.callback(invoke_without_command=True)
def train(
    ctx: typer.Context,
    recipe: str = typer.Option(
        DEFAULT_RECIPE,
        help=f"A named recipe: {', '.join(RECIPES)} (models/recipes.py); --seed S keeps it.",
    ),
    out: Path | None = typer.Option(
        None, help="Checkpoint path (.safetensors; a .json card beside it). Required."
    ),
    data: Path | None = typer.Option(
        None, help=f"World training set (`{TRAIN_DATA_COMMAND}`).",
        show_default=_from_recipe("data"),
    ),
    variant: str | None = typer.Option(None, help=f"One of {', '.join(VARIANTS)}.",
                                       show_default=_from_recipe("variant")),
    backbone: str | None = typer.Option(None, help=f"One of {', '.join(BACKBONES)}.",
                                        show_default=_from_recipe("backbone")),
    size: str | None = typer.Option(None, help="Model input HxW.",
                                    show_default=_from_recipe("size")),
    w: int | None = typer.Option(
        None, "--w", min=1, help="Descriptor columns (roll bins); the input width must be a "
        "multiple of w x stride.", show_default=_from_recipe("w"),
    ),
    d: int | None = typer.Option(None, "--d", min=1, help="Descriptor channels.",
                                 show_default=_from_recipe("d")),
    rows: int | None = typer.Option(
        None, "--rows", min=1, help="Bands of the feature map's height kept in the descriptor, "
        "each d / rows channels.", show_default=_from_recipe("rows"),
    ),
    iterations: int | None = typer.Option(None, min=1, help="Training steps.",
                                          show_default=_from_recipe("iterations")),
    batch: int | None = typer.Option(
        None, help="Batch size: 4 rooms x places x samples a place.",
        show_default=_from_recipe("batch"),
    ),
    samples_per_place: int | None = typer.Option(
        None, min=1, help="Samples of each place in a batch.",
        show_default=_from_recipe("samples_per_place"),
    ),
    lr: float | None = typer.Option(None, help="Peak one-cycle learning rate.",
                                    show_default=_from_recipe("lr")),
    distance_scale: float | None = typer.Option(
        None, help="Descriptor scale inside the loss (distances lie in \\[0, 2]).",
        show_default=_from_recipe("distance_scale"),
    ),
    positive_radius: float | None = typer.Option(
        None, min=0.0, help="Continuous loss: same-room pairs closer than this (m) are positives.",
        show_default=_from_recipe("positive_radius"),
    ),
    seed: int | None = typer.Option(None, help="Random seed.", show_default=_from_recipe("seed")),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar and no summary."),
) -> None:
    """Train an O-CNN recipe (or change its settings: a custom run), calibrate feature
    distance to metres, save a checkpoint (resumable). `ocnn train netvlad --help` and
    `ocnn train posenet --help` for the baselines."""
    if ctx.invoked_subcommand is not None:
        return
    if recipe not in RECIPES:
        fail(f"--recipe {recipe!r}: choose from {', '.join(RECIPES)}")
    if out is None:
        fail("ocnn train: --out is required (or name a baseline: netvlad, posenet)")
    given = {k: v for k, v in parsed_settings(ctx).items() if k in OCNN_SETTINGS and v is not None}
    if recipe not in OCNN_RECIPES:
        _netvlad_recipe(recipe, given, data, out, quiet)
        return
    chosen = OCNN_RECIPES[recipe]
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
    # Another seed is the same recipe (the card records it): the seed study's runs.
    custom = {**settings, "seed": chosen.seed} != chosen.settings()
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
            f"saved {Path(out).with_suffix('.safetensors')} and its .onnx ({recipe}"
            f"{' with changed settings' if custom else ''}, variant {settings['variant']}, "
            f"{card.iterations} iterations, final loss {card.final_loss:.4f})"
        )


def _netvlad_recipe(name: str, given: dict, data: Path | None, out: Path, quiet: bool) -> None:
    """`ocnn train --recipe netvlad [--seed S]`: the NetVLAD recipe (its other settings are
    `ocnn train netvlad`'s options)."""
    from ocnn_cli.commands.train_netvlad import run_netvlad

    other = sorted(set(given) - {"seed"})
    if other:
        fail(f"--recipe {name}: only --seed, --data and --out go with it (--"
             f"{other[0].replace('_', '-')} is an O-CNN setting; `ocnn train netvlad --help` "
             "lists NetVLAD's)")
    chosen = RECIPES[name]
    config = dataclasses.replace(chosen.config, seed=given.get("seed", chosen.config.seed))
    data = Path(chosen.data) if data is None else data
    command = command_line(["train"], {"recipe": name, "seed": config.seed, "data": data,
                                       "out": out})
    run_netvlad(data, out, config, command, quiet)


def _mount_baselines() -> None:
    from ocnn_cli.commands.train_disloc import disloc_vocabulary
    from ocnn_cli.commands.train_export import export
    from ocnn_cli.commands.train_netvlad import netvlad
    from ocnn_cli.commands.train_openset import open_set
    from ocnn_cli.commands.train_posenet import posenet

    app.command("netvlad")(netvlad)
    app.command("posenet")(posenet)
    app.command("disloc-vocabulary")(disloc_vocabulary)
    app.command("open-set")(open_set)
    app.command("export")(export)


_mount_baselines()
