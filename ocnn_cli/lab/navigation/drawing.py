"""The picture of one episode: the searched field and the path on the floor plan, and views."""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from ocnn_cli.lab.navigation.policy import TOLERANCE, EpisodeResult
from ocnn_cli.lab.world.preview import draw_floor_plan
from ocnn_cli.lab.world.protocol import PANORAMA_SIZE
from ocnn_cli.lab.world.render import render_panoramas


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
                 size: tuple[int, int] = PANORAMA_SIZE) -> Figure:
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

