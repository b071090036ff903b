"""`ocnn world ...`: list, render, generate and preview the virtual world."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from ocnn_cli.commands.common import fail, parse_size, progress_bar
from ocnn_cli.lab.world.protocol import (
    DENSE_SPACING,
    NFOV_SIZE,
    PANORAMA_SIZE,
    QUERIES_PER_ROOM,
    TestSplit,
)
from ocnn_cli.lab.world.scenes import (
    SCENE_IDS,
    TEST_SCENES,
    TRAIN_SCENES,
    TRAIN_SCENES_BEFORE_HOLDOUT,
    VALIDATION_SCENES,
    Scene,
    load_scene,
)

DEFAULT_SIZE = f"{PANORAMA_SIZE[0]}x{PANORAMA_SIZE[1]}"
# `world generate --split`: the scenes each split may render (val and train-maps: the test
# layout for validation and training scenes).
SPLIT_SCENES = {"train": TRAIN_SCENES, "train-before-holdout": TRAIN_SCENES_BEFORE_HOLDOUT,
                "val": VALIDATION_SCENES, "test": TEST_SCENES, "train-maps": TRAIN_SCENES}

app = typer.Typer(help="The virtual world: scenes, renders, datasets, previews.",
                  no_args_is_help=True)


def _scene(scene_id: str) -> Scene:
    try:
        return load_scene(scene_id)
    except ValueError as exc:
        fail(str(exc))


def _size(text: str) -> tuple[int, int]:
    try:
        return parse_size(text)
    except typer.BadParameter as exc:
        fail(f"--size {exc.message}")


@app.command("list")
def list_scenes() -> None:
    """The 15 scenes: id, kind, split, rooms and total floor area."""
    table = Table(title="ocnn virtual world")
    for column in ("scene", "kind", "split", "rooms", "area m²", "room kinds"):
        table.add_column(column, justify="right" if column in ("rooms", "area m²") else "left")
    for scene_id in SCENE_IDS:
        scene = load_scene(scene_id)
        kinds = ", ".join(sorted(r.name for r in scene.rooms))
        table.add_row(scene.id, scene.kind, scene.split, str(len(scene.rooms)),
                      f"{scene.total_area:.0f}", kinds)
    Console(soft_wrap=True).print(table)


@app.command()
def render(
    scene_id: str = typer.Argument(..., metavar="SCENE", help="Scene id, e.g. home-11."),
    out: Path = typer.Argument(..., help="Output PNG."),
    x: float = typer.Option(None, "--x", help="East, metres.", show_default="a free spot"),
    y: float = typer.Option(None, "--y", help="North, metres.", show_default="a free spot"),
    yaw: float = typer.Option(0.0, "--yaw", help="Heading in degrees, 0 = north, 90 = east."),
    size: str = typer.Option(None, "--size",
                             help="HxW panorama; with --nfov S or SxS.",
                             show_default=f"{DEFAULT_SIZE}; with --nfov 256"),
    nfov: bool = typer.Option(False, "--nfov",
                              help="Write the four 90-degree views (yaw+0/90/180/270) side by "
                                   "side instead of the panorama."),
) -> None:
    """Render one panorama (or its four NFoV views) at a pose."""
    from ocnn_cli.lab.world.render import render_nfov, render_panoramas

    scene = _scene(scene_id)
    if x is None or y is None:
        spot = scene.sample_free(np.random.default_rng(0), 1, room=0)[0]
        x = spot[0] if x is None else x
        y = spot[1] if y is None else y
    if scene.room_at([[x, y]])[0] < 0:
        fail(f"({x}, {y}) is not inside any room of {scene.id} (see `ocnn world preview`)")
    pose = np.array([[x, y, yaw]])
    if nfov:
        text = size or "256"
        h, w = _size(text if "x" in text.lower() else f"{text}x{text}")
        if h != w:
            fail(f"--size {text!r}: NFoV views are square (S or SxS)")
        image = np.concatenate(list(render_nfov(scene, pose, h)[0]), axis=1)
    else:
        h, w = _size(size or DEFAULT_SIZE)
        if w != 2 * h:
            fail(f"--size {size!r}: a panorama is H x 2H, e.g. {DEFAULT_SIZE}")
        image = render_panoramas(scene, pose, (h, w))[0]
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        fail(f"cannot write {out} (is it a .png path?)")
    typer.echo(f"{out}: {image.shape[1]}x{image.shape[0]} {scene.id} x={x:.2f} y={y:.2f} "
               f"yaw={yaw:.1f}")


@app.command()
def generate(
    out_dir: Path = typer.Argument(..., help="Output folder."),
    split: str = typer.Option(..., "--split",
                              help="train, val, test, train-maps, or train-before-holdout."),
    size: str = typer.Option(DEFAULT_SIZE, "--size", help="Panorama HxW."),
    seed: int = typer.Option(0, "--seed", help="Seed of positions, yaws and appearances."),
    places: int = typer.Option(14, "--places", help="train: picked places per room."),
    near_radius: list[float] = typer.Option(
        [0.5], "--near-radius",
        help="train: metres within which a place's 9 near samples lie (its 4 far ones lie "
             "beyond twice it); repeat it and the places of a room take the radii in turn."),
    queries_per_room: int = typer.Option(QUERIES_PER_ROOM, "--queries-per-room",
                                         help="test: localization queries in every room."),
    queries: int = typer.Option(0, "--queries",
                                help="test: queries per scene instead, area-uniform (the "
                                     "sparse split of earlier runs: --spacing 0.5 --queries "
                                     "400 --nfov-size 0)."),
    spacing: float = typer.Option(DENSE_SPACING, "--spacing",
                                  help="test: metres between exemplars along the path."),
    lane_spacing: float = typer.Option(4.0, "--lane-spacing",
                                       help="test: metres between the path's lanes."),
    rearranged: bool = typer.Option(False, "--rearranged",
                                    help="test: also render the queries after some movable "
                                         "furniture is moved, removed or added "
                                         "(<scene>/localization-rearranged/)."),
    same_look: bool = typer.Option(False, "--no-appearance-change",
                                   help="Render every image in the canonical look (by default "
                                        "training samples and queries vary light, tint, "
                                        "height and noise)."),
    nfov_size: int = typer.Option(None, "--nfov-size",
                                  help="Also render each image's four NFoV views at this size "
                                       "into nfov/ (0: none).",
                                  show_default="test 256, train 0"),
    scenes: list[str] = typer.Option(None, "--scene", help="Only these scenes (repeatable).",
                                     show_default="every scene of the split"),
    workers: int = typer.Option(None, "--workers", min=1,
                                help="test: render processes, one thread each.",
                                show_default="one a CPU core, as the bench renders it"),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Render a dataset: PNG panoramas plus poses.csv (name,scene,room,x,y,yaw_deg,stage,...).

    train: one folder, all training scenes (home-02..10, office-02); extra columns place
    and role (centre / near / far): 9 near samples (< --near-radius m) and 4 far ones (beyond
    twice it, in the same room) per place. train-before-holdout: the same with the two
    validation scenes too (the 12 scenes of checkpoints trained before they were held out).

    val: the test layout (below) for the validation scenes home-01 and office-01, held out
    of training: where settings are chosen.

    test (the paper's protocol): OUT_DIR/<scene>/mapping/ (a serpentine path, an exemplar
    every --spacing m, canonical look; extra column step) and OUT_DIR/<scene>/localization/
    (--queries-per-room random free positions in every room, 0-3 m from the path, appearance
    change; extra columns nearest and dist_to_map), each with nfov/ (the four 90-degree
    views of every image, JPEG), for home-11, home-12 and office-03.

    train-maps: the test layout for the training scenes, on which `ocnn train open-set`
    fits a model's "not in the map" rule (never on the evaluation scenes).
    """
    from ocnn_cli.lab.workers import default_workers
    from ocnn_cli.lab.world import datasets

    if split not in SPLIT_SCENES:
        fail(f"--split {split!r}: use train, val or test (or train-maps: the training scenes "
             "laid out as test, for `ocnn train open-set`; train-before-holdout: the 12 "
             "scenes of the checkpoints trained before the validation scenes were held out)")
    shape = _size(size)
    if shape[1] != 2 * shape[0]:
        fail(f"--size {size!r}: a panorama is H x 2H, e.g. {DEFAULT_SIZE}")
    allowed = SPLIT_SCENES[split]
    training = split in ("train", "train-before-holdout")
    chosen = tuple(scenes) if scenes else allowed
    wrong = [s for s in chosen if s not in allowed]
    if wrong:
        fail(f"--scene {wrong[0]!r} is not a {split} scene; {split} scenes: {', '.join(allowed)}")
    nfov = (NFOV_SIZE if split == "test" else 0) if nfov_size is None else nfov_size
    if min(places, queries, queries_per_room, nfov) < 0 or spacing <= 0 or lane_spacing <= 0:
        fail("counts must be >= 0 and spacings > 0")
    if min(near_radius) <= 0:
        fail(f"--near-radius {min(near_radius)}: must be > 0 metres")
    if not training and rearranged and queries:
        fail("--rearranged: needs queries per room (--queries-per-room), not --queries")
    with progress_bar(f"rendering {split}", 1, quiet) as update:
        if training:
            paths = [datasets.generate_training_set(
                out_dir, chosen, shape, seed, places, nfov, not same_look, update,
                tuple(near_radius))]
        else:
            test_split = TestSplit(
                spacing=spacing, lane_spacing=lane_spacing, queries_per_room=queries_per_room,
                queries_per_scene=queries, seed=seed, appearance_change=not same_look,
                nfov_size=nfov, rearranged=rearranged, size=shape)
            paths = datasets.generate_test_set(out_dir, test_split, chosen, update,
                                               workers or default_workers())
    if not quiet:
        for path in paths:
            typer.echo(f"{path}: {sum(1 for _ in path.open()) - 1} images")


@app.command()
def preview(
    scene_id: str = typer.Argument(..., metavar="SCENE", help="Scene id, e.g. home-11."),
    out: Path = typer.Argument(..., help="Output PNG."),
    seed: int = typer.Option(0, "--seed", help="Seed of the queries and the panoramas shown."),
    panoramas: int = typer.Option(4, "--panoramas", min=1, max=8, help="Panoramas shown."),
) -> None:
    """Floor plan (rooms, walls, doors, furniture, lamps, mapping path, queries) and panoramas."""
    from ocnn_cli.lab.world.preview import save_preview

    scene = _scene(scene_id)
    typer.echo(str(save_preview(scene, out, seed, panoramas)))
