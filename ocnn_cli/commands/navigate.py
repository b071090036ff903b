"""`ocnn navigate`: run the heuristic policy once from a start to a target and draw it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from ocnn_cli.commands.common import fail, progress_bar, user_errors
from ocnn_cli.defaults import DEFAULT_MODEL
from ocnn_cli.descriptors import load_embedder
from ocnn_cli.lab.navigation.policy import MAX_STEPS, SPACING
from ocnn_cli.lab.world.datasets import mapping_samples
from ocnn_cli.lab.world.scenes import Scene, load_scene


def _pose(text: str, option: str) -> np.ndarray:
    """X,Y[,YAW] -> (x, y, yaw), yaw 0 (north) when left out."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (2, 3):
        fail(f"{option} {text!r}: expected X,Y or X,Y,YAW (metres, degrees)")
    return np.array(values + [0.0])[:3]


def _target(scene: Scene, text: str) -> np.ndarray:
    """A mapping exemplar by name (00012.png, 00012 or 12) or a position X,Y[,YAW]."""
    if "," in text:
        return _pose(text, "--target")
    exemplars = mapping_samples(scene)
    stem = text.removesuffix(".png")
    if not stem.isdigit() or int(stem) >= len(exemplars):
        fail(f"--target {text!r}: not X,Y nor an exemplar of {scene.id} "
             f"({exemplars[0].name} .. {exemplars[-1].name})")
    sample = exemplars[int(stem)]
    return np.array([sample.x, sample.y, sample.yaw_deg])


def navigate(
    scene_id: str = typer.Argument(..., metavar="SCENE", help="Scene id, e.g. home-11."),
    start: str = typer.Option(..., "--start", help="Start X,Y[,YAW] (metres, degrees; yaw 0)."),
    target: str = typer.Option(
        ..., "--target", help="A mapping exemplar (e.g. 00012.png) or a position X,Y[,YAW]."
    ),
    out: Path = typer.Option(..., "--out", help="Output PNG: the path on the floor plan."),
    model: str = typer.Option(DEFAULT_MODEL, "--model", help="pixels, a model or a checkpoint."),
    spacing: float = typer.Option(SPACING, "--spacing", min=0.01,
                                  help="Search grid spacing (m)."),
    max_steps: int = typer.Option(MAX_STEPS, "--max-steps", min=1,
                                  help="Give up after this many searches."),
    seed: int = typer.Option(0, "--seed", help="Seed of the robot's query-time look."),
) -> None:
    """Drive a robot to a target exemplar with the local gradient-based heuristic policy."""
    from ocnn_cli.lab.navigation.drawing import draw_episode
    from ocnn_cli.lab.navigation.field import EmbedderField
    from ocnn_cli.lab.navigation.policy import Episode
    from ocnn_cli.lab.navigation.policy import navigate as run_episode
    from ocnn_cli.lab.world.render import Appearance

    if out.suffix.lower() != ".png":
        fail(f"--out {str(out)!r}: must be a .png file")
    try:
        scene = load_scene(scene_id)
    except ValueError as exc:
        fail(str(exc))
    pose = _pose(start, "--start")
    goal = _target(scene, target)
    if not scene.is_free(pose[None, :2])[0]:
        fail(f"--start {start!r} is not free floor of {scene.id} (walls, furniture and "
             "doorways are not; see `ocnn world preview`)")
    rooms = scene.room_at(np.array([pose[:2], goal[:2]]))
    if rooms[1] < 0:
        fail(f"--target {target!r} is not inside any room of {scene.id}")
    if rooms[0] != rooms[1]:
        fail(f"--target {target!r} is in room {rooms[1]}, the start in room {rooms[0]}: "
             "the local policy never leaves its room")
    with user_errors():
        embedder = load_embedder(model)
    episode = Episode(scene, goal, pose, Appearance.random(np.random.default_rng(seed)))
    with progress_bar("navigating", max_steps) as update:
        result = run_episode(EmbedderField(embedder), episode, spacing, max_steps,
                             progress=update)
    out.parent.mkdir(parents=True, exist_ok=True)
    draw_episode(result).savefig(out, bbox_inches="tight")
    turn = "no turn" if result.turn_deg is None else f"turned {result.turn_deg:.1f} deg"
    typer.echo(f"{result.outcome} after {result.steps} steps ({turn}, path "
               f"{result.path_length:.2f} m, {result.final_distance:.2f} m from the target); "
               f"wrote {out}")
