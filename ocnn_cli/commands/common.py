"""What every command shares: one-line user errors, progress bars, the --map and size options.

Light on purpose (typer and rich only): every command module imports it, and `ocnn --help`
must not pay for torch, FAISS or OpenCV. The library's error types load when a command runs.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import typer
from rich.console import Console

from ocnn_cli.defaults import DEFAULT_MAP_HELP, default_map_path

stderr = Console(stderr=True, highlight=False, soft_wrap=True)


def stdout_console() -> Console:
    """Tables on stdout: the terminal's width, or wide enough when piped to a file."""
    probe = Console()
    return Console(highlight=False, width=None if probe.is_terminal else 160)


SKIPPED_EXIT = 3  # a command that went on past files it could not use, each listed

# `--map DIR|URI`, declared once for every command that opens a map; None:
# `map_path_or_default`. A string: a URI must reach the store as typed (a Path folds its //).
MapOption = typer.Option(
    None, "--map", help="Map directory, or a database map: postgresql://USER@HOST:PORT/DB?map=NAME.",
    show_default=DEFAULT_MAP_HELP)


def map_path_or_default(map_path: str | None) -> str | Path:
    """The map a command was given, else ``$OCNN_MAP`` or ``./ocnn-map``: a URI as a string,
    a directory as a Path."""
    from ocnn_cli.db.maps import as_location

    return as_location(map_path or default_map_path())


def fail(message: str, code: int = 2) -> None:
    """Print ``error: message`` on one line of stderr and exit with ``code``."""
    stderr.print(f"error: {message}", markup=False)
    raise typer.Exit(code)


USER_ERRORS = (  # (module, class): the library's errors that are the user's to fix
    ("ocnn_cli.db.errors", "MapError"),
    ("ocnn_cli.models.zoo", "CheckpointError"),
    ("ocnn_cli.models.openset", "OpenSetError"),
    ("ocnn_cli.rerank", "RerankError"),
    ("ocnn_cli.exemplars", "BuildError"),
    ("ocnn_cli.exemplars", "ExemplarNameError"),
    ("ocnn_cli.models.images", "PanoramaError"),
    ("ocnn_cli.models.poses", "PosesError"),
    ("ocnn_cli.hloc", "ExportError"),
    ("ocnn_cli.models.tracking", "TrackError"),
)


def user_error_types() -> tuple[type[Exception], ...]:
    """The user-error classes whose modules are loaded (an error can only come from a loaded
    module), so that catching them imports nothing."""
    loaded = [getattr(sys.modules[module], name) for module, name in USER_ERRORS
              if module in sys.modules]
    return (*loaded, FileNotFoundError)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn the library's user-facing errors into one line and a non-zero exit."""
    try:
        yield
    except user_error_types() as exc:
        fail(" ".join(str(exc).split()) or type(exc).__name__)
    except KeyboardInterrupt:
        fail("interrupted", 130)


@contextmanager
def progress_bar(
    description: str, total: int, quiet: bool = False
) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar on a terminal; silent with ``quiet`` or when stderr is not a tty.

    Yields ``update(done, total)``.
    """
    if quiet or not sys.stderr.isatty():
        yield lambda done, total: None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=stderr, transient=True) as progress:
        task = progress.add_task(description, total=total)
        yield lambda done, total: progress.update(task, completed=done, total=total)


def parse_size(text: str) -> tuple[int, int]:
    """``HxW`` -> (H, W), both positive."""
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not HxW, e.g. 128x256") from None
    if height <= 0 or width <= 0:
        raise typer.BadParameter(f"{text!r}: both sides must be positive")
    return height, width
