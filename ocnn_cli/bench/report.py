"""Bench results as tables for people: rich tables on the terminal, Markdown for summary.md.

Figures are in `figures.py`; this module needs no matplotlib.
"""

from __future__ import annotations

from rich.table import Table

from ocnn_cli.bench.metrics import DISTANCE_BINS, TOLERANCES
from ocnn_cli.bench.navigation import NavigationResult
from ocnn_cli.bench.recall import MethodResult
from ocnn_cli.bench.speed import SpeedResult, speed_of
from ocnn_cli.navigation.policy import MAX_STEPS, TOLERANCE


def _pct(value: float | None) -> str:
    return "-" if value is None or value != value else f"{100 * value:.1f}"


def recall_tolerance_table(results: list[MethodResult]) -> Table:
    table = Table(title="Recall (%) at error tolerance e (m)", title_justify="left")
    table.add_column("method")
    for e in TOLERANCES:
        table.add_column(f"{e:.1f}", justify="right")
    table.add_column("mean", justify="right", style="bold")
    table.add_column("rot<=18deg", justify="right")
    table.add_column("metres+-0.5", justify="right")
    table.add_column("ms/query", justify="right")
    for r in results:
        table.add_row(
            r.name,
            *(_pct(v) for v in r.recall_tolerance),
            _pct(r.mean_recall_tolerance),
            _pct(r.rotation_within_bin),
            _pct(r.metres_within_half_m),
            f"{speed_of(r.name, r.seconds).median_ms:.1f}",
        )
    return table


def recall_distance_table(results: list[MethodResult]) -> Table:
    table = Table(title="Recall (%) at e = 0.5 m by distance to the true place (m)",
                  title_justify="left")
    table.add_column("method")
    for low, high in DISTANCE_BINS:
        table.add_column(f"{low:g}-{high:g}", justify="right")
    for r in results:
        table.add_row(r.name, *(_pct(v) for v in r.recall_distance))
    if results:
        table.add_row("(queries)", *(str(c) for c in results[0].recall_distance_counts),
                      style="dim")
    return table


def navigation_table(results: list[NavigationResult]) -> Table:
    table = Table("method", "episodes", "success (%)", "mean steps", "mean path (m)",
                  title=f"Local navigation (success: within {TOLERANCE:g} m in {MAX_STEPS} "
                        "steps)", title_justify="left")
    for r in results:
        table.add_row(r.name, str(len(r.episodes)), _pct(r.success_rate),
                      f"{r.mean_steps:.2f}", f"{r.mean_path_length:.2f}")
    return table


def speed_table(results: list[SpeedResult], title: str) -> Table:
    reference = results[0].reference if results else None
    table = Table("method", "queries", "median ms", "p10-p90 ms", f"x {reference}",
                  title=title, title_justify="left")
    for r in results:
        table.add_row(r.name, str(r.queries), f"{r.median_ms:.1f}",
                      f"{r.p10_ms:.1f}-{r.p90_ms:.1f}", f"{r.ratio_to_reference:.2f}")
    return table


def _md(value: float | None, digits: int = 1, scale: float = 100.0) -> str:
    return "-" if value is None or value != value else f"{scale * value:.{digits}f}"


def markdown_summary(results: dict) -> str:
    """The tables of a `--metric all` results.json (as a dict), in Markdown, paper beside ours."""
    paper = results["paper"]
    speed = {s["name"]: s for s in results["speed"]}
    lines = ["| method | mean recall-tolerance (%) | paper | recall at 0.5 m (%) "
             "| rotation within 18 deg (%) | metres within 0.5 m (%) | ms/query (median) |",
             "|---|---|---|---|---|---|---|"]
    for r in results["recall"]:
        at_half = r["recall_tolerance"][r["tolerances_m"].index(0.5)]
        theirs = paper["mean_recall_tolerance"].get(r["name"])
        lines.append(f"| {r['name']} | {_md(r['mean_recall_tolerance'])} | "
                     f"{'-' if theirs is None else theirs} | {_md(at_half)} | "
                     f"{_md(r['rotation_within_18deg'])} | {_md(r['metres_within_0.5m'])} | "
                     f"{speed[r['name']]['median_ms']:.1f} |")
    bins = [f"{lo:g}-{hi:g} m" for lo, hi in results["recall"][0]["distance_bins_m"]]
    lines += ["", "| method | " + " | ".join(bins) + " |", "|---" * (len(bins) + 1) + "|"]
    for r in results["recall"]:
        lines.append(f"| {r['name']} | " + " | ".join(_md(v) for v in r["recall_distance"])
                     + " |")
    lines.append("| (queries) | " + " | ".join(
        str(c) for c in results["recall"][0]["recall_distance_counts"]) + " |")
    if results["navigation"]:
        lines += ["", "| method | episodes | success (%) | mean steps | mean path (m) "
                  "| reached / stuck / timeout | paper: success | paper: steps |",
                  "|---|---|---|---|---|---|---|---|"]
        for n in results["navigation"]:
            theirs = paper["navigation"].get(n["name"], {})
            o = n["outcomes"]
            lines.append(
                f"| {n['name']} | {n['episodes']} | {_md(n['success_rate'], 0)} | "
                f"{n['mean_steps']:.2f} | {n['mean_path_length_m']:.2f} | "
                f"{o['reached']} / {o['stuck']} / {o['timeout']} | "
                f"{_md(theirs.get('success_rate'), 0)} | {theirs.get('mean_steps', '-')} |")
    lines += ["", f"| method | median ms | p10-p90 ms | x {results['reference']} | paper ms |",
              "|---|---|---|---|---|"]
    for s in results["speed"]:
        lines.append(f"| {s['name']} | {s['median_ms']:.1f} | {s['p10_ms']:.1f}-"
                     f"{s['p90_ms']:.1f} | {s['ratio_to_reference']:.2f} | "
                     f"{paper['ms_per_query'].get(s['name'], '-')} |")
    if results.get("precision_recall"):
        from ocnn_cli.bench.precision_recall_report import markdown_table

        lines += ["", markdown_table(results["precision_recall"]).rstrip("\n")]
    return "\n".join(lines) + "\n"
