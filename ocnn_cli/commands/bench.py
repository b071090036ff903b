"""`ocnn bench`: the paper's experiments on the evaluation split (`ocnn_cli.lab.bench.run`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ocnn_cli.commands.common import (
    fail,
    progress_bar,
    stderr,
    stdout_console,
    user_errors,
)
from ocnn_cli.lab.bench.run import DEFAULT_EPISODES, DEFAULT_METHODS, ConditionChoice, Metric
from ocnn_cli.signals import sigterm_raises

console = stdout_console()


def bench(
    metric: Metric = typer.Option(
        Metric.recall_tolerance.value, help="Which of the paper's Sec. V experiments to run."
    ),
    methods: str | None = typer.Option(
        None, help="Comma-separated method names.",
        show_default=f"{','.join(DEFAULT_METHODS)}; all: every one",
    ),
    split: str = typer.Option(
        "test", help="test: the evaluation scenes; val: the validation scenes, held out of "
                     "training, where every setting is chosen (recall metrics, "
                     "precision-recall)."),
    data: Path | None = typer.Option(
        None, help="The split's folder.", show_default="generated once under ./ocnn-data/"
    ),
    out: Path | None = typer.Option(None, help="Write the JSON and PNG figures here.",
                                    show_default="none: print the tables only"),
    as_json: bool = typer.Option(False, "--json", help="Print results as JSON."),
    episodes: int | None = typer.Option(
        None, min=1,
        help="Navigation episodes a scene.",
        show_default=f"{DEFAULT_EPISODES}; all: 60; quick: 1",
    ),
    quick: bool = typer.Option(
        False, "--quick",
        help="all: a small split of its own and 1 episode a scene (a smoke run: about 50 "
             "minutes on 2 busy cores, the README says how measured).",
    ),
    condition: ConditionChoice | None = typer.Option(
        None, help="Recall metrics: score the queries as mapped, rearranged (furniture moved "
                   "after mapping) or both.",
        show_default="as-mapped; all: both where the split has them",
    ),
    workers: int | None = typer.Option(
        None, min=1, help="all: processes the methods' recall, precision-recall and navigation "
                          "runs are spread over, one thread each.",
        show_default="one a CPU core",
    ),
    walks: int | None = typer.Option(
        None, min=2, help="sequence: robot walks a scene (evaluation and validation scenes "
                          "alike).", show_default="20",
    ),
    cache: Path | None = typer.Option(
        None, help="sequence: keep the walks' answered frames in this folder and read them "
                   "back on a later run with the same walks and models (a new filter scored "
                   "without rendering again).",
        show_default="none: render every run",
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q",
                               help="No progress and no stage lines (--json implies it)."),
) -> None:
    """Run methods on the evaluation scenes and print the paper's tables."""
    from ocnn_cli.lab.bench.run import BenchError, BenchSettings, run

    if split not in ("test", "val"):
        fail(f"--split {split!r}: use test or val")
    names = None if methods is None else [m.strip() for m in methods.split(",") if m.strip()]
    quiet = quiet or as_json

    def stage(text: str) -> None:
        if not quiet:
            stderr.print(f"{text} ...", markup=False)

    with user_errors(), sigterm_raises(), progress_bar("bench", 0, quiet) as update:
        settings = BenchSettings(data=data, validation=split == "val", episodes=episodes,
                                 quick=quick, progress=update, on_stage=stage,
                                 workers=workers, walks=walks, cache=cache,
                                 condition=None if condition is None else condition.value)
        try:
            result = run(metric, names, settings)
        except BenchError as exc:
            fail(str(exc))
    if out is not None:
        for path in result.write(out):
            if not quiet:
                stderr.print(f"wrote {path}", markup=False)
    if as_json:
        typer.echo(json.dumps(result.payload))
        return
    for table in result.tables:
        console.print(table)
