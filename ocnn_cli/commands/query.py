"""`ocnn query`: where was this panorama (or each sampled frame of this video) taken?"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from ocnn_cli.commands.common import (
    MapOption,
    map_path_or_default,
    stderr,
    stdout_console,
    user_errors,
)
from ocnn_cli.defaults import DEFAULT_EVERY, DEFAULT_TOP_K

if TYPE_CHECKING:
    from rich.table import Table

    from ocnn_cli.localize import Answer

console = stdout_console()


def query(
    images: list[Path] = typer.Argument(
        ..., help="Panoramas, folders of them, or equirectangular videos."
    ),
    map_path: Path | None = MapOption,
    top_k: int = typer.Option(DEFAULT_TOP_K, "--top-k", min=1, help="How many exemplars to list."),
    every: float = typer.Option(
        DEFAULT_EVERY, "--every", min=0.001, help="Seconds between the frames sampled from a video."
    ),
    as_json: bool = typer.Option(
        False, "--json", help="One JSON object a query or video frame (NDJSON)."
    ),
    force: bool = typer.Option(False, "--force", help="Accept panoramas that are not 2:1."),
    max_metres: float | None = typer.Option(
        None, "--max-metres",
        help="Judge 'in the map' by the metres estimate being at most this, instead of the "
        "model's rule (within its calibration's range).", show_default="none: the model's rule",
    ),
) -> None:
    """The closest exemplar, feature distance, metres and relative rotation of each image.

    Also whether its place is in the map at all (`in_map`, with the model's confidence)."""
    from ocnn_cli.localize import localize_files
    from ocnn_cli.models.images import PanoramaError

    failed = 0
    with user_errors():
        results = localize_files(images, map_path_or_default(map_path), top_k, force, every,
                                 max_metres)
        for result in results:
            if isinstance(result, PanoramaError):
                failed += 1
                stderr.print(f"error: {result}", markup=False)
            elif as_json:
                typer.echo(json.dumps(result.to_dict()))
            else:
                console.print(_table(result))
    if failed:
        raise typer.Exit(2)


def _fmt(value: float | None, digits: int = 2, unit: str = "") -> str:
    return "?" if value is None else f"{value:.{digits}f}{unit}"


def _table(answer: Answer) -> Table:
    from rich.table import Table

    best = answer.best
    title = (
        f"{answer.query} -> {best.name}  (room {best.room or '?'}, "
        f"feature distance {best.feature_distance:.3f}, ~{_fmt(answer.metres)} m, "
        f"turn {_fmt(best.rotation_deg, 1, ' deg')})"
    )
    if answer.in_map is False:
        title = (f"{answer.query}: not in the map (confidence {_fmt(answer.confidence)}); "
                 "the closest exemplars, not to be trusted:")
    elif answer.in_map:
        title += f"\nin the map (confidence {_fmt(answer.confidence)})"
    table = Table("rank", "exemplar", "room", "x", "y", "feature dist", "rotation", title=title,
                  title_justify="left")
    for rank, match in enumerate(answer.top, start=1):
        table.add_row(
            str(rank), match.name, match.room or "", _fmt(match.x), _fmt(match.y),
            f"{match.feature_distance:.3f}", _fmt(match.rotation_deg, 1),
        )
    return table
