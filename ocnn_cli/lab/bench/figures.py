"""Bench results as PNG figures shaped like the paper's (matplotlib, no global backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ocnn_cli.lab.bench.metrics import DISTANCE_BINS, TOLERANCES  # noqa: E402
from ocnn_cli.lab.bench.navigation import NavigationResult  # noqa: E402
from ocnn_cli.lab.bench.recall import MethodResult  # noqa: E402
from ocnn_cli.lab.bench.speed import SpeedResult  # noqa: E402
from ocnn_cli.lab.navigation.policy import MAX_STEPS, TOLERANCE  # noqa: E402

KINDS = ("tolerance", "distance")


def recall_filename(kind: str, condition: str = "as-mapped") -> str:
    """``recall_<kind>.png`` as mapped, ``recall_<kind>_<condition>.png`` otherwise."""
    return f"recall_{kind}{'' if condition == 'as-mapped' else '_' + condition}.png"


def _titled(title: str, condition: str) -> str:
    return f"{title} ({'as mapped' if condition == 'as-mapped' else condition})"


def _recall_axes(ax, results: list[MethodResult], kind: str, title: str) -> None:
    """Recall curves of ``kind`` (tolerance: over e; distance: over distance bins), each with
    its 95% bootstrap interval as a band."""
    ax.set_title(title)
    if not results:
        ax.text(0.5, 0.5, "not run", ha="center", va="center", transform=ax.transAxes)
        return
    for r in results:
        ci = r.intervals()
        if kind == "tolerance":
            x, y, bands = np.asarray(TOLERANCES), r.recall_tolerance, ci.recall_tolerance
            label = f"{r.name} ({100 * r.mean_recall_tolerance:.1f})"
        else:
            x, y, bands = np.arange(len(DISTANCE_BINS)), r.recall_distance, ci.recall_distance
            label = r.name
        (line,) = ax.plot(x, 100 * y, marker="o", ms=3, label=label)
        ax.fill_between(x, [100 * b.low for b in bands], [100 * b.high for b in bands],
                        color=line.get_color(), alpha=0.15, linewidth=0)
    if kind == "tolerance":
        ax.set_xlabel("error tolerance e (m)")
        ax.set_ylabel("recall (%), band: 95% interval")
        ax.legend(fontsize=8, title="method (mean)", title_fontsize=8)
    else:
        ax.set_xticks(np.arange(len(DISTANCE_BINS)),
                      [f"{low:g}-{high:g}" for low, high in DISTANCE_BINS])
        ax.set_xlabel("distance to the true closest place (m)")
        ax.set_ylabel("recall at e = 0.5 m (%), band: 95% interval")
        ax.legend(fontsize=8)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)


def plot_recall(results: list[MethodResult], path: Path, kind: str,
                condition: str = "as-mapped") -> Path:
    """One panel of recall curves (``kind``: tolerance or distance) under ``condition``."""
    fig, ax = plt.subplots(figsize=(5.5, 4))
    _recall_axes(ax, results, kind, _titled(f"Recall-{kind}", condition))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_recall_panels(baselines: list[MethodResult], ablation: list[MethodResult], path: Path,
                       kind: str, condition: str = "as-mapped") -> Path:
    """The paper's figure layout: left O-CNN against the baselines, right the ablation."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    _recall_axes(left, baselines, kind, _titled(f"Recall-{kind}: O-CNN and baselines", condition))
    _recall_axes(right, ablation, kind, _titled(f"Recall-{kind}: ablation", condition))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_speed(speed: list[SpeedResult], path: Path) -> Path:
    """Median ms per query (bars) with the 10th-90th percentile spread, log scale."""
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(speed) + 1.4))
    names = [s.name for s in speed]
    median = np.array([s.median_ms for s in speed])
    spread = np.array([[s.median_ms - s.p10_ms, s.p90_ms - s.median_ms] for s in speed]).T
    ax.barh(names, median, xerr=spread, color="tab:blue", alpha=0.8, capsize=3)
    for y, s in enumerate(speed):
        ax.text(s.p90_ms * 1.1, y, f"{s.median_ms:.1f} ms ({s.ratio_to_reference:.1f}x)",
                va="center", fontsize=8)
    ax.set_xscale("log")
    ax.set_xlim(right=median.max() * 8)
    ax.invert_yaxis()
    ax.set_xlabel("ms per query (median, 10th-90th percentile), this machine's CPU")
    ax.set_title(f"Per-query time, one run (ratio to {speed[0].reference})")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_navigation_table(results: list[NavigationResult], paper: dict, path: Path) -> Path:
    """The paper's navigation table, ours beside theirs (``paper``: paper.json)."""
    rows = []
    for r in results:
        theirs = paper["navigation"].get(r.name, {})
        ci = r.success_interval()
        rows.append([r.name, str(len(r.episodes)),
                     f"{100 * r.success_rate:.0f}% [{100 * ci.low:.0f}, {100 * ci.high:.0f}]",
                     f"{r.mean_steps:.2f}", f"{r.mean_path_length:.2f} m",
                     f"{100 * theirs['success_rate']:.0f}%" if theirs else "-",
                     f"{theirs['mean_steps']:.2f}" if theirs else "-"])
    fig, ax = plt.subplots(figsize=(9, 0.45 * len(rows) + 1.1))
    ax.axis("off")
    table = ax.table(cellText=rows, loc="center", cellLoc="center",
                     colLabels=["method", "episodes", "success [95% Wilson]", "avg. steps",
                                "avg. path", "paper: success", "paper: avg. steps"])
    table.auto_set_font_size(False)
    table.set_fontsize(10)
    table.scale(1, 1.6)
    ax.set_title(f"Local navigation: within {TOLERANCE:g} m of the target in {MAX_STEPS} steps")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_trajectory(walk: dict, path: Path) -> Path:
    """A walk over its scene's floor plan: the true path, the per-frame answers and the
    filtered ones (`ocnn bench --metric sequence`); the room left out of the map hatched."""
    from matplotlib.patches import Rectangle

    from ocnn_cli.lab.world.preview import draw_floor_plan
    from ocnn_cli.lab.world.scenes import load_scene

    scene = load_scene(walk["scene"])
    fig, ax = plt.subplots(figsize=(9, 8))
    draw_floor_plan(ax, scene, queries=0)
    x0, y0, x1, y1 = scene.rooms[walk["left_out"]].rect
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, hatch="//", zorder=7,
                           color="#555555", label="left out of the map"))
    truth, kidnap = walk["truth"], walk["kidnap"]
    legs = [truth] if kidnap is None else [truth[:kidnap], truth[kidnap:]]
    for i, leg in enumerate(legs):
        ax.plot(leg[:, 0], leg[:, 1], "-", color="black", lw=2.5, zorder=9,
                label="true path" if i == 0 else None)
    if kidnap is not None:
        ax.plot(*truth[kidnap], "*", color="black", ms=14, zorder=10, label="kidnapped here")
    ax.plot(walk["per-frame"][:, 0], walk["per-frame"][:, 1], "o", color="tab:orange", ms=3,
            alpha=0.7, zorder=9, label="per-frame answers")
    ax.plot(walk["filtered"][:, 0], walk["filtered"][:, 1], "-", color="tab:green", lw=1.5,
            zorder=9, label="filtered answers")
    ax.set_title(f"{walk['method']}: a walk in {walk['scene']} ({walk['condition']}), "
                 f"{len(truth)} frames at 5 Hz")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
