"""`ocnn map ...`: build, inspect and edit an exemplar map."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path

import typer

from ocnn_cli.commands.common import (
    MapOption,
    map_path_or_default,
    progress_bar,
    stderr,
    stdout_console,
    user_errors,
)
from ocnn_cli.defaults import DEFAULT_EVERY, DEFAULT_MODEL

app = typer.Typer(help="The exemplar map: build, info, list, remove, verify.", no_args_is_help=True)
console = stdout_console()

SKIPPED_EXIT = 3


class IndexKind(str, Enum):
    flat = "flat"
    ivf = "ivf"


@app.command()
def build(
    source: Path = typer.Argument(
        ..., help="Folder of equirectangular JPEG/PNG panoramas, or a 360 video."
    ),
    map_path: Path | None = MapOption,
    model: str = typer.Option(DEFAULT_MODEL, help="Shipped model name or checkpoint path."),
    poses: Path | None = typer.Option(
        None, help="poses.csv; for a video a CSV time_s,x,y\\[,yaw_deg,room].",
        show_default="SOURCE/poses.csv if present",
    ),
    every: float = typer.Option(
        DEFAULT_EVERY, "--every", min=0.001, help="Seconds between the frames taken from a video."
    ),
    index: IndexKind = typer.Option(
        IndexKind.flat, help="flat (exact) or ivf (approximate, for 100k+)."
    ),
    rebuild: bool = typer.Option(False, "--rebuild", help="Start the map over."),
    force: bool = typer.Option(False, "--force", help="Accept panoramas that are not 2:1."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Embed every panorama in SOURCE into the map; a rerun adds only new images.

    A video gives one exemplar every --every seconds, named VIDEO@TIME (walk.mp4@12.40).
    Exit status 3 when some files were skipped (each is listed with its reason).
    """
    map_path = map_path_or_default(map_path)
    with user_errors():
        from ocnn_cli.descriptors import load_embedder
        from ocnn_cli.mapping import build_map

        embedder = load_embedder(model)
        with progress_bar("embedding", 0, quiet) as update:
            report = build_map(source, map_path, embedder, poses, index.value, rebuild, force,
                               update, every)
    for path, reason in report.skipped:
        stderr.print(f"skipped: {path}: {reason}", markup=False)
    if not quiet:
        kept = f"; kept {len(report.kept)} added through the API" if report.kept else ""
        console.print(
            f"{map_path}: added {len(report.added)}, already there {len(report.already)}, "
            f"skipped {len(report.skipped)} of {report.total} files{kept}"
        )
    if report.skipped:
        raise typer.Exit(SKIPPED_EXIT)


@app.command()
def info(map_path: Path | None = MapOption, as_json: bool = typer.Option(False, "--json")) -> None:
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
def list_(map_path: Path | None = MapOption, as_json: bool = typer.Option(False, "--json")) -> None:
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
def remove(names: list[str], map_path: Path | None = MapOption) -> None:
    """Remove exemplars by name."""
    from ocnn_cli.localize import Localizer

    with user_errors(), Localizer.open(map_path_or_default(map_path)) as localizer:
        removed = localizer.remove(names)
    console.print(f"removed {removed} exemplar(s)")


@app.command()
def verify(map_path: Path | None = MapOption) -> None:
    """Check the index and the database against each other; exit 1 on any problem."""
    from ocnn_cli.localize import Localizer

    path = map_path_or_default(map_path)
    with user_errors(), Localizer.open(path) as localizer:
        problems = localizer.verify()
    for problem in problems:
        stderr.print(f"problem: {problem}", markup=False)
    if problems:
        raise typer.Exit(1)
    console.print(f"{path}: ok")


def _num(value) -> str:
    return "" if value is None else f"{value:.2f}"
