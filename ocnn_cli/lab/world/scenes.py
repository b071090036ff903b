"""Procedural scenes: houses and offices made of rectangular rooms, doors, furniture, pictures.

All geometry is a list of axis-aligned boxes (walls with door gaps, lintels, furniture,
pictures, lamps) plus each room's floor and ceiling planes, each face with a material and a
texture mapping, so the renderer can intersect everything with one slab test. A scene is
built from a seed derived from its id with zlib.crc32, so it is the same in every process
(tests/golden/world.json holds its fingerprint). This module holds the scene model, its
free-space queries and the order of the build; `floorplan` cuts the rooms and doors,
`furniture` furnishes them, `geometry` holds the boxes both make.
"""

from __future__ import annotations

import functools
import zlib
from dataclasses import dataclass

import numpy as np

from ocnn_cli.lab.world import furniture
from ocnn_cli.lab.world.floorplan import Door, door_gaps, floor_plan, walls
from ocnn_cli.lab.world.furniture import PlacedItem
from ocnn_cli.lab.world.geometry import BOX_KINDS, WALL, Boxes, Light, Rect

HOMES = tuple(f"home-{i:02d}" for i in range(1, 13))
OFFICES = tuple(f"office-{i:02d}" for i in range(1, 4))
SCENE_IDS: tuple[str, ...] = HOMES + OFFICES
# Validation: one home and one office held out of training, where every setting is chosen
# (the first of each kind: the scenes the sequence bench already chose on). The evaluation
# never sees a choice made on its own scenes.
VALIDATION_SCENES: tuple[str, ...] = (HOMES[0], OFFICES[0])
TRAIN_SCENES: tuple[str, ...] = HOMES[1:10] + OFFICES[1:2]
# The 12 scenes the checkpoints trained before the hold-out saw (validation ones included).
TRAIN_SCENES_BEFORE_HOLDOUT: tuple[str, ...] = HOMES[:10] + OFFICES[:2]
TEST_SCENES: tuple[str, ...] = HOMES[10:] + OFFICES[2:]
ROOM_COUNTS = {"home": (4, 7), "office": (4, 8)}


def _split_of(scene_id: str) -> str:
    if scene_id in VALIDATION_SCENES:
        return "val"
    return "train" if scene_id in TRAIN_SCENES else "test"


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


@dataclass(frozen=True, eq=False)
class Scene:
    """One scene; boxes are (B, 6) float32 rows x0, y0, z0, x1, y1, z1.

    face_tex (B, 6) holds material ids (textures.texture_id) per face, face_uv (B, 6, 4) the
    texture mapping per face: U = (u - u0) * su, V = (v - v0) * sv, with (u, v) = (y, z)
    on x faces, (x, z) on y faces, (x, y) on z faces; U runs left to right as a viewer in
    front of the face sees it (faces in `geometry.Face` order). box_kind indexes BOX_KINDS,
    box_room is the owning room.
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
    box_item: np.ndarray  # index into furniture, -1 for walls, pictures, lamps
    furniture: tuple[PlacedItem, ...]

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



def _build(scene_id: str) -> Scene:
    kind = scene_id.split("-")[0]
    rng = np.random.default_rng(zlib.crc32(scene_id.encode()))
    lo, hi = ROOM_COUNTS[kind]
    n = int(rng.integers(lo, hi + 1))
    open_plan = kind == "office" and rng.random() < 0.7
    rects, doors = floor_plan(rng, scene_id, n, open_plan)
    # room kinds: the largest room is the living room / open-plan area / lobby
    order = np.argsort([-(r[2] - r[0]) * (r[3] - r[1]) for r in rects])
    if kind == "home":
        pool = furniture.HOME_KINDS
        kinds = ["living"] + [pool[i] for i in rng.permutation(len(pool))][: n - 1]
    else:
        first = "open-plan" if open_plan else "lobby"
        rest = [k for k in furniture.OFFICE_KINDS if k != first]
        kinds = [first] + [rest[i] for i in rng.permutation(len(rest))][: n - 1]
    room_kind = {int(order[i]): kinds[i] for i in range(n)}
    palette = furniture.palette(rng, kind)
    boxes = Boxes()
    rooms, styles, items = [], [], []
    counts: dict[str, int] = {}
    for i, rect in enumerate(rects):
        rk = room_kind[i]
        twin = [s for s, k in styles if k == rk]
        style = twin[0] if twin and rng.random() < 0.6 else furniture.style(rng, rk, palette)
        styles.append((style, rk))
        counts[rk] = counts.get(rk, 0) + 1
        gaps = door_gaps(doors, i, rect)
        walls(boxes, i, rect, style.wall, gaps)
        layout = furniture.Layout(rect, gaps)
        for placed in furniture.furnish(rng, i, rect, rk, style, layout):
            furniture.add_item(boxes, placed, len(items))
            items.append(placed)
        furniture.hang_pictures(rng, boxes, i, rect, style, gaps, layout)
        lights = furniture.lights(rng, rect, palette.light)
        for light in lights:
            x, y, _ = light.position
            boxes.add((x - 0.2, y - 0.2, 2.86), (x + 0.2, y + 0.2, 2.95), "lamp", i, "lamp")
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
        id=scene_id, kind=kind, split=_split_of(scene_id),
        rooms=tuple(room_objs), doors=tuple(doors), **boxes.arrays(), furniture=tuple(items))


@functools.cache
def load_scene(scene_id: str) -> Scene:
    """The scene with this id (built once per process, identical in every process)."""
    if scene_id not in SCENE_IDS:
        raise ValueError(f"unknown scene {scene_id!r}; known: {', '.join(SCENE_IDS)}")
    return _build(scene_id)
