"""`ocnn export ...`: the map in other tools' formats (hloc's global features and pairs)."""

from __future__ import annotations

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
from ocnn_cli.defaults import DEFAULT_PAIRS_TOP_K

app = typer.Typer(help="The map in other tools' formats: hloc's global descriptors and "
                  "retrieval pairs.", no_args_is_help=True)
console = stdout_console()

SKIPPED_EXIT = 3
ForceOption = typer.Option(False, "--force", help="Accept query panoramas that are not 2:1.")
MapPrefix = typer.Option("", "--map-prefix", help="Starts every exemplar's name (hloc names an "
                         "image by its path in its image folder, e.g. db/).",
                         show_default="none")
QueryPrefix = typer.Option("", "--query-prefix", help="Starts every query's name (e.g. query/).",
                           show_default="none")


@app.command()
def hloc(
    out: Path = typer.Argument(..., help="The HDF5 file to write (hloc's global features)."),
    map_path: str | None = MapOption,
    queries: list[Path] = typer.Option(
        [], "--queries", help="Query panoramas or folders of them, described too.",
        show_default="none: the exemplars only"),
    map_prefix: str = MapPrefix,
    query_prefix: str = QueryPrefix,
    force: bool = ForceOption,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar and no summary."),
) -> None:
    """Each exemplar's global descriptor in hloc's global-features layout.

    One group an image name with `global_descriptor` and `image_size`, as
    hloc/extract_features.py writes them, for hloc/pairs_from_retrieval.py. O-CNN's
    descriptor depends on the heading, so the file holds its rotation-invariant form: |DFT|
    along the roll axis (db/roll_key.py). Exit status 3 when query images were skipped.
    """
    from ocnn_cli.hloc import export_global_features

    with user_errors(), progress_bar("describing queries", 0, quiet) as update:
        report = export_global_features(map_path_or_default(map_path), out, queries, force,
                                        update, (map_prefix, query_prefix))
    _finish(report, f"{out}: {report.written} global descriptors", quiet)


@app.command()
def pairs(
    out: Path = typer.Argument(..., help="The pairs file to write (hloc's pairs-*.txt)."),
    map_path: str | None = MapOption,
    queries: list[Path] = typer.Option(
        ..., "--queries", help="Query panoramas or folders of them."),
    top_k: int = typer.Option(DEFAULT_PAIRS_TOP_K, "--top-k", min=1, help="Exemplars a query."),
    map_prefix: str = MapPrefix,
    query_prefix: str = QueryPrefix,
    force: bool = ForceOption,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar and no summary."),
) -> None:
    """Retrieval pairs in hloc's format from ocnn's own search over all rolls.

    One `query exemplar` line a pair, each query's best exemplar first (the one `ocnn query`
    answers), for hloc's match_features. Exit status 3 when query images were skipped.
    """
    from ocnn_cli.hloc import export_pairs

    with user_errors(), progress_bar("searching", 0, quiet) as update:
        report = export_pairs(map_path_or_default(map_path), queries, out, top_k, force,
                              update, (map_prefix, query_prefix))
    _finish(report, f"{out}: pairs for {report.written} queries", quiet)


def _finish(report, summary: str, quiet: bool) -> None:
    for path, reason in report.skipped:
        stderr.print(f"skipped: {path}: {reason}", markup=False)
    if not quiet:
        console.print(f"{summary}, skipped {len(report.skipped)}", markup=False)
    if report.skipped:
        raise typer.Exit(SKIPPED_EXIT)
