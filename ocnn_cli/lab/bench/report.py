"""Bench results as tables for people: rich tables on the terminal, Markdown for summary.md.

Figures are in `figures.py`; this module needs no matplotlib.
"""

from __future__ import annotations

import math

from rich.table import Table

from ocnn_cli.lab.bench.intervals import Interval
from ocnn_cli.lab.bench.metrics import DISTANCE_BINS, TOLERANCES
from ocnn_cli.lab.bench.navigation import NavigationResult
from ocnn_cli.lab.bench.recall import MethodResult
from ocnn_cli.lab.bench.speed import SpeedResult, speed_of
from ocnn_cli.lab.navigation.policy import MAX_STEPS, TOLERANCE


def _pct(value: float | None) -> str:
    return "-" if value is None or value != value else f"{100 * value:.1f}"


def _ci(interval: Interval, signed: bool = False) -> str:
    """``64.5 [62.1, 66.9]`` in percent (points for a signed difference)."""
    if interval.estimate != interval.estimate:
        return "-"
    return f"{_number(interval.estimate, signed)} {_bounds(interval, signed)}"


def _number(share: float, signed: bool = False) -> str:
    return f"{100 * share:{'+.1f' if signed else '.1f'}}"


def _bounds(interval: Interval, signed: bool = False) -> str:
    """``[62.1, 66.9]`` in percent; ``[-]`` without an interval."""
    if interval.low != interval.low:
        return "[-]"
    return f"[{_number(interval.low, signed)}, {_number(interval.high, signed)}]"


def _half_width(interval: Interval) -> str:
    """The interval as +- half its width, in percent (compact, for per-e rows)."""
    if interval.low != interval.low:
        return "-"
    return f"±{50 * (interval.high - interval.low):.1f}"


def ordering(a: str, b: str, difference: Interval, what: str) -> str:
    """A sentence comparing a and b on ``what`` from the paired interval of a - b (a share):
    one is called ahead of the other only when the interval excludes 0."""
    d, low, high = (100 * v for v in (difference.estimate, difference.low, difference.high))
    if d != d:
        return f"{a} and {b} cannot be compared on {what} (no paired data)."
    if low != low:
        return (f"{a} and {b} are not told apart on {what}: {a} minus {b} is {d:+.1f} points, "
                "with too few paired items a scene for an interval.")
    ci = f"95% paired interval {low:+.1f} to {high:+.1f} points"
    if not difference.excludes_zero():
        return (f"{a} and {b} are not told apart on {what}: {a} minus {b} is {d:+.1f} points "
                f"({ci}, which includes 0).")
    first, second = (a, b) if d > 0 else (b, a)
    return f"{first} is ahead of {second} on {what} by {abs(d):.1f} points ({a} minus {b}: {ci})."


def condition_label(condition: str) -> str:
    """How a condition is named for people: "as mapped" or "rearranged"."""
    return "as mapped" if condition == "as-mapped" else condition


def recall_tolerance_table(results: list[MethodResult], reference: MethodResult,
                           condition: str = "as-mapped") -> Table:
    table = Table(title=f"Recall (%) at error tolerance e (m), {condition_label(condition)}; "
                        "dim rows: 95% bootstrap intervals (over queries, within scenes; "
                        "paired for the difference)",
                  title_justify="left")
    table.add_column("method")
    for e in TOLERANCES:
        table.add_column(f"{e:.1f}", justify="right")
    table.add_column("mean", justify="right", style="bold")
    table.add_column(f"- {reference.name}", justify="right")
    table.add_column("rot<=18deg", justify="right")
    table.add_column("metres+-0.5", justify="right")
    table.add_column("ms/query", justify="right")
    for r in results:
        ci = r.intervals()
        versus = None if r is reference else r.difference_to(reference).mean_recall_tolerance
        table.add_row(
            r.name,
            *(_pct(v) for v in r.recall_tolerance),
            _pct(r.mean_recall_tolerance),
            "-" if versus is None else _number(versus.estimate, signed=True),
            _pct(r.rotation_within_bin),
            _pct(r.metres_within_half_m),
            f"{speed_of(r.name, r.seconds).median_ms:.1f}",
        )
        table.add_row("", *(_half_width(i) for i in ci.recall_tolerance),
                      _bounds(ci.mean_recall_tolerance),
                      "" if versus is None else _bounds(versus, signed=True), style="dim")
    return table


def recall_distance_table(results: list[MethodResult], reference: MethodResult,
                          condition: str = "as-mapped") -> Table:
    table = Table(title="Recall (%) at e = 0.5 m by distance to the true place (m), "
                        f"{condition_label(condition)}; dim rows: 95% intervals; last column: "
                        f"0-0.5 m minus {reference.name}, paired",
                  title_justify="left")
    table.add_column("method")
    for low, high in DISTANCE_BINS:
        table.add_column(f"{low:g}-{high:g}", justify="right")
    table.add_column(f"- {reference.name}", justify="right")
    for r in results:
        versus = None if r is reference else r.difference_to(reference).recall_distance[0]
        table.add_row(r.name, *(_pct(v) for v in r.recall_distance),
                      "-" if versus is None else _number(versus.estimate, signed=True))
        table.add_row("", *(_half_width(i) for i in r.intervals().recall_distance),
                      "" if versus is None else _bounds(versus, signed=True), style="dim")
    if results:
        table.add_row("(queries)", *(str(c) for c in results[0].recall_distance_counts), "",
                      style="dim")
    return table


def navigation_table(results: list[NavigationResult], reference: NavigationResult) -> Table:
    table = Table("method", "episodes", "success (%) [95% Wilson]",
                  f"success - {reference.name} [paired CI]", "mean steps", "mean path (m)",
                  title=f"Local navigation (success: within {TOLERANCE:g} m in {MAX_STEPS} "
                        "steps; the same episodes for every method)", title_justify="left")
    for r in results:
        versus = "-" if r is reference else _ci(r.difference_to(reference), signed=True)
        table.add_row(r.name, str(len(r.episodes)), _ci(r.success_interval()), versus,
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


def md(value: float | None, digits: int = 1, scale: float = 100.0) -> str:
    """A share of results.json in percent; ``-`` for None or NaN."""
    return "-" if value is None or value != value else f"{scale * value:.{digits}f}"


def _interval(d: dict) -> Interval:
    """An Interval from its JSON form (None: NaN)."""
    return Interval(*(math.nan if d[k] is None else d[k] for k in ("estimate", "low", "high")))


def md_ci(d: dict | None, signed: bool = False) -> str:
    """An interval of results.json (a dict) as ``64.5 [62.1, 66.9]``; ``-`` for None."""
    return "-" if d is None else _ci(_interval(d), signed)


def _markdown_recall(recall: list[dict], ref: str, paper: dict,
                     with_paper: bool = True) -> list[str]:
    """The recall tables of one condition (the paper's numbers are as mapped); the times are
    each row's own: the warm queries of that condition's run."""
    half = recall[0]["tolerances_m"].index(0.5)
    lines = [f"| method | mean recall-tolerance (%) | minus {ref} (points) | paper "
             "| recall at 0.5 m (%) | rotation within 18 deg (%) | metres within 0.5 m (%) "
             "| ms/query (median) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in recall:
        theirs = paper["mean_recall_tolerance"].get(r["name"]) if with_paper else None
        versus = r["versus_reference"]
        lines.append(
            f"| {r['name']} | {md_ci(r['intervals']['mean_recall_tolerance'])} | "
            f"{md_ci(versus and versus['mean_recall_tolerance'], signed=True)} | "
            f"{'-' if theirs is None else theirs} | "
            f"{md_ci(r['intervals']['recall_tolerance'][half])} | "
            f"{md(r['rotation_within_18deg'])} | {md(r['metres_within_0.5m'])} | "
            f"{r['speed']['median_ms']:.1f} |")
    tolerances = [f"{e:g} m" for e in recall[0]["tolerances_m"]]
    lines += ["", "Recall (%) at each tolerance e [95% interval]:", "",
              "| method | " + " | ".join(tolerances) + " |",
              "|---" * (len(tolerances) + 1) + "|"]
    for r in recall:
        lines.append(f"| {r['name']} | "
                     + " | ".join(md_ci(i) for i in r["intervals"]["recall_tolerance"]) + " |")
    bins = [f"{lo:g}-{hi:g} m" for lo, hi in recall[0]["distance_bins_m"]]
    lines += ["", "Recall (%) at e = 0.5 m by the query's distance to its place "
              "[95% interval]:", "",
              "| method | " + " | ".join(bins) + " |", "|---" * (len(bins) + 1) + "|"]
    for r in recall:
        lines.append(f"| {r['name']} | "
                     + " | ".join(md_ci(i) for i in r["intervals"]["recall_distance"]) + " |")
    lines.append("| (queries) | " + " | ".join(
        str(c) for c in recall[0]["recall_distance_counts"]) + " |")
    return lines


def markdown_summary(results: dict) -> str:
    """The tables of a `--metric all` results.json (as a dict), in Markdown, paper beside ours,
    every figure with its 95% interval, and sentences that order two methods only where the
    paired interval of their difference excludes 0."""
    paper = results["paper"]
    recall = results["recall"]
    ref = results["reference"]
    lines = [f"Intervals: 95%, bootstrap over queries resampled within scenes "
             f"({recall[0]['intervals']['resamples']} resamples); differences are paired, on "
             f"the same queries or episodes, against {ref}.", ""]
    rearranged = results.get("recall_rearranged")
    if rearranged:
        lines += ["Recall under two conditions on the same query poses and looks: as mapped, "
                  "and rearranged (movable furniture moved, removed or added after mapping).",
                  "", "## As mapped", ""]
    lines += _markdown_recall(recall, ref, paper)
    if rearranged:
        lines += ["", "## Rearranged", ""]
        lines += _markdown_recall(rearranged, ref, paper, with_paper=False)
    if results["navigation"]:
        nav_ref = next((n["versus_reference"]["reference"] for n in results["navigation"]
                        if n["versus_reference"]), results["navigation"][0]["name"])
        lines += ["", "| method | episodes | success (%) [95% Wilson] "
                  f"| minus {nav_ref} (points) | mean steps | mean path (m) "
                  "| reached / stuck / timeout | paper: success | paper: steps |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for n in results["navigation"]:
            theirs = paper["navigation"].get(n["name"], {})
            o = n["outcomes"]
            versus = n["versus_reference"]
            lines.append(
                f"| {n['name']} | {n['episodes']} | {md_ci(n['success_interval'])} | "
                f"{md_ci(versus and versus['success_rate'], signed=True)} | "
                f"{n['mean_steps']:.2f} | {n['mean_path_length_m']:.2f} | "
                f"{o['reached']} / {o['stuck']} / {o['timeout']} | "
                f"{md(theirs.get('success_rate'), 0)} | {theirs.get('mean_steps', '-')} |")
    lines += ["", f"| method | median ms | p10-p90 ms | x {results['reference']} | paper ms |",
              "|---|---|---|---|---|"]
    for s in results["speed"]:
        lines.append(f"| {s['name']} | {s['median_ms']:.1f} | {s['p10_ms']:.1f}-"
                     f"{s['p90_ms']:.1f} | {s['ratio_to_reference']:.2f} | "
                     f"{paper['ms_per_query'].get(s['name'], '-')} |")
    lines += ["", f"Comparisons with {ref} (paired, same queries or episodes):", ""]
    lines += [f"- {sentence}" for sentence in comparison_sentences(results)]
    if results.get("precision_recall"):
        from ocnn_cli.lab.bench.precision_recall_report import markdown_table

        lines += ["", markdown_table(results["precision_recall"]).rstrip("\n")]
    return "\n".join(lines) + "\n"


def comparison_sentences(results: dict) -> list[str]:
    """Every method against the reference: mean recall-tolerance, recall at e = 0 and 0.5 m,
    navigation success; `ordering` decides the wording from the paired interval."""
    sentences = []
    rearranged = results.get("recall_rearranged") or []
    for r in [*results["recall"], *rearranged]:
        versus = r["versus_reference"]
        if versus is None:
            continue
        tolerances = r["tolerances_m"]
        where = "" if not rearranged else f" ({condition_label(r.get('condition', 'as-mapped'))})"
        for what, d in (("mean recall-tolerance", versus["mean_recall_tolerance"]),
                        ("recall at e = 0", versus["recall_tolerance"][tolerances.index(0.0)]),
                        ("recall at e = 0.5 m",
                         versus["recall_tolerance"][tolerances.index(0.5)])):
            sentences.append(ordering(r["name"], versus["reference"], _interval(d),
                                      what + where))
    for n in results["navigation"]:
        versus = n["versus_reference"]
        if versus is not None:
            sentences.append(ordering(n["name"], versus["reference"],
                                      _interval(versus["success_rate"]), "navigation success"))
    return sentences
