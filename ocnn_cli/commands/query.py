"""`ocnn query`: where was this panorama (or each sampled frame of this video) taken?"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from ocnn_cli.commands.common import (
    SKIPPED_EXIT,
    MapOption,
    fail,
    map_path_or_default,
    stderr,
    stdout_console,
    user_errors,
)
from ocnn_cli.defaults import DEFAULT_EVERY, DEFAULT_RERANK, DEFAULT_TOP_K

if TYPE_CHECKING:
    from rich.table import Table

    from ocnn_cli.localize import Answer

console = stdout_console()


def query(
    images: list[Path] = typer.Argument(
        ..., help="Panoramas, folders of them, or equirectangular videos."
    ),
    map_path: str | None = MapOption,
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
    rerank: str = typer.Option(
        DEFAULT_RERANK, "--rerank",
        help="The second stage: auto (the model's default: re-rank the search's shortlist by "
        "the fine maps), none (the search alone, the paper's single stage) or a shortlist "
        "depth (1 to 32).",
    ),
    sequence: bool = typer.Option(
        False, "--sequence",
        help="Track each video's frames as one stream: add the filtered answer "
        "(`filtered`: the frames before, the time between them, and any odometry).",
    ),
    odometry: Path | None = typer.Option(
        None, "--odometry", help="With --sequence: a CSV time_s,dx,dy,dyaw_deg of the "
        "robot's motion since the row before (docs/CONVENTIONS.md).",
        show_default="none: the filter goes by the time between frames",
    ),
) -> None:
    """The closest exemplar, feature distance, metres and relative rotation of each image.

    Also whether its place is in the map at all (`in_map`, with the model's confidence).
    Answers are labelled by the path as given (DIR/NAME for a folder's image; VIDEO@TIME).
    Exit status 3 when some files were skipped (each is listed with its reason), 2 when the
    command cannot run (no such file, a folder without images, no map)."""
    from ocnn_cli.localize import localize_files
    from ocnn_cli.models.images import PanoramaError

    if odometry is not None and not sequence:
        fail("--odometry needs --sequence (odometry moves a track)")
    if sequence and max_metres is not None:
        fail("--max-metres cannot be used with --sequence (the filter judges in_map)")
    if sequence and rerank != DEFAULT_RERANK:
        fail("--rerank cannot be used with --sequence (a track's frames take the default)")
    skipped = 0
    with user_errors():
        if sequence:
            from ocnn_cli.tracking import track_files  # the stream filter: only for --sequence

            results = track_files(images, map_path_or_default(map_path), top_k, force, every,
                                  odometry)
        else:
            results = localize_files(images, map_path_or_default(map_path), top_k, force,
                                     every, max_metres, rerank)
        for result in results:
            if isinstance(result, PanoramaError):
                skipped += 1
                stderr.print(f"skipped: {result}", markup=False)
            elif as_json:
                typer.echo(json.dumps(result.to_dict()))
            else:
                console.print(_table(result))
    if skipped:
        raise typer.Exit(SKIPPED_EXIT)


def _fmt(value: float | None, digits: int = 2, unit: str = "") -> str:
    return "?" if value is None else f"{value:.{digits}f}{unit}"


def _filtered(filtered: dict) -> str:
    """The tracked line of a table's title: the filtered answer, or why there is none."""
    if filtered["note"]:
        return f"not filtered: {filtered['note']}"
    where = "in the map" if filtered["in_map"] else "not in the map"
    reset = ", restarted after a gap" if filtered["reset"] else ""
    return (f"filtered: {filtered['exemplar']} (room {filtered['room'] or '?'}, turn "
            f"{_fmt(filtered['rotation_deg'], 1, ' deg')}), {where} (confidence "
            f"{_fmt(filtered['confidence'])}{reset})")


def _table(answer: Answer) -> Table:
    from rich.table import Table

    best = answer.best
    title = (
        f"{answer.query} -> {best.name}  (room {best.room or '?'}, "
        f"feature distance {best.feature_distance:.3f}, ~{_fmt(answer.metres)} m, "
        f"turn {_fmt(best.rotation_deg, 1, ' deg')})"
    )
    chance = ("" if answer.confidence is None else
              f" ({answer.confidence:.2f}: the estimated chance that the best match is within "
              "1 m of this place)")
    if answer.in_map is False:
        title = (f"{answer.query}: not in the map{chance}; the closest exemplars, not to be "
                 "trusted:")
    elif answer.in_map:
        title += f"\nin the map{chance}"
    else:
        title += f"\nin the map: unknown ({answer.in_map_null_reason})"
    if answer.decided_by == "rerank":
        title += "\nre-ranked by the fine maps (the second stage)"
    if answer.rerank_note:
        title += f"\nsingle stage: {answer.rerank_note}"
    if answer.filtered is not None:
        title += f"\n{_filtered(answer.filtered)}"
    table = Table("rank", "exemplar", "room", "x", "y", "feature dist", "rotation", title=title,
                  title_justify="left")
    for rank, match in enumerate(answer.top, start=1):
        table.add_row(
            str(rank), match.name, match.room or "", _fmt(match.x), _fmt(match.y),
            f"{match.feature_distance:.3f}", _fmt(match.rotation_deg, 1),
        )
    return table
