"""What every command shares: one-line user errors, progress bars, size options."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from db.errors import MapError
from models.openset import OpenSetError
from models.zoo import CheckpointError
from ocnn_cli.mapping import BuildError
from ocnn_cli.panorama import PanoramaError
from ocnn_cli.poses import PosesError

USER_ERRORS: tuple[type[Exception], ...] = (
    PanoramaError,
    PosesError,
    BuildError,
    MapError,
    CheckpointError,
    OpenSetError,
    FileNotFoundError,
)

stderr = Console(stderr=True, highlight=False, soft_wrap=True)


def stdout_console() -> Console:
    """Tables on stdout: the terminal's width, or wide enough when piped to a file."""
    probe = Console()
    return Console(highlight=False, width=None if probe.is_terminal else 160)


def fail(message: str, code: int = 2) -> None:
    """Print ``error: message`` on one line of stderr and exit with ``code``."""
    stderr.print(f"error: {message}", markup=False)
    raise typer.Exit(code)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn the library's user-facing errors into one line and a non-zero exit."""
    try:
        yield
    except USER_ERRORS as exc:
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
