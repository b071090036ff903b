"""The local gradient-based heuristic policy (paper Sec. III-C).

The robot holds one target exemplar (a panorama rendered at the target pose, canonical look).
It first turns by the estimated relative rotation (yaw_e - yaw_q: how far to turn right), for
methods that have one; then, each step, it evaluates the feature distance to the target at a
9 x 9 grid of positions around itself (the "potential field") and moves to the minimum. The
yaw stays fixed after the turn. An episode succeeds when the robot is within `tolerance` of the
target within `max_steps` steps; a step is one search and its move.

Choices the paper leaves open:
- When the best cell is the one the robot stands on, the next search uses the same 9 x 9
  grid at the next spacing of `SCALES` (x 0.5, then x 2 and x 4 the base: 0.05 m to look
  between the cells, then 0.2 and 0.4 m, reaching 1.6 m, so that a flat or noisy patch of
  the field does not end the episode); a move resets the spacing. Each search counts as a
  step. A robot that stays put at every spacing is stuck, which ends the episode, a failure
  unless it is already within the tolerance (renders are deterministic for a fixed look:
  searching again would give the same answer).
- The robot's views have one random query-time Appearance per episode (light, tint, camera
  height, sensor noise: the map was made on another day), the target keeps the canonical look.
- Cells must be free (`Scene.is_free`, 0.3 m from walls and furniture) and reachable in a
  straight line through free space; the robot never leaves its room (doorways are not free).

The policy sees a method only through `DistanceField`, so a test double with the true metric
distance can check the policy alone; `navigation.field.EmbedderField` is the real thing.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ocnn_cli.lab.world.scenes import Scene

if TYPE_CHECKING:
    from ocnn_cli.lab.world.render import Appearance

GRID = 9  # cells a side of the local search (paper: 9 x 9)
SPACING = 0.1  # metres between grid cells
SCALES = (1.0, 0.5, 2.0, 4.0)  # spacings (x SPACING) tried while the robot stays put
MAX_STEPS = 100  # searches before the episode times out
TOLERANCE = 0.3  # metres: success radius (paper)
SEGMENT_STEP = 0.05  # metres between the checks of a move's straight line


@dataclass(frozen=True, eq=False)
class Episode:
    """One navigation task: a scene, the target exemplar's pose and a start pose (x, y, yaw),
    and the look of the robot's views (None: canonical)."""

    scene: Scene
    target: np.ndarray
    start: np.ndarray
    look: Appearance | None = None


class DistanceField(Protocol):
    """What the policy needs of a place-recognition method."""

    def distances(self, episode: Episode, positions: np.ndarray, yaw: float) -> np.ndarray:
        """(N,) feature distances to the target from views at positions (N, 2) with this yaw."""
        ...

    def rotation(self, episode: Episode, pose: np.ndarray) -> float | None:
        """Estimated yaw_target - yaw at pose (x, y, yaw) in degrees; None without rotation."""
        ...


@dataclass
class Search:
    """One local search: the cells evaluated (M, 2) and their feature distances (M,)."""

    cells: np.ndarray
    distances: np.ndarray


@dataclass
class EpisodeResult:
    """What happened: outcome reached, stuck or timeout; path (K + 1, 2) from the start."""

    episode: Episode
    outcome: str
    steps: int
    turn_deg: float | None
    yaw: float  # the heading after the turn, kept while moving
    path: np.ndarray
    searches: list[Search]
    spacing: float

    @property
    def success(self) -> bool:
        return self.outcome == "reached"

    @property
    def path_length(self) -> float:
        return float(np.linalg.norm(np.diff(self.path, axis=0), axis=1).sum())

    @property
    def final_distance(self) -> float:
        return float(np.linalg.norm(self.path[-1] - self.episode.target[:2]))

    @property
    def heading_error_deg(self) -> float:
        """Target yaw minus the robot's yaw after the turn, in (-180, 180]."""
        return float(180.0 - (180.0 - (self.episode.target[2] - self.yaw)) % 360.0)

    def to_dict(self) -> dict:
        ep = self.episode
        return {"scene": ep.scene.id, "target": [float(v) for v in ep.target],
                "start": [float(v) for v in ep.start], "outcome": self.outcome,
                "steps": self.steps, "turn_deg": self.turn_deg,
                "heading_error_deg": self.heading_error_deg, "path_length_m": self.path_length,
                "final_distance_m": self.final_distance}


def grid_offsets(spacing: float = SPACING, size: int = GRID) -> np.ndarray:
    """(size^2, 2) offsets of the search grid, row-major; the centre (0, 0) is in the middle."""
    ticks = (np.arange(size) - size // 2) * spacing
    gx, gy = np.meshgrid(ticks, ticks)
    return np.c_[gx.ravel(), gy.ravel()]


def reachable(scene: Scene, here: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Cells that are free and whose straight line from `here` crosses no wall or furniture."""
    ok = scene.is_free(cells)
    lengths = np.linalg.norm(cells - here, axis=1)
    n = max(1, math.ceil(lengths.max() / SEGMENT_STEP))
    t = np.arange(1, n) / n
    line = here + (cells - here)[:, None, :] * t[None, :, None]  # (M, n - 1, 2)
    if line.size:
        ok &= scene.is_free(line.reshape(-1, 2), margin=0.0).reshape(len(cells), -1).all(axis=1)
    return ok


def navigate(distance_field: DistanceField, episode: Episode, spacing: float = SPACING,
             max_steps: int = MAX_STEPS, tolerance: float = TOLERANCE,
             progress: Callable[[int, int], None] | None = None,
             scales: Sequence[float] = SCALES) -> EpisodeResult:
    """Run the policy for one episode: turn once, then search-and-move until done."""
    scene, target = episode.scene, np.asarray(episode.target, float)
    x, y, yaw = (float(v) for v in episode.start)
    if not scene.is_free([[x, y]])[0]:
        raise ValueError(f"start ({x:.2f}, {y:.2f}) is not free space in {scene.id}")
    turn = distance_field.rotation(episode, np.array([x, y, yaw]))
    if turn is not None:
        yaw = (yaw + turn) % 360.0
    centre = GRID * GRID // 2
    here, level = np.array([x, y]), 0
    path, searches = [here], []
    outcome = "reached" if np.linalg.norm(here - target[:2]) <= tolerance else "timeout"
    while outcome == "timeout" and len(searches) < max_steps:
        cells = here + grid_offsets(spacing * scales[level])
        keep = np.flatnonzero(reachable(scene, here, cells))
        dist = np.asarray(distance_field.distances(episode, cells[keep], yaw), float)
        searches.append(Search(cells[keep], dist))
        if progress:
            progress(len(searches), max_steps)
        best = keep[int(np.argmin(dist))]
        if best == centre:
            if level == len(scales) - 1:
                outcome = "stuck"
                break
            level += 1
            continue
        here, level = cells[best], 0
        path.append(here)
        if np.linalg.norm(here - target[:2]) <= tolerance:
            outcome = "reached"
    return EpisodeResult(episode, outcome, len(searches), turn, yaw, np.array(path), searches,
                         spacing)
