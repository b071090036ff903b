"""The root Typer app: it only parses arguments and calls the library."""

import typer

from ocnn_cli import __version__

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
) -> None:
    """Place recognition for 360-degree cameras (O-CNN)."""


def _mount() -> None:
    from ocnn_cli.commands import bench, demo, map, navigate, query, serve, train, world

    app.add_typer(world.app, name="world")
    app.add_typer(map.app, name="map")
    app.command()(query.query)
    app.command()(serve.serve)
    app.add_typer(train.app, name="train")
    app.command()(bench.bench)
    app.command()(demo.demo)
    app.command()(navigate.navigate)


_mount()
