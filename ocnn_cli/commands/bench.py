"""`ocnn bench`: the paper's experiments on the evaluation split."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import typer
from rich.table import Table

from ocnn_cli.bench.evalset import ensure_test_split
from ocnn_cli.bench.methods import check_method_name, make_method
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
from ocnn_cli.bench.suite import FULL, MAIN, QUICK, SuiteSettings, run_suite, write_suite
from ocnn_cli.commands.common import fail, progress_bar, stderr, stdout_console, user_errors

console = stdout_console()
RECALL_METRICS = ("recall-tolerance", "recall-distance")
METRICS = (*RECALL_METRICS, "navigation", "speed", "all")
DEFAULT_METHODS = "ocnn-clcr,pixels"


def bench(
    metric: str = typer.Option(
        "recall-tolerance",
        help="recall-tolerance | recall-distance | navigation | speed | all (the paper's Sec. V).",
    ),
    methods: str | None = typer.Option(
        None, help=f"Comma-separated method names [default: {DEFAULT_METHODS}; all: every one]."
    ),
    data: Path | None = typer.Option(
        None, help="Evaluation split folder [default: generated once under ./ocnn-data/]."
    ),
    out: Path | None = typer.Option(None, help="Write results.json and PNG figures here."),
    as_json: bool = typer.Option(False, "--json", help="Print results as JSON."),
    episodes: int | None = typer.Option(
        None, min=1, help="Navigation episodes a scene [default: 10; all: 20; quick: 1]."
    ),
    quick: bool = typer.Option(
        False, "--quick",
        help="all: a small split of its own and 1 episode a scene (a 5-minute smoke run).",
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Run methods on the evaluation scenes and print the paper's tables."""
    if metric not in METRICS:
        fail(f"--metric {metric!r}: choose from {', '.join(METRICS)}")
    if quick and metric != "all":
        fail("--quick: only with --metric all")
    names = [m.strip() for m in (methods or DEFAULT_METHODS).split(",") if m.strip()]
    if not names:
        fail("--methods: name at least one method")
    for name in names:
        try:
            check_method_name(name)
        except ValueError as exc:
            fail(str(exc))
    quiet = quiet or as_json
    if metric == "all":
        settings = QUICK if quick else FULL
        if episodes is not None:
            settings = dataclasses.replace(settings, episodes=episodes)
        with user_errors():
            _all(settings, data, names if methods else None, out, as_json, quiet)
        return
    with user_errors():
        chosen = [make_method(name) for name in names]
        if metric == "navigation":
            _navigation(chosen, episodes or 10, out, as_json, quiet)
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


def _all(settings: SuiteSettings, data: Path | None, names: list[str] | None,
         out: Path | None, as_json: bool, quiet: bool) -> None:
    """Every metric for every method; results.json and the figures under ``out``."""
    with progress_bar("bench", 0, quiet) as update:
        def stage(text: str) -> None:
            if not quiet:
                stderr.print(f"{text} ...", markup=False)

        result = run_suite(settings, data, names, on_stage=stage, progress=update)
    if out is not None:
        for path in write_suite(result, out):
            if not quiet:
                stderr.print(f"wrote {path}", markup=False)
    if as_json:
        typer.echo(json.dumps(result.to_dict()))
        return
    console.print(recall_tolerance_table(result.recall))
    console.print(recall_distance_table(result.recall))
    if result.navigation:
        console.print(_navigation_table(result.navigation))
    table = Table("method", "median ms", "p10-p90 ms", f"x {MAIN}",
                  title="Warm per-query time (same run)", title_justify="left")
    for row in result.speed():
        table.add_row(row["name"], f"{row['median_ms']:.1f}",
                      f"{row['p10_ms']:.1f}-{row['p90_ms']:.1f}", f"{row['ratio_to_ocnn']:.2f}")
    console.print(table)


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
    console.print(_navigation_table(results))


def _navigation_table(results) -> Table:
    table = Table("method", "episodes", "success (%)", "mean steps", "mean path (m)",
                  title="Local navigation (success: within 0.3 m in 100 steps)",
                  title_justify="left")
    for r in results:
        table.add_row(r.name, str(len(r.episodes)), f"{100 * r.success_rate:.1f}",
                      f"{r.mean_steps:.2f}", f"{r.mean_path_length:.2f}")
    return table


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
