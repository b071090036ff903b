"""`ocnn train export`: export a checkpoint's network again (NAME.onnx, its sha256 in the card)."""

from __future__ import annotations

import typer
from rich.console import Console

from ocnn_cli.commands.common import user_errors

console = Console(highlight=False, soft_wrap=True)


def export(
    checkpoints: list[str] = typer.Argument(
        ..., help="Checkpoint names or paths (O-CNN or NetVLAD; `ocnn train` exports its own)."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Export checkpoints' networks to ONNX beside their weights, for the query path; the
    weights are not touched."""
    from ocnn_cli.models.zoo import export_checkpoint, graph_path, resolve

    for name in checkpoints:
        with user_errors():
            card = export_checkpoint(name)
            graph = graph_path(resolve(name))
        if not quiet:
            console.print(f"exported {graph} (sha256 {card.onnx_sha256[:12]}...)", markup=False)
