"""Bench results for people: rich tables, JSON, and PNG figures shaped like the paper's."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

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
