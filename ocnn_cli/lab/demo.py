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

from ocnn_cli.defaults import DEFAULT_MODEL
from ocnn_cli.descriptors import load_embedder
from ocnn_cli.lab.bench.method import Predictions
from ocnn_cli.lab.bench.metrics import DISTANCE_TOLERANCE, correct_within
from ocnn_cli.lab.bench.recall import MethodResult, score_scene
from ocnn_cli.lab.world.datasets import generate_test_set
from ocnn_cli.lab.world.preview import draw_floor_plan
from ocnn_cli.lab.world.protocol import SPARSE_SPACING, TestSplit
from ocnn_cli.lab.world.scenes import load_scene
from ocnn_cli.localize import Answer, localize_files
from ocnn_cli.mapping import build_map
from ocnn_cli.models.poses import Pose, read_poses

DEMO_SCENE = "home-11"
DEMO_QUERIES = 120


@dataclass
class DemoResult:
    scene: str
    map_path: Path
    exemplars: int
    answers: list[Answer]
    scores: MethodResult  # the bench's scoring of the answers (recall, rotation)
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
    rotation = [a.best.rotation_deg for a in answers]
    predictions = Predictions(
        exemplar=[a.best.name for a in answers],
        rotation_deg=None if None in rotation else np.asarray(rotation, float),
        feature_distance=np.asarray([a.best.feature_distance for a in answers]),
        metres=np.asarray([np.nan if a.metres is None else a.metres for a in answers]),
        seconds_per_query=[],
    )
    scores = score_scene(model, scene_id, map_poses, query_poses, predictions)
    figure = out / "demo-answers.png"
    draw_answers(scene_id, map_poses, query_poses, scores, figure)
    return DemoResult(scene_id, map_path, len(map_poses), answers, scores, figure)


def draw_answers(scene_id: str, map_poses: dict[str, Pose], query_poses: dict[str, Pose],
                 scores: MethodResult, path: Path) -> None:
    """Queries joined to the exemplar the map answered: green within 0.5 m, red otherwise."""
    fig = Figure(figsize=(10, 8), dpi=110)
    ax = fig.add_subplot()
    draw_floor_plan(ax, load_scene(scene_id), queries=0)
    query_xy = np.array([[p.x, p.y] for p in query_poses.values()])
    predicted_xy = np.array([[map_poses[n].x, map_poses[n].y] for n in scores.predicted])
    good = correct_within(scores.error_m, (DISTANCE_TOLERANCE,))[:, 0]
    for ok, colour, label in ((True, "#2e7d32", f"answer within {DISTANCE_TOLERANCE:g} m"),
                              (False, "#c62828", "answer farther")):
        chosen = good == ok
        for q, p in zip(query_xy[chosen], predicted_xy[chosen]):
            ax.plot([q[0], p[0]], [q[1], p[1]], "-", color=colour, lw=0.8, zorder=11)
        ax.plot(query_xy[chosen, 0], query_xy[chosen, 1], "o", color=colour, ms=3, zorder=12,
                label=f"query, {label} ({int(chosen.sum())})")
    ax.set_title(f"{scene_id}: {len(query_xy)} queries against {len(map_poses)} exemplars; "
                 f"recall {100 * scores.recall_at(DISTANCE_TOLERANCE):.0f}% at "
                 f"{DISTANCE_TOLERANCE:g} m, mean over e=0..1 m "
                 f"{100 * scores.mean_recall_tolerance:.1f}%")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)

