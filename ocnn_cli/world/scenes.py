"""Procedural scenes: houses and offices made of rectangular rooms, doors, furniture, pictures.

All geometry is a list of axis-aligned boxes (walls with door gaps, lintels, furniture,
pictures, lamps) plus each room's floor and ceiling planes, each face with a material and a
texture mapping, so the renderer can intersect everything with one slab test. A scene is
built from a seed derived from its id with zlib.crc32, so it is the same in every process.

Walls: every room owns a 6 cm half-wall just outside each side of its interior rectangle, so
two neighbouring rooms together make a 12 cm wall whose faces carry each room's own material.
Room rectangles (and areas) are interiors, wall face to wall face; a doorway's floor belongs
to no room.
"""

from __future__ import annotations

import functools
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ocnn_cli.world import textures

CEILING = 3.0
WALL = 0.06  # half a wall: each side of a wall belongs to one room
DOOR_HEIGHT = 2.1
MIN_SIDE = 4.6  # interior metres
MIN_AREA = 30.5  # interior square metres (30 plus a margin)

HOMES = tuple(f"home-{i:02d}" for i in range(1, 13))
OFFICES = tuple(f"office-{i:02d}" for i in range(1, 4))
SCENE_IDS: tuple[str, ...] = HOMES + OFFICES
TRAIN_SCENES: tuple[str, ...] = HOMES[:10] + OFFICES[:2]
TEST_SCENES: tuple[str, ...] = HOMES[10:] + OFFICES[2:]
ROOM_COUNTS = {"home": (4, 7), "office": (4, 8)}

# faces of a box: 0 -x, 1 +x, 2 -y, 3 +y, 4 bottom (-z), 5 top (+z)
BOX_KINDS = ("wall", "lintel", "furniture", "picture", "lamp")
Rect = tuple[float, float, float, float]  # x0, y0, x1, y1


@dataclass(frozen=True)
class Light:
    position: tuple[float, float, float]
    colour: tuple[float, float, float]  # RGB intensity (about 1 = a normal room light)


@dataclass(frozen=True)
class Room:
    index: int
    name: str
    kind: str
    rect: Rect  # the interior, wall face to wall face
    wall: str  # material names
    floor: str
    lights: tuple[Light, ...]

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) * (y1 - y0)

    @property
    def centre(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.rect
        return (x0 + x1) / 2, (y0 + y1) / 2


@dataclass(frozen=True)
class Door:
    rooms: tuple[int, int]
    axis: str  # "x": the wall is a line x = const, the gap runs along y; "y" likewise
    at: float  # the wall's centre line
    span: tuple[float, float]  # the gap along the wall


@dataclass(frozen=True, eq=False)
class Scene:
    """One scene; boxes are (B, 6) float32 rows x0, y0, z0, x1, y1, z1.

    face_tex (B, 6) holds material ids (textures.texture_id) per face, face_uv (B, 6, 4) the
    texture mapping per face: U = (u - u0) * su, V = (v - v0) * sv, with (u, v) = (y, z)
    on x faces, (x, z) on y faces, (x, y) on z faces; U runs left to right as a viewer in
    front of the face sees it. box_kind indexes BOX_KINDS, box_room is the owning room.
    """

    id: str
    kind: str
    split: str
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]
    boxes: np.ndarray
    face_tex: np.ndarray
    face_uv: np.ndarray
    box_kind: np.ndarray
    box_room: np.ndarray

    @property
    def total_area(self) -> float:
        return float(sum(r.area for r in self.rooms))

    @property
    def bounds(self) -> Rect:
        rects = np.array([r.rect for r in self.rooms])
        return (float(rects[:, 0].min() - 2 * WALL), float(rects[:, 1].min() - 2 * WALL),
                float(rects[:, 2].max() + 2 * WALL), float(rects[:, 3].max() + 2 * WALL))

    @functools.cached_property
    def _obstacles(self) -> np.ndarray:
        """Footprints (x0, y0, x1, y1) of everything a robot can bump into inside rooms."""
        keep = np.isin(self.box_kind, [BOX_KINDS.index("furniture"), BOX_KINDS.index("picture")])
        return self.boxes[keep][:, [0, 1, 3, 4]].astype(np.float64)

    def room_at(self, xy: np.ndarray) -> np.ndarray:
        """Index of the room whose interior contains each point, -1 outside every room."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        out = np.full(len(xy), -1, np.int64)
        for room in self.rooms:
            x0, y0, x1, y1 = room.rect
            inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
            out[inside & (out < 0)] = room.index
        return out

    def is_free(self, xy: np.ndarray, margin: float = 0.3) -> np.ndarray:
        """True where a point is inside a room, at least `margin` from walls and furniture."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        free = np.zeros(len(xy), bool)
        for room in self.rooms:
            x0, y0, x1, y1 = room.rect
            free |= ((xy[:, 0] >= x0 + margin) & (xy[:, 0] <= x1 - margin)
                     & (xy[:, 1] >= y0 + margin) & (xy[:, 1] <= y1 - margin))
        obs = self._obstacles
        if len(obs) and free.any():
            p = xy[free]
            dx = np.maximum(np.maximum(obs[None, :, 0] - p[:, None, 0], 0.0),
                            p[:, None, 0] - obs[None, :, 2])
            dy = np.maximum(np.maximum(obs[None, :, 1] - p[:, None, 1], 0.0),
                            p[:, None, 1] - obs[None, :, 3])
            clear = (np.hypot(dx, dy) >= margin).all(axis=1) if margin > 0 else \
                ((dx > 0) | (dy > 0)).all(axis=1)
            free[np.flatnonzero(free)] = clear
        return free

    def sample_free(self, rng: np.random.Generator, n: int, room: int | None = None,
                    margin: float = 0.3) -> np.ndarray:
        """n uniform free points, (n, 2), in one room or (area-weighted) anywhere."""
        rooms = self.rooms if room is None else (self.rooms[room],)
        areas = np.array([r.area for r in rooms])
        rects = np.array([r.rect for r in rooms])
        got: list[np.ndarray] = []
        count, tries = 0, 0
        while count < n:
            tries += 1
            if tries > 1000:
                raise RuntimeError(f"{self.id}: cannot find free space in room {room}")
            m = max(64, 2 * (n - count))
            pick = rects[rng.choice(len(rooms), m, p=areas / areas.sum())]
            pts = pick[:, :2] + rng.random((m, 2)) * (pick[:, 2:] - pick[:, :2])
            pts = pts[self.is_free(pts, margin)]
            got.append(pts[: n - count])
            count += len(got[-1])
        return np.concatenate(got)[:n]


# ---------------------------------------------------------------- the scene builder


class _Geometry:
    """Accumulates boxes with per-face materials and texture mappings."""

    def __init__(self) -> None:
        self.boxes: list[list[float]] = []
        self.tex: list[list[int]] = []
        self.uv: list[np.ndarray] = []
        self.kind: list[int] = []
        self.room: list[int] = []

    def add(self, lo: tuple[float, float, float], hi: tuple[float, float, float], kind: str,
            room: int, material: str, faces: dict[int, str] | None = None) -> None:
        """A box with `material` on every face except those named in `faces`."""
        names = [(faces or {}).get(f, material) for f in range(6)]
        uv = np.zeros((6, 4), np.float32)
        for f, name in enumerate(names):
            uv[f] = _face_mapping(f, name, lo, hi)
        self.boxes.append([*lo, *hi])
        self.tex.append([textures.texture_id(n) for n in names])
        self.uv.append(uv)
        self.kind.append(BOX_KINDS.index(kind))
        self.room.append(room)


# u axis per face (0 x, 1 y) and its sign so U runs left to right seen from in front
_FACE_U = {0: (1, -1.0), 1: (1, 1.0), 2: (0, 1.0), 3: (0, -1.0), 4: (0, 1.0), 5: (0, 1.0)}


def _face_mapping(face: int, name: str, lo, hi) -> np.ndarray:
    axis_u, sign = _FACE_U[face]
    axis_v = 1 if face >= 4 else 2
    size = textures.MATERIALS[textures.texture_id(name)].size_m
    if size is not None:  # tiling, anchored to the world so neighbouring boxes line up
        return np.array([0.0, sign / size[0], 0.0, 1.0 / size[1]], np.float32)
    extent_u, extent_v = hi[axis_u] - lo[axis_u], hi[axis_v] - lo[axis_v]
    u0 = lo[axis_u] if sign > 0 else hi[axis_u]
    return np.array([u0, sign / extent_u, lo[axis_v], 1.0 / extent_v], np.float32)


# ---------------------------------------------------------------- floor plans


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


def _doors(rng: np.random.Generator, cells: list[Rect]) -> list[Door] | None:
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


# ---------------------------------------------------------------- furniture

Part = tuple[float, float, float, float, float, float, str]  # local box and its material role


@dataclass(frozen=True)
class _Item:
    """A piece of furniture: local x along its back wall (0..w), local y into the room (0..d).

    parts(w, d, rng) gives boxes in local coordinates with a role per box: body, soft, top,
    or front (front material on the face looking into the room, body elsewhere).
    """

    name: str
    width: tuple[float, float]
    depth: tuple[float, float]
    place: str  # wall or centre
    parts: Callable[[float, float, np.random.Generator], list[Part]]
    front: tuple[str, ...] = ()


def _block(h: float, role: str = "front") -> Callable:
    return lambda w, d, rng: [(0, 0, 0, w, d, h, role)]


def _sofa(w, d, rng):
    return [(0, 0, 0, w, d, 0.42, "soft"), (0, 0, 0.42, w, 0.22, 0.85, "soft"),
            (0, 0.22, 0.42, 0.16, d, 0.62, "soft"), (w - 0.16, 0.22, 0.42, w, d, 0.62, "soft")]


def _bed(w, d, rng):
    return [(0, 0, 0, w, 0.08, 1.05, "body"), (0, 0.08, 0, w, d, 0.3, "body"),
            (0.03, 0.08, 0.3, w - 0.03, d - 0.03, 0.52, "soft")]


def _table(h: float, top_role: str = "top") -> Callable:
    def parts(w, d, rng):
        return [(0, 0, h - 0.04, w, d, h, top_role), (0.1, 0.1, 0, 0.16, d - 0.1, h - 0.04, "body"),
                (w - 0.16, 0.1, 0, w - 0.1, d - 0.1, h - 0.04, "body")]
    return parts


def _desk(w, d, rng):
    return [(0, 0, 0.71, w, d, 0.75, "top"), (0, 0, 0, 0.45, d, 0.71, "front"),
            (w - 0.05, 0.05, 0, w - 0.02, d - 0.05, 0.71, "body")]


def _desk_pair(w, d, rng):
    """Two desks face to face with a fabric screen between them."""
    mid = d / 2
    return [(0, 0, 0.71, w, d, 0.75, "top"),
            (0.02, mid - 0.015, 0.75, w - 0.02, mid + 0.015, 1.25, "soft"),
            (0.05, 0.1, 0, 0.09, d - 0.1, 0.71, "body"),
            (w - 0.09, 0.1, 0, w - 0.05, d - 0.1, 0.71, "body")]


def _meeting_table(w, d, rng):
    return [(0, 0, 0.71, w, d, 0.75, "top"),
            (w * 0.3, d * 0.35, 0, w * 0.7, d * 0.65, 0.71, "body")]


def _tv_unit(w, d, rng):
    tv = min(1.3, w * 0.75)
    return [(0, 0, 0, w, d, 0.5, "front"), ((w - tv) / 2, 0.1, 0.5, (w + tv) / 2, 0.16,
                                            0.5 + tv * 0.56, "screen")]


def _counter(w, d, rng):
    return [(0, 0, 0, w, d, 0.9, "front"), (0, 0, 1.5, w, 0.35, 2.2, "front")]


def _toilet(w, d, rng):
    return [(0, 0, 0, w, 0.2, 0.8, "body"), (0.03, 0.2, 0, w - 0.03, d, 0.42, "body")]


def _plant(w, d, rng):
    return [(0.08, 0.08, 0, w - 0.08, d - 0.08, 0.4, "pot"),
            (0, 0, 0.4, w, d, rng.uniform(1.0, 1.5), "leaves")]


def _chair_set(w, d, rng):
    return [(0, 0, 0, w, d, 0.45, "soft"), (0, 0, 0.45, w, 0.08, 0.9, "body")]


_BOOKS = ("books-oak", "books-white", "books-walnut")
_CABINETS = ("cabinet-oak", "cabinet-white", "drawers-walnut", "drawers-white")
_ITEMS = {i.name: i for i in [
    _Item("sofa", (1.8, 2.4), (0.85, 0.95), "wall", _sofa),
    _Item("armchair", (0.8, 0.95), (0.8, 0.9), "wall", _sofa),
    _Item("coffee-table", (0.9, 1.3), (0.55, 0.7), "centre", _table(0.45)),
    _Item("tv-unit", (1.4, 1.9), (0.42, 0.48), "wall", _tv_unit, _CABINETS),
    _Item("bookshelf", (0.8, 1.4), (0.32, 0.38), "wall", _block(1.95), _BOOKS),
    _Item("low-shelf", (1.0, 1.6), (0.32, 0.38), "wall", _block(1.0), _BOOKS),
    _Item("bed", (1.5, 1.9), (2.0, 2.1), "wall", _bed),
    _Item("nightstand", (0.45, 0.55), (0.4, 0.45), "wall", _block(0.55), _CABINETS),
    _Item("wardrobe", (1.2, 2.0), (0.58, 0.62), "wall", _block(2.0),
          ("wardrobe-oak", "wardrobe-white")),
    _Item("dresser", (1.0, 1.4), (0.48, 0.52), "wall", _block(0.85), _CABINETS),
    _Item("desk", (1.2, 1.6), (0.65, 0.75), "wall", _desk, _CABINETS),
    _Item("dining-table", (1.6, 2.0), (0.9, 1.0), "centre", _table(0.75)),
    _Item("chair", (0.45, 0.5), (0.45, 0.5), "wall", _chair_set),
    _Item("sideboard", (1.4, 1.9), (0.45, 0.5), "wall", _block(0.85), _CABINETS),
    _Item("counter", (2.2, 3.6), (0.6, 0.62), "wall", _counter, ("kitchen-green", "cabinet-white",
                                                                  "cabinet-oak")),
    _Item("fridge", (0.65, 0.75), (0.65, 0.7), "wall", _block(1.85, "metal")),
    _Item("bathtub", (1.6, 1.8), (0.72, 0.8), "wall", _block(0.55, "ceramic")),
    _Item("vanity", (0.8, 1.2), (0.48, 0.52), "wall", _block(0.85), ("drawers-white",
                                                                      "cabinet-white")),
    _Item("toilet", (0.4, 0.45), (0.68, 0.72), "wall", _toilet),
    _Item("tall-cabinet", (0.5, 0.7), (0.4, 0.45), "wall", _block(1.9), ("cabinet-white",
                                                                          "cabinet-oak")),
    _Item("plant", (0.45, 0.6), (0.45, 0.6), "wall", _plant),
    _Item("big-plant", (0.6, 0.8), (0.6, 0.8), "centre", _plant),
    _Item("filing-cabinet", (0.45, 0.9), (0.58, 0.62), "wall", _block(1.2), ("drawers-white",)),
    _Item("desk-pair", (2.8, 3.4), (1.5, 1.7), "centre", _desk_pair),
    _Item("meeting-table", (2.4, 3.4), (1.1, 1.3), "centre", _meeting_table),
    _Item("reception", (2.0, 2.6), (0.7, 0.8), "wall", _block(1.05), _CABINETS),
    _Item("whiteboard", (1.4, 2.0), (0.03, 0.03), "wall",
          lambda w, d, rng: [(0, 0, 0.9, w, d, 2.0, "front")], ("whiteboard",)),
    _Item("pinboard", (1.0, 1.6), (0.03, 0.03), "wall",
          lambda w, d, rng: [(0, 0, 1.0, w, d, 1.0 + w / 2, "front")], ("pinboard",)),
]}

_ROOM_ITEMS = {  # kind -> (always, sometimes); a few "sometimes" items are drawn at random
    "living": (["sofa", "coffee-table", "tv-unit"],
               ["armchair", "bookshelf", "bookshelf", "plant", "low-shelf", "sideboard",
                "big-plant"]),
    "kitchen": (["counter", "fridge"],
                ["dining-table", "tall-cabinet", "plant", "chair", "chair", "pinboard"]),
    "bedroom": (["bed", "wardrobe"],
                ["nightstand", "nightstand", "dresser", "desk", "plant", "low-shelf",
                 "armchair"]),
    "bath": (["bathtub", "vanity", "toilet"], ["tall-cabinet", "plant", "low-shelf"]),
    "dining": (["dining-table", "sideboard"],
               ["bookshelf", "plant", "chair", "chair", "chair", "big-plant"]),
    "study": (["desk", "bookshelf"],
              ["bookshelf", "armchair", "filing-cabinet", "plant", "low-shelf", "pinboard"]),
    "office": (["desk", "filing-cabinet", "pinboard"],
               ["desk", "bookshelf", "plant", "whiteboard", "low-shelf"]),
    "open-plan": (["desk-pair", "desk-pair", "pinboard"],
                  ["desk-pair", "filing-cabinet", "filing-cabinet", "pinboard", "bookshelf",
                   "plant", "big-plant", "whiteboard"]),
    "meeting": (["meeting-table", "whiteboard"],
                ["sideboard", "plant", "tv-unit", "pinboard", "chair"]),
    "break-room": (["counter", "fridge", "dining-table", "pinboard"],
                   ["plant", "chair", "chair", "tall-cabinet"]),
    "lobby": (["reception", "sofa"],
              ["armchair", "coffee-table", "plant", "big-plant", "low-shelf", "pinboard"]),
}

_HOME_KINDS = ["kitchen", "bedroom", "bath", "bedroom", "dining", "study"]
_OFFICE_KINDS = ["meeting", "office", "break-room", "office", "lobby", "meeting", "office"]
_FLOORS = {
    "home": ["floor-oak", "floor-walnut", "floor-ash", "carpet-beige", "carpet-grey",
             "floor-marble"],
    "wet": ["floor-tile-beige", "floor-checker", "floor-slate", "floor-marble", "floor-concrete"],
    "office": ["carpet-tiles-grey", "carpet-tiles-blue", "floor-terrazzo", "floor-concrete",
               "floor-ash"],
}
_LIGHT_COLOURS = [(1.0, 0.82, 0.62), (1.0, 0.9, 0.76), (1.0, 0.96, 0.9), (0.92, 0.96, 1.0),
                  (0.85, 0.92, 1.0)]


@dataclass
class _RoomStyle:
    """A room's materials; look-alike rooms share one (fronts fill in as items are placed)."""

    wall: str
    floor: str
    body: str
    soft: str
    top: str
    fronts: dict[str, str] = field(default_factory=dict)
    pictures: list[str] = field(default_factory=list)


def _dry_walls(scene_kind: str) -> list[str]:
    walls = [n for n in textures.material_names("wall") if not n.startswith("tile")]
    if scene_kind == "office":
        # textured finishes only: big office rooms need detail for keypoint methods
        walls = ["concrete-wall", "brick-white", "brick-red", "panel-oak", "dots-grey",
                 "stripes-blue"]
    return walls


@dataclass(frozen=True)
class _Palette:
    """The materials one building draws its rooms from, so that rooms share looks."""

    walls: tuple[str, ...]
    wet_walls: tuple[str, ...]
    floors: tuple[str, ...]
    wet_floors: tuple[str, ...]
    woods: tuple[str, ...]
    fabrics: tuple[str, ...]
    tops: tuple[str, ...]
    light: tuple[float, float, float]


def _palette(rng: np.random.Generator, scene_kind: str) -> _Palette:
    def pick(pool: list[str], k: int) -> tuple[str, ...]:
        return tuple(pool[i] for i in rng.choice(len(pool), k, replace=False))

    home = scene_kind == "home"
    fabrics = [n for n in textures.material_names("furniture") if n.startswith("fabric")]
    return _Palette(
        walls=pick(_dry_walls(scene_kind), 4 if home else 2),
        wet_walls=pick(["tile-wall-white", "tile-wall-mint", "paint-white", "concrete-wall"], 2),
        floors=pick(_FLOORS[scene_kind], 2),
        wet_floors=pick(_FLOORS["wet"], 2),
        woods=pick(["wood-oak", "wood-walnut", "wood-white", "wood-black"], 2),
        fabrics=pick(fabrics, 2),
        tops=pick(["stone-dark", "stone-light", "wood-oak", "wood-white"], 2),
        light=_LIGHT_COLOURS[rng.integers(len(_LIGHT_COLOURS))],
    )


def _style(rng: np.random.Generator, kind: str, palette: _Palette) -> _RoomStyle:
    def one(pool: tuple[str, ...]) -> str:
        return pool[rng.integers(len(pool))]

    wet = kind in ("bath", "kitchen", "break-room")
    pictures = textures.material_names("picture")
    return _RoomStyle(
        wall=one(palette.wet_walls if wet and rng.random() < 0.6 else palette.walls),
        floor=one(palette.wet_floors if wet else palette.floors),
        body=one(palette.woods), soft=one(palette.fabrics), top=one(palette.tops),
        pictures=[pictures[i] for i in rng.integers(len(pictures), size=4)],
    )


class _Layout:
    """Places furniture and pictures in one room without overlaps or blocked doors."""

    def __init__(self, rect: Rect, doors: list[tuple[str, float, float]]) -> None:
        self.rect = rect
        self.taken: list[Rect] = []  # footprints of what is placed
        self.used_area = 0.0
        x0, y0, x1, y1 = rect
        self.keep_clear: list[Rect] = []  # 1 m in front of every door
        for side, lo, hi in doors:
            lo, hi = lo - 0.25, hi + 0.25
            self.keep_clear.append({"w": (x0, lo, x0 + 1.0, hi), "e": (x1 - 1.0, lo, x1, hi),
                                    "s": (lo, y0, hi, y0 + 1.0), "n": (lo, y1 - 1.0, hi, y1)}[side])

    @staticmethod
    def _overlap(a: Rect, b: Rect) -> bool:
        return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]

    def fits(self, fp: Rect, clearance: float) -> bool:
        grown = (fp[0] - clearance, fp[1] - clearance, fp[2] + clearance, fp[3] + clearance)
        x0, y0, x1, y1 = self.rect
        if fp[0] < x0 - 1e-6 or fp[1] < y0 - 1e-6 or fp[2] > x1 + 1e-6 or fp[3] > y1 + 1e-6:
            return False
        if any(self._overlap(fp, k) for k in self.keep_clear):
            return False
        return not any(self._overlap(grown, t) for t in self.taken)


def _place_wall(rng, rect: Rect, w: float, d: float) -> tuple[str, float, Rect]:
    """A random wall side, a position along it, and the footprint of a w x d item there."""
    x0, y0, x1, y1 = rect
    side = "wsen"[rng.integers(4)]
    if side in "sn":
        p = rng.uniform(x0, x1 - w)
        fp = (p, y0, p + w, y0 + d) if side == "s" else (p, y1 - d, p + w, y1)
    else:
        p = rng.uniform(y0, y1 - w)
        fp = (x0, p, x0 + d, p + w) if side == "w" else (x1 - d, p, x1, p + w)
    return side, p, fp


def _to_world(part: Part, side: str, fp: Rect):
    """Local part -> world box; returns lo, hi and the face that looks into the room."""
    lx0, ly0, z0, lx1, ly1, z1, _ = part
    x0, y0, x1, y1 = fp
    if side == "s":
        return (x0 + lx0, y0 + ly0, z0), (x0 + lx1, y0 + ly1, z1), 3
    if side == "n":
        return (x1 - lx1, y1 - ly1, z0), (x1 - lx0, y1 - ly0, z1), 2
    if side == "w":
        return (x0 + ly0, y1 - lx1, z0), (x0 + ly1, y1 - lx0, z1), 1
    return (x1 - ly1, y0 + lx0, z0), (x1 - ly0, y0 + lx1, z1), 0


def _furnish(rng, geo: _Geometry, room: int, rect: Rect, kind: str, style: _RoomStyle,
             layout: _Layout) -> None:
    always, sometimes = _ROOM_ITEMS[kind]
    extra = [sometimes[i] for i in rng.permutation(len(sometimes))[: rng.integers(3, 7)]]
    area = (rect[2] - rect[0]) * (rect[3] - rect[1])
    for name in always + extra:
        item = _ITEMS[name]
        w, d = rng.uniform(*item.width), rng.uniform(*item.depth)
        if layout.used_area + w * d > 0.3 * area:
            continue
        for _ in range(40):
            if item.place == "wall":
                side, _, fp = _place_wall(rng, rect, w, d)
                ok = layout.fits(fp, 0.05)
            else:
                side = "sn"[rng.integers(2)] if rng.random() < 0.5 else "we"[rng.integers(2)]
                ww, dd = (w, d) if side in "sn" else (d, w)
                if min(rect[2] - rect[0] - ww, rect[3] - rect[1] - dd) < 2.0:
                    continue
                cx = rng.uniform(rect[0] + 1.0 + ww / 2, rect[2] - 1.0 - ww / 2)
                cy = rng.uniform(rect[1] + 1.0 + dd / 2, rect[3] - 1.0 - dd / 2)
                fp = (cx - ww / 2, cy - dd / 2, cx + ww / 2, cy + dd / 2)
                ok = layout.fits(fp, 0.9)
            if ok:
                break
        else:
            continue
        layout.taken.append(fp)
        layout.used_area += w * d
        front = style.fronts.setdefault(name, item.front[rng.integers(len(item.front))]
                                        if item.front else style.body)
        roles = {"body": style.body, "soft": style.soft, "top": style.top, "metal": "metal-grey",
                 "ceramic": "stone-light", "pot": "stone-dark", "leaves": "fabric-green"}
        for part in item.parts(w, d, rng):
            lo, hi, facing = _to_world(part, side, fp)
            role = part[6]
            if role == "front":
                faces = {facing: front}
                if name == "counter" and hi[2] < 1.0:
                    faces[5] = style.top
                geo.add(lo, hi, "furniture", room, style.body, faces)
            elif role == "screen":
                geo.add(lo, hi, "furniture", room, "wood-black", {facing: "screen"})
            else:
                geo.add(lo, hi, "furniture", room, roles[role])


def _hang_pictures(rng, geo: _Geometry, room: int, rect: Rect, style: _RoomStyle,
                   doors: list[tuple[str, float, float]], layout: _Layout) -> None:
    x0, y0, x1, y1 = rect
    hung: list[tuple[str, float, float]] = []
    for name in style.pictures[: rng.integers(2, 5)]:
        aspect = textures.picture_aspect(name)
        for _ in range(40):
            width = rng.uniform(0.6, 1.3)
            height = width / aspect
            if height > 1.1:
                height, width = 1.1, 1.1 * aspect
            side, p, _ = _place_wall(rng, rect, width, 0.025)
            zc = rng.uniform(1.5, 1.75)
            z0, z1 = zc - height / 2, zc + height / 2
            lo_, hi_ = p - 0.3, p + width + 0.3
            if any(s == side and lo_ < b + 0.3 and a - 0.3 < hi_ for s, a, b in doors + hung):
                continue
            fp = {"s": (p, y0, p + width, y0 + 0.025), "n": (p, y1 - 0.025, p + width, y1),
                  "w": (x0, p, x0 + 0.025, p + width), "e": (x1 - 0.025, p, x1, p + width)}[side]
            grown = (fp[0] - 0.05, fp[1] - 0.05, fp[2] + 0.05, fp[3] + 0.05)
            if any(_Layout._overlap(grown, t) for t in layout.taken):
                continue  # keep pictures off furniture (simplest: no overlap at all)
            hung.append((side, p, p + width))
            facing = {"s": 3, "n": 2, "w": 1, "e": 0}[side]
            geo.add((fp[0], fp[1], z0), (fp[2], fp[3], z1), "picture", room, "wood-black",
                    {facing: name})
            break


def _walls(geo: _Geometry, room: int, rect: Rect, wall: str,
           gaps: list[tuple[str, float, float]]) -> None:
    """Four half-walls around the interior, cut at doors, with lintels over the gaps."""
    x0, y0, x1, y1 = rect
    sides = {  # side: (axis along the wall, fixed box range, facing face, extent along)
        "w": (1, (x0 - WALL, x0), 1, (y0 - WALL, y1 + WALL)),
        "e": (1, (x1, x1 + WALL), 0, (y0 - WALL, y1 + WALL)),
        "s": (0, (y0 - WALL, y0), 3, (x0 - WALL, x1 + WALL)),
        "n": (0, (y1, y1 + WALL), 2, (x0 - WALL, x1 + WALL)),
    }
    for side, (along, fixed, facing, (a, b)) in sides.items():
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
            geo.add(box_lo, box_hi, kind, room, "door-frame", {facing: wall})


def _door_gaps(doors: list[Door], room: int, rect: Rect) -> list[tuple[str, float, float]]:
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


def _lights(rng, rect: Rect, house_light: tuple[float, float, float]) -> tuple[Light, ...]:
    """Ceiling lamps in a grid (up to 2 x 2) about 4.5 m apart, one colour per room."""
    x0, y0, x1, y1 = rect
    base = house_light if rng.random() < 0.7 else _LIGHT_COLOURS[rng.integers(len(_LIGHT_COLOURS))]
    colour = np.array(base) * rng.uniform(0.85, 1.2)
    nx = min(2, max(1, round((x1 - x0) / 4.5 + rng.uniform(-0.3, 0.3))))
    ny = min(2, max(1, round((y1 - y0) / 4.5 + rng.uniform(-0.3, 0.3))))
    out = []
    for i in range(nx):
        for j in range(ny):
            x = x0 + (x1 - x0) * ((i + 0.5) / nx + rng.uniform(-0.04, 0.04))
            y = y0 + (y1 - y0) * ((j + 0.5) / ny + rng.uniform(-0.04, 0.04))
            out.append(Light((float(x), float(y), 2.5), tuple(float(c) for c in colour)))
    return tuple(out)


def _build(scene_id: str) -> Scene:
    kind = scene_id.split("-")[0]
    rng = np.random.default_rng(zlib.crc32(scene_id.encode()))
    lo, hi = ROOM_COUNTS[kind]
    n = int(rng.integers(lo, hi + 1))
    open_plan = kind == "office" and rng.random() < 0.7
    for _ in range(100):
        cells = _partition(rng, n, open_plan)
        doors = _doors(rng, cells)
        if doors is not None:
            break
    else:
        raise RuntimeError(f"{scene_id}: no connected floor plan")
    rects = [_interior(c) for c in cells]
    # room kinds: the largest room is the living room / open-plan area / lobby
    order = np.argsort([-(r[2] - r[0]) * (r[3] - r[1]) for r in rects])
    if kind == "home":
        kinds = ["living"] + [_HOME_KINDS[i] for i in rng.permutation(len(_HOME_KINDS))][: n - 1]
    else:
        first = "open-plan" if open_plan else "lobby"
        rest = [k for k in _OFFICE_KINDS if k != first]
        kinds = [first] + [rest[i] for i in rng.permutation(len(rest))][: n - 1]
    room_kind = {int(order[i]): kinds[i] for i in range(n)}
    palette = _palette(rng, kind)
    geo = _Geometry()
    rooms, styles = [], []
    counts: dict[str, int] = {}
    for i, rect in enumerate(rects):
        rk = room_kind[i]
        twin = [s for s, k in styles if k == rk]
        style = twin[0] if twin and rng.random() < 0.6 else _style(rng, rk, palette)
        styles.append((style, rk))
        counts[rk] = counts.get(rk, 0) + 1
        gaps = _door_gaps(doors, i, rect)
        _walls(geo, i, rect, style.wall, gaps)
        layout = _Layout(rect, gaps)
        _furnish(rng, geo, i, rect, rk, style, layout)
        _hang_pictures(rng, geo, i, rect, style, gaps, layout)
        lights = _lights(rng, rect, palette.light)
        for light in lights:
            x, y, _ = light.position
            geo.add((x - 0.2, y - 0.2, 2.86), (x + 0.2, y + 0.2, 2.95), "lamp", i, "lamp")
        rooms.append((i, rk, rect, style, lights))
    room_objs = []
    numbered = {rk: iter(range(1, c + 1)) for rk, c in counts.items() if c > 1}
    for i, rk, rect, style, lights in rooms:
        name = rk.replace("-", " ")
        if rk in numbered:
            name = f"{name} {next(numbered[rk])}"
        room_objs.append(Room(i, name, rk, tuple(float(v) for v in rect), style.wall, style.floor,
                              lights))
    return Scene(
        id=scene_id, kind=kind, split="train" if scene_id in TRAIN_SCENES else "test",
        rooms=tuple(room_objs), doors=tuple(doors),
        boxes=np.asarray(geo.boxes, np.float32), face_tex=np.asarray(geo.tex, np.int32),
        face_uv=np.asarray(geo.uv, np.float32), box_kind=np.asarray(geo.kind, np.int32),
        box_room=np.asarray(geo.room, np.int32),
    )


@functools.cache
def load_scene(scene_id: str) -> Scene:
    """The scene with this id (built once per process, identical in every process)."""
    if scene_id not in SCENE_IDS:
        raise ValueError(f"unknown scene {scene_id!r}; known: {', '.join(SCENE_IDS)}")
    return _build(scene_id)
