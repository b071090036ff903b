"""Furnishing a room: materials (a building's palette, a room's style), furniture, pictures
and ceiling lamps. Every draw comes from the scene's one random stream, in a fixed order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ocnn_cli.lab.world import textures
from ocnn_cli.lab.world.floorplan import Gap
from ocnn_cli.lab.world.geometry import INTO_ROOM, Boxes, Face, Light, Rect, Side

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
ITEMS = {i.name: i for i in [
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
    # never in a furnished room: only what a rearranged room gains
    _Item("storage-box", (0.4, 0.7), (0.35, 0.5), "wall",
          lambda w, d, rng: [(0, 0, 0, w, d, rng.uniform(0.3, 0.6), "crate")]),
]}
# what people move, take away or bring between mapping and use (rearrange.py); the rest is
# fitted, plumbed or too heavy, and stays
MOVABLE = frozenset({"sofa", "armchair", "coffee-table", "chair", "dining-table", "nightstand",
                     "low-shelf", "desk", "filing-cabinet", "plant", "big-plant", "storage-box"})

ROOM_ITEMS = {  # kind -> (always, sometimes); a few "sometimes" items are drawn at random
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

HOME_KINDS = ["kitchen", "bedroom", "bath", "bedroom", "dining", "study"]
OFFICE_KINDS = ["meeting", "office", "break-room", "office", "lobby", "meeting", "office"]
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
class RoomStyle:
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
class Palette:
    """The materials one building draws its rooms from, so that rooms share looks."""

    walls: tuple[str, ...]
    wet_walls: tuple[str, ...]
    floors: tuple[str, ...]
    wet_floors: tuple[str, ...]
    woods: tuple[str, ...]
    fabrics: tuple[str, ...]
    tops: tuple[str, ...]
    light: tuple[float, float, float]


def palette(rng: np.random.Generator, scene_kind: str) -> Palette:
    def pick(pool: list[str], k: int) -> tuple[str, ...]:
        return tuple(pool[i] for i in rng.choice(len(pool), k, replace=False))

    home = scene_kind == "home"
    fabrics = [n for n in textures.material_names("furniture") if n.startswith("fabric")]
    return Palette(
        walls=pick(_dry_walls(scene_kind), 4 if home else 2),
        wet_walls=pick(["tile-wall-white", "tile-wall-mint", "paint-white", "concrete-wall"], 2),
        floors=pick(_FLOORS[scene_kind], 2),
        wet_floors=pick(_FLOORS["wet"], 2),
        woods=pick(["wood-oak", "wood-walnut", "wood-white", "wood-black"], 2),
        fabrics=pick(fabrics, 2),
        tops=pick(["stone-dark", "stone-light", "wood-oak", "wood-white"], 2),
        light=_LIGHT_COLOURS[rng.integers(len(_LIGHT_COLOURS))],
    )


def style(rng: np.random.Generator, kind: str, palette: Palette) -> RoomStyle:
    def one(pool: tuple[str, ...]) -> str:
        return pool[rng.integers(len(pool))]

    wet = kind in ("bath", "kitchen", "break-room")
    pictures = textures.material_names("picture")
    return RoomStyle(
        wall=one(palette.wet_walls if wet and rng.random() < 0.6 else palette.walls),
        floor=one(palette.wet_floors if wet else palette.floors),
        body=one(palette.woods), soft=one(palette.fabrics), top=one(palette.tops),
        pictures=[pictures[i] for i in rng.integers(len(pictures), size=4)],
    )


class Layout:
    """Places furniture and pictures in one room without overlaps or blocked doors."""

    def __init__(self, rect: Rect, doors: list[Gap]) -> None:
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
    def overlap(a: Rect, b: Rect) -> bool:
        return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]

    def fits(self, fp: Rect, clearance: float) -> bool:
        grown = (fp[0] - clearance, fp[1] - clearance, fp[2] + clearance, fp[3] + clearance)
        x0, y0, x1, y1 = self.rect
        if fp[0] < x0 - 1e-6 or fp[1] < y0 - 1e-6 or fp[2] > x1 + 1e-6 or fp[3] > y1 + 1e-6:
            return False
        if any(self.overlap(fp, k) for k in self.keep_clear):
            return False
        return not any(self.overlap(grown, t) for t in self.taken)



def _place_wall(rng, rect: Rect, w: float, d: float) -> tuple[Side, float, Rect]:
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


def _to_world(part: Part, side: Side, fp: Rect):
    """Local part -> world box; returns lo, hi and the face that looks into the room."""
    lx0, ly0, z0, lx1, ly1, z1, _ = part
    x0, y0, x1, y1 = fp
    if side == "s":
        return (x0 + lx0, y0 + ly0, z0), (x0 + lx1, y0 + ly1, z1), INTO_ROOM[side]
    if side == "n":
        return (x1 - lx1, y1 - ly1, z0), (x1 - lx0, y1 - ly0, z1), INTO_ROOM[side]
    if side == "w":
        return (x0 + ly0, y1 - lx1, z0), (x0 + ly1, y1 - lx0, z1), INTO_ROOM[side]
    return (x1 - ly1, y0 + lx0, z0), (x1 - ly0, y0 + lx1, z1), INTO_ROOM[side]



@dataclass(frozen=True)
class PlacedItem:
    """One piece of furniture as placed: its footprint against a side, its parts, materials.

    materials maps each part role to a material name (front: the face looking into the
    room), so that the same item can be put down elsewhere (rearrange.py) looking the same.
    """

    name: str
    room: int
    side: Side  # the wall it stands against (centre items: the way it faces)
    footprint: Rect
    parts: tuple[Part, ...]
    materials: tuple[tuple[str, str], ...]


def find_spot(rng: np.random.Generator, item: _Item, w: float, d: float, rect: Rect,
              layout: Layout) -> tuple[Side, Rect] | None:
    """Up to 40 random tries at a side and footprint where a w x d item fits, else None."""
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
            return side, fp
    return None


def furnish(rng: np.random.Generator, room: int, rect: Rect, kind: str, style: RoomStyle,
            layout: Layout) -> list[PlacedItem]:
    """The room kind's fixed items and a few random extras, placed without overlaps."""
    always, sometimes = ROOM_ITEMS[kind]
    extra = [sometimes[i] for i in rng.permutation(len(sometimes))[: rng.integers(3, 7)]]
    area = (rect[2] - rect[0]) * (rect[3] - rect[1])
    placed = []
    for name in always + extra:
        item = ITEMS[name]
        w, d = rng.uniform(*item.width), rng.uniform(*item.depth)
        if layout.used_area + w * d > 0.3 * area:
            continue
        spot = find_spot(rng, item, w, d, rect, layout)
        if spot is None:
            continue
        side, fp = spot
        layout.taken.append(fp)
        layout.used_area += w * d
        front = style.fronts.setdefault(name, item.front[rng.integers(len(item.front))]
                                        if item.front else style.body)
        roles = {"body": style.body, "soft": style.soft, "top": style.top, "front": front}
        placed.append(PlacedItem(name, room, side, fp, tuple(item.parts(w, d, rng)),
                                 tuple(roles.items())))
    return placed


_FIXED_ROLES = {"metal": "metal-grey", "ceramic": "stone-light", "pot": "stone-dark",
                "leaves": "fabric-green", "crate": "wood-oak"}


def add_item(boxes: Boxes, placed: PlacedItem, item_index: int) -> None:
    """The boxes of one placed item."""
    materials = {**_FIXED_ROLES, **dict(placed.materials)}
    for part in placed.parts:
        lo, hi, facing = _to_world(part, placed.side, placed.footprint)
        role = part[6]
        if role == "front":
            faces = {facing: materials["front"]}
            if placed.name == "counter" and hi[2] < 1.0:
                faces[Face.TOP] = materials["top"]
            boxes.add(lo, hi, "furniture", placed.room, materials["body"], faces, item_index)
        elif role == "screen":
            boxes.add(lo, hi, "furniture", placed.room, "wood-black", {facing: "screen"},
                      item_index)
        else:
            boxes.add(lo, hi, "furniture", placed.room, materials[role], item=item_index)


def hang_pictures(rng: np.random.Generator, boxes: Boxes, room: int, rect: Rect,
                  style: RoomStyle, doors: list[Gap], layout: Layout) -> None:
    """Two to four framed pictures on free stretches of wall, off furniture and doorways."""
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
            if any(Layout.overlap(grown, t) for t in layout.taken):
                continue  # keep pictures off furniture (simplest: no overlap at all)
            hung.append((side, p, p + width))
            boxes.add((fp[0], fp[1], z0), (fp[2], fp[3], z1), "picture", room, "wood-black",
                      {INTO_ROOM[side]: name})
            break



def lights(rng: np.random.Generator, rect: Rect,
           house_light: tuple[float, float, float]) -> tuple[Light, ...]:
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

