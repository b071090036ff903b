"""`python -m ocnn_cli` runs the CLI."""

from ocnn_cli.cli import app

app(prog_name="ocnn")
