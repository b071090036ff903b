"""`ocnn demo`: an evaluation scene mapped and queried end to end."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ocnn_cli.commands.common import stderr, stdout_console, user_errors
from ocnn_cli.defaults import DEFAULT_MODEL
from ocnn_cli.lab.bench.metrics import ROTATION_BIN_DEG, TOLERANCES
from ocnn_cli.lab.bench.recall import ROTATION_WITHIN_M
from ocnn_cli.lab.demo import DEMO_QUERIES, DEMO_SCENE, run_demo

console = stdout_console()


def demo(
    out: Path = typer.Option(Path("demo-out"), help="Where the data, map and figure go."),
    scene: str = typer.Option(DEMO_SCENE, help="An evaluation scene (ocnn world list)."),
    queries: int = typer.Option(DEMO_QUERIES, min=1),
    model: str = typer.Option(DEFAULT_MODEL),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Render a scene, map it, localize queries, print recall and draw the answers."""
    from rich.progress import Progress

    with user_errors():
        if quiet or not stderr.is_terminal:
            result = run_demo(out, scene, queries, model)
        else:
            with Progress(console=stderr, transient=True) as bar:
                tasks: dict[str, int] = {}

                def update(stage: str, done: int, total: int) -> None:
                    if stage not in tasks:
                        tasks[stage] = bar.add_task(stage, total=total)
                    bar.update(tasks[stage], completed=done, total=total)

                result = run_demo(out, scene, queries, model, update)
    table = Table(title=f"{result.scene}: recall (%) at error tolerance e (m)",
                  title_justify="left")
    for e in TOLERANCES:
        table.add_column(f"{e:.1f}", justify="right")
    table.add_column("mean", justify="right", style="bold")
    scores = result.scores
    table.add_row(*(f"{100 * r:.1f}" for r in scores.recall_tolerance),
                  f"{100 * scores.mean_recall_tolerance:.1f}")
    console.print(table)
    if scores.rotation_within_bin is not None:
        console.print(f"relative rotation within {ROTATION_BIN_DEG:g} deg of the truth, queries "
                      f"within {ROTATION_WITHIN_M:g} m of their place: "
                      f"{100 * scores.rotation_within_bin:.1f}%")
    answers = Table("query", "closest exemplar", "room", "feature dist", "~metres", "turn (deg)",
                    title="A few answers", title_justify="left")
    for a in result.answers[:5]:
        answers.add_row(a.query, a.best.name, a.best.room or "", f"{a.best.feature_distance:.3f}",
                        "?" if a.metres is None else f"{a.metres:.2f}",
                        "-" if a.best.rotation_deg is None else f"{a.best.rotation_deg:.1f}")
    console.print(answers)
    console.print(f"map: {result.map_path} ({result.exemplars} exemplars); "
                  f"figure: {result.figure}")
