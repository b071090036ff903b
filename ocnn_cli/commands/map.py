"""`ocnn map ...`: build, inspect and edit an exemplar map."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from ocnn_cli.commands.common import (
    SKIPPED_EXIT,
    MapOption,
    fail,
    map_path_or_default,
    progress_bar,
    stderr,
    stdout_console,
    user_errors,
)
from ocnn_cli.defaults import DEFAULT_EVERY, DEFAULT_MODEL, DEFAULT_VIEW_HEADING

if TYPE_CHECKING:
    from ocnn_cli.exemplars import BuildReport

app = typer.Typer(help="The exemplar map: build, info, list, remove, verify.", no_args_is_help=True)
console = stdout_console()



class IndexKind(str, Enum):
    flat = "flat"
    ivf = "ivf"


@app.command()
def build(
    source: Path = typer.Argument(
        ..., help="Folder of equirectangular JPEG/PNG panoramas, or a 360 video."
    ),
    map_path: str | None = MapOption,
    model: str | None = typer.Option(
        None, help="Shipped model name or checkpoint path.",
        show_default=f"the map's own model; {DEFAULT_MODEL} for a new map"
    ),
    poses: Path | None = typer.Option(
        None, help="poses.csv; for a video a CSV time_s,x,y\\[,yaw_deg,room]; or a "
        "reconstruction: OpenSfM's reconstruction.json, or a COLMAP model (images.txt, "
        "images.bin or its folder).",
        show_default="SOURCE/poses.csv if present",
    ),
    reconstruction: int | None = typer.Option(
        None, "--reconstruction", min=0, help="Which reconstruction of reconstruction.json "
        "(0, 1, ...), or which numbered COLMAP model of a folder.", show_default="the largest"
    ),
    scale: str | None = typer.Option(
        None, "--scale", help="Metres per reconstruction unit: a factor, or NAME_A,NAME_B,"
        "METRES (the known distance between two images' cameras).",
        show_default="1, with a warning unless OpenSfM's GPS gave metres"
    ),
    level: bool = typer.Option(
        False, "--level", help="Take the cameras' mean up axis as up (a reconstruction that "
        "is not gravity-aligned, cameras carried upright)."
    ),
    view_prefix: str | None = typer.Option(
        None, "--view-prefix", help="COLMAP perspective views cut from the panoramas: use "
        "the images named PREFIX + panorama name (e.g. panorama_sfm.py's pano_camera4/).",
        show_default="none: each image is a panorama"
    ),
    view_heading: float = typer.Option(
        DEFAULT_VIEW_HEADING, "--view-heading", help="For COLMAP perspective views: the "
        "heading of the panorama's column 0, degrees clockwise from the view's optical axis "
        "(180: the view looks at the panorama's centre column)."
    ),
    every: float = typer.Option(
        DEFAULT_EVERY, "--every", min=0.001, help="Seconds between the frames taken from a video."
    ),
    index: IndexKind = typer.Option(
        IndexKind.flat, help="flat (exact) or ivf (approximate, for 100k+)."
    ),
    rebuild: bool = typer.Option(False, "--rebuild", help="Start the map over."),
    force: bool = typer.Option(False, "--force", help="Accept panoramas that are not 2:1."),
    quiet: bool = typer.Option(
        False, "--quiet", "-q", help="No progress bar and no summary; warnings and skipped "
        "files are still listed on stderr."
    ),
) -> None:
    """Embed every panorama in SOURCE into the map; a rerun adds only new images.

    A video gives one exemplar every --every seconds, named VIDEO@TIME (walk.mp4@12.40).
    Images without a position (no row in the poses file) are added and listed as a warning.
    Exit status 3 when some files were skipped (each is listed with its reason).
    """
    map_path = map_path_or_default(map_path)
    with user_errors():
        from ocnn_cli.descriptors import load_embedder
        from ocnn_cli.localize import map_model
        from ocnn_cli.mapping import build_map
        from ocnn_cli.sfm.poses import SfmOptions, is_reconstruction, read_reconstruction

        options, sfm = SfmOptions(reconstruction, scale, level, view_prefix, view_heading), None
        if poses is not None and is_reconstruction(poses):
            sfm = read_reconstruction(poses, options)
        elif options != SfmOptions():
            fail("--reconstruction, --scale, --level, --view-prefix and --view-heading apply "
                 "to a reconstruction given with --poses")
        embedder = load_embedder(model or map_model(map_path) or DEFAULT_MODEL)
        with progress_bar("embedding", 0, quiet) as update:
            report = build_map(source, map_path, embedder, sfm or poses, index.value, rebuild,
                               force, update, every)
    if sfm is not None:
        for line in [f"note: {n}" for n in sfm.notes] + [f"warning: {w}" for w in sfm.warnings]:
            stderr.print(line, markup=False)
    for path, reason in report.skipped:
        stderr.print(f"skipped: {path}: {reason}", markup=False)
    for warning in position_warnings(report):
        stderr.print(f"warning: {warning}", markup=False)
    if not quiet:
        kept = f"; kept {len(report.kept)} added through the API" if report.kept else ""
        console.print(
            f"{report.map_path}: added {len(report.added)}, already there {len(report.already)}, "
            f"skipped {len(report.skipped)} of {report.total} files{kept}"
        )
    if report.skipped:
        raise typer.Exit(SKIPPED_EXIT)


def position_warnings(report: BuildReport) -> list[str]:
    """What a build says about positions it could not give: exemplars added without one, and
    rows of the poses file that named no image (counts and the first few names)."""
    warnings = []
    if report.unposed:
        why = (f"no row in {report.poses_file}" if report.poses_file is not None
               else "no poses.csv in the folder and no --poses")
        warnings.append(f"{len(report.unposed)} of {len(report.added)} added exemplar(s) have "
                        f"no position ({why}); their answers give no position and in_map is "
                        f"null: {_first(report.unposed)}")
    if report.unused_poses:
        warnings.append(f"{len(report.unused_poses)} row(s) of {report.poses_file} name no "
                        f"image in the folder: {_first(report.unused_poses)}")
    return warnings


def _first(names: list[str], shown: int = 3) -> str:
    more = f", ... ({len(names) - shown} more)" if len(names) > shown else ""
    return ", ".join(names[:shown]) + more


@app.command()
def info(map_path: str | None = MapOption,
         as_json: bool = typer.Option(False, "--json", help="One JSON object.")) -> None:
    """What the map holds and which model built it."""
    from ocnn_cli.localize import Localizer

    with user_errors(), Localizer.open(map_path_or_default(map_path)) as localizer:
        details = localizer.info()
    if as_json:
        typer.echo(json.dumps(details, default=str))
        return
    from rich.table import Table

    table = Table(show_header=False, box=None)
    for key, value in details.items():
        table.add_row(str(key), str(value))
    console.print(table)


@app.command("list")
def list_(map_path: str | None = MapOption,
          as_json: bool = typer.Option(False, "--json", help="One JSON object a row.")) -> None:
    """Every exemplar: name, scene, room, position, yaw."""
    from ocnn_cli.localize import Localizer

    with user_errors(), Localizer.open(map_path_or_default(map_path)) as localizer:
        rows = localizer.list()
    if as_json:
        for row in rows:
            typer.echo(json.dumps(row, default=str))
        return
    from rich.table import Table

    table = Table("id", "name", "scene", "room", "x", "y", "yaw")
    for row in rows:
        table.add_row(
            str(row["id"]), row["name"], row.get("scene") or "", row.get("room") or "",
            _num(row.get("x")), _num(row.get("y")), _num(row.get("yaw_deg")),
        )
    console.print(table)


@app.command()
def remove(names: list[str], map_path: str | None = MapOption) -> None:
    """Remove exemplars by name."""
    from ocnn_cli.localize import Localizer

    with user_errors(), Localizer.open(map_path_or_default(map_path)) as localizer:
        removed = localizer.remove(names)
    console.print(f"removed {removed} exemplar(s)")


@app.command()
def verify(map_path: str | None = MapOption) -> None:
    """Check the index and the database against each other.

    Exit status 1 when the map has a problem (each is listed), 2 when it cannot be opened."""
    from ocnn_cli.localize import Localizer

    path = map_path_or_default(map_path)
    with user_errors(), Localizer.open(path) as localizer:
        problems = localizer.verify()
    for problem in problems:
        stderr.print(f"problem: {problem}", markup=False)
    if problems:
        raise typer.Exit(1)
    console.print(f"{localizer.path}: ok")


def _num(value) -> str:
    return "" if value is None else f"{value:.2f}"
