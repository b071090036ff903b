"""The root Typer app: it only parses arguments and calls the library."""

import typer

from ocnn_cli import __version__

# CPU threads for the networks (torch), for the whole process; benchmarks/query.py measured
# warm queries faster at 1 thread than at 2 on the 2-core machine (models/weights/README.md).
DEFAULT_THREADS = 1

app = typer.Typer(
    name="ocnn",
    help="Place recognition for 360-degree cameras (O-CNN).",
    no_args_is_help=True,
    add_completion=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"ocnn {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Show the version and exit."
    ),
    threads: int = typer.Option(
        DEFAULT_THREADS, "--threads", envvar="OCNN_THREADS", min=1,
        help="CPU threads for the networks (training and embedding).",
    ),
) -> None:
    """Place recognition for 360-degree cameras (O-CNN)."""
    import torch  # here, not at the top: `ocnn --help` stays fast

    torch.set_num_threads(threads)


def _mount() -> None:
    from ocnn_cli.commands import bench, demo, map, navigate, query, train, world

    app.add_typer(world.app, name="world")
    app.add_typer(map.app, name="map")
    app.command()(query.query)
    app.add_typer(train.app, name="train")
    app.command()(bench.bench)
    app.command()(demo.demo)
    app.command()(navigate.navigate)


_mount()
