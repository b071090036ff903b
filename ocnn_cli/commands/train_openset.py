"""`ocnn train open-set`: fit a checkpoint's "not in the map" rule (its card only)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from ocnn_cli.commands.common import fail, progress_bar, user_errors

console = Console(highlight=False)


def open_set(
    model: list[str] = typer.Option(
        ..., "--model", help="Checkpoint name or path (O-CNN or NetVLAD); repeat for several."
    ),
    data: list[Path] = typer.Option(
        ..., help="Training scenes as maps and queries (ocnn world generate DIR --split "
                  "train-maps); repeat to pool several layouts (map densities)."),
    target_precision: float = typer.Option(
        0.995, help="Precision the rule keeps on the training simulation (0.5 to 1)."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar and no summary."),
) -> None:
    """Fit the rule that says "not in the map" on training scenes (each room left out of its
    map in turn) and store it in the model card beside the metres calibration; the weights
    are not touched."""
    from ocnn_cli.lab.open_set import fit_card_rule, write_card_rule

    if not 0.5 <= target_precision <= 1.0:
        fail(f"--target-precision {target_precision}: must be between 0.5 and 1")
    for folder in data:
        if not folder.is_dir():
            fail(f"{folder}: no such folder (make one with `ocnn world generate DIR --split "
                 "train-maps`)")
    for name in model:
        with user_errors(), progress_bar(f"embedding for {name}", 0, quiet) as update:
            rule = fit_card_rule(name, data, target_precision, progress=update)
            card = write_card_rule(name, rule)
        if not quiet:
            f = rule.fitted
            console.print(
                f"{card}: rule on {', '.join(rule.features)}; accepts at confidence "
                f">= {rule.threshold:.3f}: precision {f['precision']:.3f}, recall "
                f"{f['recall']:.3f} on {f['answers']} answers of {f['maps']} training maps"
            )
