"""`ocnn bench`: the paper's experiments on the evaluation split."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ocnn_cli.bench.evalset import ensure_test_split
from ocnn_cli.bench.methods import make_method
from ocnn_cli.bench.recall import evaluate
from ocnn_cli.bench.report import (
    plot_recall_distance,
    plot_recall_tolerance,
    recall_distance_table,
    recall_tolerance_table,
    write_json,
)
from ocnn_cli.commands.common import fail, progress_bar, stderr, stdout_console, user_errors

console = stdout_console()
RECALL_METRICS = ("recall-tolerance", "recall-distance")


def bench(
    metric: str = typer.Option("recall-tolerance", help="recall-tolerance | recall-distance."),
    methods: str = typer.Option("ocnn-clcr,pixels", help="Comma-separated method names."),
    data: Path | None = typer.Option(
        None, help="Evaluation split folder [default: generated once under ./ocnn-data/]."
    ),
    out: Path | None = typer.Option(None, help="Write results.json and PNG figures here."),
    as_json: bool = typer.Option(False, "--json", help="Print results as JSON."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Run methods on the evaluation scenes and print the paper's recall tables."""
    if metric not in RECALL_METRICS:
        fail(f"--metric {metric!r}: choose from {', '.join(RECALL_METRICS)}")
    names = [m.strip() for m in methods.split(",") if m.strip()]
    if not names:
        fail("--methods: name at least one method")
    quiet = quiet or as_json
    with user_errors():
        try:
            chosen = [make_method(name) for name in names]
        except ValueError as exc:
            fail(str(exc))
        with progress_bar("rendering evaluation split", 0, quiet) as update:
            data = ensure_test_split(data, progress=update)
        results = []
        for method in chosen:
            if not quiet:
                stderr.print(f"{method.name} ...", markup=False)
            results.append(evaluate(method, data))
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_json(results, out / "results.json", {"data": str(data), "metric": metric})
        plot_recall_tolerance(results, out / "recall_tolerance.png")
        plot_recall_distance(results, out / "recall_distance.png")
    if as_json:
        typer.echo(json.dumps({"data": str(data), "methods": [r.to_dict() for r in results]}))
        return
    if metric == "recall-tolerance":
        console.print(recall_tolerance_table(results))
    else:
        console.print(recall_distance_table(results))
