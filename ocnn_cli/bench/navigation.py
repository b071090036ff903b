"""The local gradient-based heuristic policy (paper Sec. III-C) and the local-navigation metric.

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
- The feature distance is the method's own: min over rolls for roll methods, roll 0 otherwise.

The policy sees a method only through `DistanceField`, so a test double with the true metric
distance can check the policy alone; `EmbedderField` is the real thing over an `Embedder`.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from models.ocnn import feature_distance, roll_distances, rotation_from_roll_distances
from ocnn_cli.descriptors import Embedder
from ocnn_cli.world.datasets import Progress, mapping_samples
from ocnn_cli.world.preview import draw_floor_plan
from ocnn_cli.world.render import Appearance, render_panoramas
from ocnn_cli.world.scenes import TEST_SCENES, Scene, load_scene

GRID = 9  # cells a side of the local search (paper: 9 x 9)
SPACING = 0.1  # metres between grid cells
SCALES = (1.0, 0.5, 2.0, 4.0)  # spacings (x SPACING) tried while the robot stays put
MAX_STEPS = 100
TOLERANCE = 0.3  # metres: success radius (paper)
START_RANGE = (1.0, 3.0)  # metres from the target to a random start
RENDER_SIZE = (128, 256)  # the map's and the training set's panorama size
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


class EmbedderField:
    """Renders the views (one batch a search) and compares descriptors with the exemplar's."""

    def __init__(self, embedder: Embedder, size: tuple[int, int] = RENDER_SIZE) -> None:
        self.embedder = embedder
        self.size = size
        self._goal: tuple[tuple, np.ndarray] | None = None  # the last exemplar's descriptor

    def _target(self, episode: Episode) -> np.ndarray:
        key = (episode.scene.id, *np.asarray(episode.target, float).tolist())
        if self._goal is None or self._goal[0] != key:
            image = render_panoramas(episode.scene, episode.target[None], self.size)
            self._goal = (key, self.embedder.embed(image))
        return self._goal[1]

    def _embed(self, episode: Episode, poses: np.ndarray) -> np.ndarray:
        return self.embedder.embed(render_panoramas(episode.scene, poses, self.size,
                                                    episode.look))

    def distances(self, episode: Episode, positions: np.ndarray, yaw: float) -> np.ndarray:
        poses = np.c_[positions, np.full(len(positions), yaw)]
        z = self._embed(episode, poses)
        return feature_distance(z, self._target(episode), roll=self.embedder.roll)[:, 0]

    def rotation(self, episode: Episode, pose: np.ndarray) -> float | None:
        if not self.embedder.roll:
            return None
        z = self._embed(episode, np.asarray(pose, float)[None])
        return float(rotation_from_roll_distances(roll_distances(z, self._target(episode)))[0, 0])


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
             progress: Progress | None = None,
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


def sample_episodes(scene: Scene, count: int, seed: int = 0,
                    appearance_change: bool = True) -> list[Episode]:
    """Random mapping exemplars as targets; starts free in the target's room, 1-3 m away."""
    rng = np.random.default_rng([seed, zlib.crc32(scene.id.encode()),
                                 zlib.crc32(b"navigation")])
    exemplars = mapping_samples(scene)
    episodes = []
    for _ in range(count):
        target = exemplars[int(rng.integers(len(exemplars)))]
        goal = np.array([target.x, target.y, target.yaw_deg])
        start = _start_near(scene, rng, goal[:2], target.room)
        look = Appearance.random(rng) if appearance_change else None
        episodes.append(Episode(scene, goal, np.r_[start, rng.uniform(0.0, 360.0)], look))
    return episodes


def _start_near(scene: Scene, rng: np.random.Generator, centre: np.ndarray,
                room: int) -> np.ndarray:
    low, high = START_RANGE
    for _ in range(100):
        pts = scene.sample_free(rng, 64, room=room)
        gaps = np.linalg.norm(pts - centre, axis=1)
        pts = pts[(gaps >= low) & (gaps <= high)]
        if len(pts):
            return pts[0]
    raise RuntimeError(f"{scene.id}: no free start {low}-{high} m from {centre} in room {room}")


@dataclass
class NavigationResult:
    """The local-navigation metric over all episodes (paper Table: success rate, steps)."""

    name: str
    episodes: list[EpisodeResult] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return float(np.mean([e.success for e in self.episodes])) if self.episodes else math.nan

    def _successful_mean(self, values: list[float]) -> float:
        won = [v for v, e in zip(values, self.episodes) if e.success]
        return float(np.mean(won)) if won else math.nan

    @property
    def mean_steps(self) -> float:
        """Mean steps of the successful episodes, as the paper reports."""
        return self._successful_mean([e.steps for e in self.episodes])

    @property
    def mean_path_length(self) -> float:
        """Mean metres travelled in the successful episodes."""
        return self._successful_mean([e.path_length for e in self.episodes])

    def to_dict(self) -> dict:
        outcomes = [e.outcome for e in self.episodes]
        return {"name": self.name, "episodes": len(self.episodes),
                "success_rate": self.success_rate, "mean_steps": self.mean_steps,
                "mean_path_length_m": self.mean_path_length,
                "outcomes": {o: outcomes.count(o) for o in ("reached", "stuck", "timeout")},
                "per_episode": [e.to_dict() for e in self.episodes]}


def run_navigation(method: Embedder | DistanceField, scenes: Sequence[str] = TEST_SCENES,
                   episodes: int = 10, seed: int = 0, spacing: float = SPACING,
                   max_steps: int = MAX_STEPS, appearance_change: bool = True,
                   progress: Progress | None = None,
                   scales: Sequence[float] = SCALES) -> NavigationResult:
    """`episodes` seeded episodes per scene; an Embedder runs through `EmbedderField`."""
    if isinstance(method, Embedder):
        name, distance_field = method.name, EmbedderField(method)
    else:
        name, distance_field = type(method).__name__, method
    tasks = [ep for s in scenes for ep in sample_episodes(load_scene(s), episodes, seed,
                                                           appearance_change)]
    result = NavigationResult(name)
    for ep in tasks:
        result.episodes.append(navigate(distance_field, ep, spacing, max_steps,
                                        scales=scales))
        if progress:
            progress(len(result.episodes), len(tasks))
    return result


# ---------------------------------------------------------------- the picture


def _field_image(result: EpisodeResult) -> tuple[np.ndarray, list[float]]:
    """Every searched cell's distance on one lattice (NaN where unsearched), and its extent."""
    cells = np.concatenate([s.cells for s in result.searches])
    values = np.concatenate([s.distances for s in result.searches])
    origin, step = result.path[0], result.spacing
    ij = np.round((cells - origin) / step).astype(int)
    lo = ij.min(axis=0)
    image = np.full(tuple((ij.max(axis=0) - lo + 1)[::-1]), np.nan)
    image[ij[:, 1] - lo[1], ij[:, 0] - lo[0]] = values  # the yaw is fixed: revisits agree
    x0, y0 = origin + (lo - 0.5) * step
    return image, [x0, x0 + image.shape[1] * step, y0, y0 + image.shape[0] * step]


def _arrow(ax, x: float, y: float, yaw: float, colour: str, style: str = "-") -> None:
    h = math.radians(yaw)
    ax.annotate("", (x + 0.6 * math.sin(h), y + 0.6 * math.cos(h)), (x, y), zorder=11,
                arrowprops={"arrowstyle": "->", "color": colour, "lw": 1.5, "linestyle": style})


def draw_episode(result: EpisodeResult, title: str = "",
                 size: tuple[int, int] = RENDER_SIZE) -> Figure:
    """The target's room from above with the searched feature-distance field and the path,
    beside the target exemplar and the robot's first and last views."""
    ep = result.episode
    scene, target, start = ep.scene, ep.target, ep.start
    fig = Figure(figsize=(14, 7), dpi=110)  # no pyplot: no global backend state
    grid = fig.add_gridspec(3, 2, width_ratios=[1.3, 1.0])
    ax = fig.add_subplot(grid[:, 0])
    draw_floor_plan(ax, scene, queries=0)
    for text in ax.texts:
        text.set_clip_on(True)  # other rooms' labels lie outside the zoomed view
    if result.searches:
        image, extent = _field_image(result)
        shown = ax.imshow(image, origin="lower", extent=extent, cmap="viridis", alpha=0.9,
                          zorder=7, interpolation="nearest")
        fig.colorbar(shown, ax=ax, shrink=0.7, label="feature distance to the target")
    ax.plot(result.path[:, 0], result.path[:, 1], ".-", color="black", lw=1.5, ms=4, zorder=9,
            label=f"robot path ({result.steps} steps, {result.path_length:.2f} m)")
    ax.add_patch(Circle(target[:2], TOLERANCE, fill=False, color="red", lw=1.2, zorder=10))
    ax.plot(*target[:2], "*", color="red", ms=14, zorder=10, label="target exemplar")
    ax.plot(*start[:2], "o", color="orange", ms=8, zorder=10, label="start")
    _arrow(ax, *target, "red")
    _arrow(ax, *start, "orange", "--")
    _arrow(ax, *result.path[-1], result.yaw, "black")
    x0, y0, x1, y1 = scene.rooms[int(scene.room_at(target[None, :2])[0])].rect
    ax.set_xlim(x0 - 0.5, x1 + 0.5)
    ax.set_ylim(y0 - 0.5, y1 + 0.5)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3, fontsize=8,
              frameon=False)
    turn = "no turn" if result.turn_deg is None else f"turned {result.turn_deg:.0f}°"
    ax.set_title(title or f"{scene.id}: {result.outcome} after {result.steps} steps, {turn}, "
                 f"{result.final_distance:.2f} m from the target")
    views = [("target exemplar (canonical look)", target, None),
             ("robot at the start", start, ep.look),
             ("robot at the end", np.r_[result.path[-1], result.yaw], ep.look)]
    images = render_panoramas(scene, np.array([v[1] for v in views]), size,
                              [v[2] for v in views])
    for i, ((label, pose, _), img) in enumerate(zip(views, images)):
        pax = fig.add_subplot(grid[i, 1])
        pax.imshow(img)
        pax.set_title(f"{label}: x={pose[0]:.2f} y={pose[1]:.2f} yaw={pose[2]:.0f}°",
                      fontsize=9)
        pax.axis("off")
    fig.tight_layout()
    return fig

