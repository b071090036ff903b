"""`ocnn bench`: the paper's experiments on the evaluation split."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from ocnn_cli.bench.evalset import ensure_test_split
from ocnn_cli.bench.methods import make_method
from ocnn_cli.bench.navigation import run_navigation
from ocnn_cli.bench.recall import evaluate, scene_dirs
from ocnn_cli.bench.report import (
    plot_recall_distance,
    plot_recall_tolerance,
    recall_distance_table,
    recall_tolerance_table,
    write_json,
)
from ocnn_cli.bench.speed import measure_speed
from ocnn_cli.commands.common import fail, progress_bar, stderr, stdout_console, user_errors

console = stdout_console()
RECALL_METRICS = ("recall-tolerance", "recall-distance")
METRICS = (*RECALL_METRICS, "navigation", "speed")


def bench(
    metric: str = typer.Option(
        "recall-tolerance", help="recall-tolerance | recall-distance | navigation | speed."
    ),
    methods: str = typer.Option("ocnn-clcr,pixels", help="Comma-separated method names."),
    data: Path | None = typer.Option(
        None, help="Evaluation split folder [default: generated once under ./ocnn-data/]."
    ),
    out: Path | None = typer.Option(None, help="Write results.json and PNG figures here."),
    as_json: bool = typer.Option(False, "--json", help="Print results as JSON."),
    episodes: int = typer.Option(10, min=1, help="navigation: episodes per evaluation scene."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Run methods on the evaluation scenes and print the paper's tables."""
    if metric not in METRICS:
        fail(f"--metric {metric!r}: choose from {', '.join(METRICS)}")
    names = [m.strip() for m in methods.split(",") if m.strip()]
    if not names:
        fail("--methods: name at least one method")
    quiet = quiet or as_json
    with user_errors():
        try:
            chosen = [make_method(name) for name in names]
        except ValueError as exc:
            fail(str(exc))
        if metric == "navigation":
            _navigation(chosen, episodes, out, as_json, quiet)
            return
        with progress_bar("rendering evaluation split", 0, quiet) as update:
            data = ensure_test_split(data, progress=update)
        if metric == "speed":
            _speed(chosen, data, out, as_json)
            return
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


def _navigation(methods, episodes: int, out: Path | None, as_json: bool, quiet: bool) -> None:
    """The local-navigation metric for every method that has a feature distance."""
    results = []
    for method in methods:
        embedder = getattr(method, "embedder", None)
        if embedder is None:
            fail(f"{method.name}: has no feature distance, so it cannot navigate")
        with progress_bar(f"navigating with {method.name}", 0, quiet) as update:
            results.append(run_navigation(embedder, episodes=episodes, progress=update))
    payload = {"metric": "navigation", "methods": [r.to_dict() for r in results]}
    if _emit(payload, out, "navigation.json", as_json):
        return
    table = Table("method", "episodes", "success (%)", "mean steps", "mean path (m)",
                  title="Local navigation (success: within 0.3 m in 100 steps)",
                  title_justify="left")
    for r in results:
        table.add_row(r.name, str(len(r.episodes)), f"{100 * r.success_rate:.1f}",
                      f"{r.mean_steps:.2f}", f"{r.mean_path_length:.2f}")
    console.print(table)


def _speed(methods, data: Path, out: Path | None, as_json: bool) -> None:
    """Per-query time of every method on the first evaluation scene, in one run."""
    mapping_dir, queries_dir = scene_dirs(data)[0]
    results = measure_speed(methods, mapping_dir, queries_dir)
    payload = {"metric": "speed", "scene": mapping_dir.parent.name,
               "methods": [r.to_dict() for r in results]}
    if _emit(payload, out, "speed.json", as_json):
        return
    table = Table("method", "queries", "median ms", "p10-p90 ms", f"x {results[0].name}",
                  title=f"Warm per-query time on {mapping_dir.parent.name}", title_justify="left")
    for r in results:
        table.add_row(r.name, str(r.queries), f"{r.median_ms:.1f}",
                      f"{r.p10_ms:.1f}-{r.p90_ms:.1f}", f"{r.ratio_to_first:.2f}")
    console.print(table)


def _emit(payload: dict, out: Path | None, filename: str, as_json: bool) -> bool:
    """Write the payload under ``out`` if given; print it if JSON was asked (then True)."""
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / filename).write_text(json.dumps(payload, indent=2))
    if as_json:
        typer.echo(json.dumps(payload))
    return as_json
