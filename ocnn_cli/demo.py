"""The demo: one evaluation scene end to end, as a user would run it.

Render the scene's mapping stage and a set of localization queries, build a map from the
first with the shipped model, query the second, then report recall and draw the answers
on the floor plan.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ocnn_cli.bench.metrics import angle_error_deg, ground_truth_places, recall_tolerance
from ocnn_cli.descriptors import DEFAULT_MODEL, load_embedder
from ocnn_cli.localize import Answer, localize_files
from ocnn_cli.mapping import build_map
from ocnn_cli.poses import read_poses
from ocnn_cli.world.datasets import generate_test_set
from ocnn_cli.world.preview import draw_floor_plan
from ocnn_cli.world.protocol import SPARSE_SPACING, TestSplit
from ocnn_cli.world.scenes import load_scene

DEMO_SCENE = "home-11"
DEMO_QUERIES = 120


@dataclass
class DemoResult:
    scene: str
    map_path: Path
    exemplars: int
    answers: list[Answer]
    recall: np.ndarray  # at metrics.TOLERANCES
    rotation_within_bin: float
    figure: Path


Progress = Callable[[str, int, int], None]


def run_demo(
    out: Path,
    scene_id: str = DEMO_SCENE,
    queries: int = DEMO_QUERIES,
    model: str = DEFAULT_MODEL,
    progress: Progress | None = None,
) -> DemoResult:
    out = Path(out)
    data = out / "data"
    shutil.rmtree(data, ignore_errors=True)
    report = (lambda stage: (lambda done, total: progress(stage, done, total))) if progress \
        else (lambda stage: None)
    split = TestSplit(spacing=SPARSE_SPACING, queries_per_scene=queries, nfov_size=0)
    generate_test_set(data, split, [scene_id], progress=report("rendering"))
    mapping_dir, queries_dir = data / scene_id / "mapping", data / scene_id / "localization"
    map_path = out / "map"
    embedder = load_embedder(model)
    build_map(mapping_dir, map_path, embedder, rebuild=True, progress=report("mapping"))
    query_poses = read_poses(queries_dir / "poses.csv")
    paths = [queries_dir / name for name in query_poses]
    answers = []
    on_query = report("querying")
    for i, answer in enumerate(localize_files(paths, map_path, top_k=3), start=1):
        answers.append(answer)
        if on_query:
            on_query(i, len(paths))
    map_poses = read_poses(mapping_dir / "poses.csv")
    map_names = list(map_poses)
    map_xy = np.array([[map_poses[n].x, map_poses[n].y] for n in map_names])
    query_xy = np.array([[p.x, p.y] for p in query_poses.values()])
    predicted_xy = np.array([[a.best.x, a.best.y] for a in answers])
    truth_xy = map_xy[ground_truth_places(query_xy, map_xy)]
    recall = recall_tolerance(predicted_xy, truth_xy)
    true_rotation = np.array(
        [(map_poses[a.best.name].yaw_deg - p.yaw_deg) % 360
         for a, p in zip(answers, query_poses.values())]
    )
    rotations = np.array([a.best.rotation_deg for a in answers])
    within_bin = float((angle_error_deg(rotations, true_rotation) <= 18.0).mean())
    figure = out / "demo-answers.png"
    draw_answers(scene_id, map_xy, query_xy, predicted_xy, truth_xy, recall, figure)
    return DemoResult(scene_id, map_path, len(map_names), answers, recall, within_bin, figure)


def draw_answers(scene_id, map_xy, query_xy, predicted_xy, truth_xy, recall, path: Path) -> None:
    """Queries joined to the exemplar the map answered: green within 0.5 m, red otherwise."""
    fig = Figure(figsize=(10, 8), dpi=110)
    ax = fig.add_subplot()
    draw_floor_plan(ax, load_scene(scene_id), queries=0)
    good = np.linalg.norm(predicted_xy - truth_xy, axis=1) <= 0.5 + 1e-6
    for ok, colour, label in ((True, "#2e7d32", "answer within 0.5 m"),
                              (False, "#c62828", "answer farther")):
        chosen = good == ok
        for q, p in zip(query_xy[chosen], predicted_xy[chosen]):
            ax.plot([q[0], p[0]], [q[1], p[1]], "-", color=colour, lw=0.8, zorder=11)
        ax.plot(query_xy[chosen, 0], query_xy[chosen, 1], "o", color=colour, ms=3, zorder=12,
                label=f"query, {label} ({int(chosen.sum())})")
    mean = 100 * recall.mean()
    ax.set_title(f"{scene_id}: {len(query_xy)} queries against {len(map_xy)} exemplars; "
                 f"recall {100 * recall[5]:.0f}% at 0.5 m, mean over e=0..1 m {mean:.1f}%")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)

