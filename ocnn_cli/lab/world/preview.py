"""A picture of one scene: the floor plan from above with the mapping path and the query
points, beside a few panoramas rendered at marked positions."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from ocnn_cli.lab.world.datasets import localization_samples, mapping_samples
from ocnn_cli.lab.world.geometry import BOX_KINDS
from ocnn_cli.lab.world.protocol import PANORAMA_SIZE
from ocnn_cli.lab.world.render import render_panoramas
from ocnn_cli.lab.world.scenes import Scene

_STYLE = {  # box kind -> face colour, drawing order
    "wall": ("#333333", 3),
    "lintel": ("#b0b0b0", 2),
    "furniture": ("#8d6e63", 4),
    "picture": ("#e53935", 5),
    "lamp": ("#fdd835", 6),
}


def draw_floor_plan(ax, scene: Scene, seed: int = 0, queries: int = 150) -> np.ndarray:
    """Rooms, walls, doors, furniture, lamps, mapping path and (unless 0) queries; returns the
    path."""
    colours = matplotlib.colormaps["Pastel1"]
    for room in scene.rooms:
        x0, y0, x1, y1 = room.rect
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=colours(room.index % 9),
                               zorder=1))
        ax.text(x0 + 0.25, y1 - 0.25, f"{room.index}: {room.name}\n{room.area:.0f} m²",
                va="top", fontsize=8, zorder=8)
    for box, kind in zip(scene.boxes, scene.box_kind, strict=True):
        colour, order = _STYLE[BOX_KINDS[kind]]
        ax.add_patch(Rectangle((box[0], box[1]), box[3] - box[0], box[4] - box[1], color=colour,
                               zorder=order, alpha=0.6 if kind == 2 else 1.0))
    mapping = mapping_samples(scene)
    path = np.array([(s.x, s.y) for s in mapping])
    rooms = np.array([s.room for s in mapping])
    for room in scene.rooms:  # the path is drawn room by room
        leg = path[rooms == room.index]
        ax.plot(leg[:, 0], leg[:, 1], "-", color="#1565c0", lw=1.0, zorder=6)
    ax.plot(path[:, 0], path[:, 1], ".", color="#1565c0", ms=4, zorder=6,
            label=f"mapping path ({len(path)} exemplars)")
    if queries:
        qs = localization_samples(scene, mapping, queries, seed, appearance_change=False)
        q = np.array([(s.x, s.y) for s in qs])
        ax.plot(q[:, 0], q[:, 1], "x", color="#2e7d32", ms=4, zorder=6,
                label=f"localization queries ({len(q)} shown)")
    x0, y0, x1, y1 = scene.bounds
    ax.set_xlim(x0 - 0.3, x1 + 0.3)
    ax.set_ylim(y0 - 0.3, y1 + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    return path


def save_preview(scene: Scene, out: Path, seed: int = 0, panoramas: int = 4,
                 size: tuple[int, int] = PANORAMA_SIZE) -> Path:
    """Write the preview figure (PNG) to out."""
    rng = np.random.default_rng(seed)
    rooms = rng.permutation(len(scene.rooms))[:panoramas]
    spots = np.concatenate([scene.sample_free(rng, 1, room=int(r)) for r in rooms])
    poses = np.c_[spots, rng.uniform(0, 360, len(spots))]
    images = render_panoramas(scene, poses, size)
    fig = Figure(figsize=(16, 8), dpi=110)  # no pyplot: no global backend state
    grid = fig.add_gridspec(max(len(images), 1), 2, width_ratios=[1.15, 1.0])
    ax = fig.add_subplot(grid[:, 0])
    draw_floor_plan(ax, scene, seed)
    for i, (x, y, yaw) in enumerate(poses):
        h = np.radians(yaw)
        ax.annotate("", (x + 0.8 * np.sin(h), y + 0.8 * np.cos(h)), (x, y), zorder=9,
                    arrowprops={"arrowstyle": "->", "color": "black", "lw": 1.5})
        ax.text(x, y, str(i + 1), fontsize=11, weight="bold", zorder=10, ha="right", va="top")
    handles, _ = ax.get_legend_handles_labels()
    handles += [Rectangle((0, 0), 1, 1, color=_STYLE[k][0], label=label) for k, label in (
        ("wall", "walls"), ("lintel", "doors (lintel)"), ("furniture", "furniture"),
        ("picture", "pictures"), ("lamp", "lamps"))]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=4,
              fontsize=8, frameon=False)
    ax.set_title(f"{scene.id} ({scene.kind}, {scene.split}): {len(scene.rooms)} rooms, "
                 f"{scene.total_area:.0f} m²")
    for i, (img, (x, y, yaw)) in enumerate(zip(images, poses, strict=True)):
        pax = fig.add_subplot(grid[i, 1])
        pax.imshow(img)
        room = scene.rooms[int(scene.room_at([[x, y]])[0])]
        pax.set_title(f"{i + 1}: {room.name}, x={x:.1f} y={y:.1f} yaw={yaw:.0f}°", fontsize=9)
        pax.axis("off")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    return out
