"""Bench results for people: rich tables, JSON, and PNG figures shaped like the paper's."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from rich.table import Table  # noqa: E402

from ocnn_cli.bench.metrics import DISTANCE_BINS, TOLERANCES  # noqa: E402
from ocnn_cli.bench.recall import MethodResult  # noqa: E402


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
            f"{r.ms_per_query_median:.1f}",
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


def write_json(results: list[MethodResult], path: Path, extra: dict | None = None) -> None:
    payload = {**(extra or {}), "methods": [r.to_dict() for r in results]}
    Path(path).write_text(json.dumps(payload, indent=2))


def plot_recall_tolerance(results: list[MethodResult], path: Path, title: str = "") -> None:
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for r in results:
        ax.plot(TOLERANCES, [100 * v for v in r.recall_tolerance], marker="o", ms=3,
                label=f"{r.name} ({100 * r.mean_recall_tolerance:.1f})")
    ax.set_xlabel("error tolerance e (m)")
    ax.set_ylabel("recall (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, title="method (mean)", title_fontsize=8)
    ax.set_title(title or "Recall-tolerance")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_recall_distance(results: list[MethodResult], path: Path, title: str = "") -> None:
    fig, ax = plt.subplots(figsize=(5.5, 4))
    labels = [f"{low:g}-{high:g}" for low, high in DISTANCE_BINS]
    for r in results:
        ax.plot(labels, [100 * v for v in r.recall_distance], marker="o", ms=3, label=r.name)
    ax.set_xlabel("distance to the true closest place (m)")
    ax.set_ylabel("recall at e = 0.5 m (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "Recall-distance")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _recall_axes(ax, results: list[MethodResult], kind: str, title: str) -> None:
    ax.set_title(title)
    if not results:
        ax.text(0.5, 0.5, "not run", ha="center", va="center", transform=ax.transAxes)
        return
    if kind == "tolerance":
        for r in results:
            ax.plot(TOLERANCES, [100 * v for v in r.recall_tolerance], marker="o", ms=3,
                    label=f"{r.name} ({100 * r.mean_recall_tolerance:.1f})")
        ax.set_xlabel("error tolerance e (m)")
        ax.set_ylabel("recall (%)")
        ax.legend(fontsize=8, title="method (mean)", title_fontsize=8)
    else:
        labels = [f"{low:g}-{high:g}" for low, high in DISTANCE_BINS]
        for r in results:
            ax.plot(labels, [100 * v for v in r.recall_distance], marker="o", ms=3, label=r.name)
        ax.set_xlabel("distance to the true closest place (m)")
        ax.set_ylabel("recall at e = 0.5 m (%)")
        ax.legend(fontsize=8)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)


def plot_recall_panels(baselines: list[MethodResult], ablation: list[MethodResult], path: Path,
                       kind: str) -> Path:
    """The paper's figure layout: left O-CNN against the baselines, right the ablation."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    name = "Recall-tolerance" if kind == "tolerance" else "Recall-distance"
    _recall_axes(left, baselines, kind, f"{name}: O-CNN and baselines")
    _recall_axes(right, ablation, kind, f"{name}: ablation")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_speed(speed: list[dict], path: Path) -> Path:
    """Median ms per query (bars) with the 10th-90th percentile spread, log scale."""
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(speed) + 1.4))
    names = [s["name"] for s in speed]
    median = np.array([s["median_ms"] for s in speed])
    spread = np.array([[m - s["p10_ms"], s["p90_ms"] - m] for m, s in zip(median, speed)]).T
    ax.barh(names, median, xerr=spread, color="tab:blue", alpha=0.8, capsize=3)
    for y, s in enumerate(speed):
        ax.text(s["p90_ms"] * 1.1, y, f"{s['median_ms']:.1f} ms ({s['ratio_to_ocnn']:.1f}x)",
                va="center", fontsize=8)
    ax.set_xscale("log")
    ax.set_xlim(right=median.max() * 8)
    ax.invert_yaxis()
    ax.set_xlabel("ms per query (median, 10th-90th percentile), this machine's CPU")
    ax.set_title("Per-query time, one run (ratio to ocnn-clcr)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_navigation_table(results, paper: dict, path: Path) -> Path:
    """The paper's navigation table, ours beside theirs."""
    rows = []
    for r in results:
        theirs = paper.get(r.name, {})
        rows.append([r.name, str(len(r.episodes)), f"{100 * r.success_rate:.0f}%",
                     f"{r.mean_steps:.2f}", f"{r.mean_path_length:.2f} m",
                     f"{100 * theirs['success_rate']:.0f}%" if theirs else "-",
                     f"{theirs['mean_steps']:.2f}" if theirs else "-"])
    fig, ax = plt.subplots(figsize=(9, 0.45 * len(rows) + 1.1))
    ax.axis("off")
    table = ax.table(cellText=rows, loc="center", cellLoc="center",
                     colLabels=["method", "episodes", "success", "avg. steps", "avg. path",
                                "paper: success", "paper: avg. steps"])
    table.auto_set_font_size(False)
    table.set_fontsize(10)
    table.scale(1, 1.6)
    ax.set_title("Local navigation: within 0.3 m of the target in 100 steps")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def _md(value: float | None, digits: int = 1, scale: float = 100.0) -> str:
    return "-" if value is None or value != value else f"{scale * value:.{digits}f}"


def markdown_summary(results: dict) -> str:
    """The tables of a `--metric all` results.json (as a dict), in Markdown, paper beside ours."""
    paper = results["paper"]
    lines = ["| method | mean recall-tolerance (%) | paper | recall at 0.5 m (%) "
             "| rotation within 18 deg (%) | metres within 0.5 m (%) | ms/query (median) |",
             "|---|---|---|---|---|---|---|"]
    for r in results["recall"]:
        at_half = r["recall_tolerance"][r["tolerances_m"].index(0.5)]
        theirs = paper["mean_recall_tolerance"].get(r["name"])
        lines.append(f"| {r['name']} | {_md(r['mean_recall_tolerance'])} | "
                     f"{'-' if theirs is None else theirs} | {_md(at_half)} | "
                     f"{_md(r['rotation_within_18deg'])} | {_md(r['metres_within_0.5m'])} | "
                     f"{r['ms_per_query_median']:.1f} |")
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
    lines += ["", "| method | median ms | p10-p90 ms | x ocnn-clcr | paper ms |",
              "|---|---|---|---|---|"]
    for s in results["speed"]:
        lines.append(f"| {s['name']} | {s['median_ms']:.1f} | {s['p10_ms']:.1f}-"
                     f"{s['p90_ms']:.1f} | {s['ratio_to_ocnn']:.2f} | "
                     f"{paper['ms_per_query'].get(s['name'], '-')} |")
    return "\n".join(lines) + "\n"
