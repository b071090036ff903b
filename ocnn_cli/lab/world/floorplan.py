"""Floor plans: a building cut into rectangular rooms, doors between them, the walls.

Room rectangles (and areas) are interiors, wall face to wall face; a doorway's floor belongs
to no room. Every draw comes from the scene's one random stream, in a fixed order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocnn_cli.lab.world.geometry import CEILING, DOOR_HEIGHT, INTO_ROOM, WALL, Boxes, Rect, Side

MIN_SIDE = 4.6  # interior metres
MIN_AREA = 30.5  # interior square metres (30 plus a margin)
Gap = tuple[Side, float, float]  # a doorway in a room's side: the side and its span along it


@dataclass(frozen=True)
class Door:
    rooms: tuple[int, int]
    axis: str  # "x": the wall is a line x = const, the gap runs along y; "y" likewise
    at: float  # the wall's centre line
    span: tuple[float, float]  # the gap along the wall


def floor_plan(rng: np.random.Generator, scene_id: str, n: int,
               open_plan: bool) -> tuple[list[Rect], list[Door]]:
    """n room interiors and the doors that connect them all."""
    for _ in range(100):
        cells = _partition(rng, n, open_plan)
        doors = _connect(rng, cells)
        if doors is not None:
            return [_interior(c) for c in cells], doors
    raise RuntimeError(f"{scene_id}: no connected floor plan")


def _partition(rng: np.random.Generator, n: int, open_plan: bool) -> list[Rect]:
    """Guillotine cuts of a building into n cells (wall centre lines), each big enough."""
    need = MIN_SIDE + 2 * WALL
    for _ in range(500):
        areas = rng.uniform(34.0, 50.0, n)
        if open_plan:
            areas[0] = rng.uniform(65.0, 100.0)
        aspect = rng.uniform(1.0, 1.6)
        w = float(np.sqrt(areas.sum() * aspect))
        h = float(areas.sum() / w)
        cells: list[Rect] = [(0.0, 0.0, round(w, 1), round(h, 1))]
        fixed: list[Rect] = []
        if open_plan:  # cut off a squarish open-plan area first and never cut it again
            side = float(np.sqrt(areas[0])) * rng.uniform(0.9, 1.15)
            strip = _cut(rng, cells[0], side / max(w, h), need)
            if strip is None:
                continue
            corner = _cut(rng, strip[0], areas[0] / side / max(strip[0][2] - strip[0][0],
                                                              strip[0][3] - strip[0][1]), need)
            fixed, cells = ([corner[0]], [corner[1], strip[1]]) if corner else ([strip[0]],
                                                                               [strip[1]])
        while len(cells) + len(fixed) < n:
            cells.sort(key=lambda r: -(r[2] - r[0]) * (r[3] - r[1]))
            for i, cell in enumerate(cells):
                parts = _cut(rng, cell, rng.uniform(0.35, 0.65), need)
                if parts is not None:
                    cells[i: i + 1] = list(parts)
                    break
            else:
                break
        cells = fixed + cells
        if len(cells) == n and all(_interior_ok(c) for c in cells):
            return cells
    raise RuntimeError("no floor plan found")


def _cut(rng: np.random.Generator, cell: Rect, fraction: float, need: float):
    x0, y0, x1, y1 = cell
    along_x = (x1 - x0) >= (y1 - y0)
    lo, hi = (x0, x1) if along_x else (y0, y1)
    at = round(lo + (hi - lo) * fraction + rng.uniform(-0.3, 0.3), 1)
    at = min(max(at, lo + need), hi - need)
    if at - lo < need or hi - at < need:
        return None
    a, b = ((x0, y0, at, y1), (at, y0, x1, y1)) if along_x else ((x0, y0, x1, at), (x0, at, x1, y1))
    if not (_interior_ok(a) and _interior_ok(b)):
        return None
    return a, b


def _interior(cell: Rect) -> Rect:
    x0, y0, x1, y1 = cell
    return (x0 + WALL, y0 + WALL, x1 - WALL, y1 - WALL)


def _interior_ok(cell: Rect) -> bool:
    x0, y0, x1, y1 = _interior(cell)
    return min(x1 - x0, y1 - y0) >= MIN_SIDE and (x1 - x0) * (y1 - y0) >= MIN_AREA


def _connect(rng: np.random.Generator, cells: list[Rect]) -> list[Door] | None:
    """A random spanning tree of the neighbour graph plus a few extra doors."""
    edges = []
    for a in range(len(cells)):
        for b in range(a + 1, len(cells)):
            shared = _shared_wall(cells[a], cells[b])
            if shared is not None:
                edges.append((a, b, *shared))
    rng.shuffle(edges)
    parent = list(range(len(cells)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    doors = []
    for a, b, axis, at, lo, hi in edges:
        joins = root(a) != root(b)
        if not joins and rng.random() > 0.25:
            continue
        width = rng.uniform(0.9, 1.2)
        if hi - lo < width + 0.6:
            continue
        centre = rng.uniform(lo + width / 2 + 0.3, hi - width / 2 - 0.3)
        doors.append(Door((a, b), axis, at, (centre - width / 2, centre + width / 2)))
        parent[root(a)] = root(b)
    if len({root(i) for i in range(len(cells))}) > 1:
        return None
    return doors


def _shared_wall(a: Rect, b: Rect):
    """(axis, wall centre line, interior overlap lo, hi) where two cells touch, else None."""
    for axis, (i0, i1, j0, j1) in (("x", (0, 2, 1, 3)), ("y", (1, 3, 0, 2))):
        for p, q in ((a, b), (b, a)):
            if abs(p[i1] - q[i0]) < 1e-6:
                lo, hi = max(p[j0], q[j0]) + WALL, min(p[j1], q[j1]) - WALL
                if hi - lo > 0:
                    return axis, p[i1], lo, hi
    return None



def walls(boxes: Boxes, room: int, rect: Rect, wall: str, gaps: list[Gap]) -> None:
    """Four half-walls around the interior, cut at doors, with lintels over the gaps."""
    x0, y0, x1, y1 = rect
    sides = {  # side: (axis along the wall, fixed box range, extent along)
        "w": (1, (x0 - WALL, x0), (y0 - WALL, y1 + WALL)),
        "e": (1, (x1, x1 + WALL), (y0 - WALL, y1 + WALL)),
        "s": (0, (y0 - WALL, y0), (x0 - WALL, x1 + WALL)),
        "n": (0, (y1, y1 + WALL), (x0 - WALL, x1 + WALL)),
    }
    for side, (along, fixed, (a, b)) in sides.items():
        cuts = sorted((lo, hi) for s, lo, hi in gaps if s == side)
        pieces, start = [], a
        for lo, hi in cuts:
            pieces.append((start, lo, 0.0, "wall"))
            pieces.append((lo, hi, DOOR_HEIGHT, "lintel"))
            start = hi
        pieces.append((start, b, 0.0, "wall"))
        for lo, hi, z0, kind in pieces:
            if hi - lo < 1e-6:
                continue
            if along == 0:
                box_lo, box_hi = (lo, fixed[0], z0), (hi, fixed[1], CEILING)
            else:
                box_lo, box_hi = (fixed[0], lo, z0), (fixed[1], hi, CEILING)
            boxes.add(box_lo, box_hi, kind, room, "door-frame", {INTO_ROOM[side]: wall})


def door_gaps(doors: list[Door] | tuple[Door, ...], room: int, rect: Rect) -> list[Gap]:
    """The doorways in one room's sides."""
    x0, y0, x1, y1 = rect
    out = []
    for door in doors:
        if room not in door.rooms:
            continue
        lo, hi = door.span
        if door.axis == "x":
            out.append(("w" if abs(door.at - x0) < 2 * WALL + 1e-6 else "e", lo, hi))
        else:
            out.append(("s" if abs(door.at - y0) < 2 * WALL + 1e-6 else "n", lo, hi))
    return out
