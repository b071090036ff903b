"""What scenes are made of: axis-aligned boxes with a material and a texture mapping per face,
and room lights. Shared by the floor plan (walls, lintels) and the furniture.

Walls: every room owns a 6 cm half-wall just outside each side of its interior rectangle, so
two neighbouring rooms together make a 12 cm wall whose faces carry each room's own material.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from ocnn_cli.lab.world import textures

CEILING = 3.0
WALL = 0.06  # half a wall: each side of a wall belongs to one room
DOOR_HEIGHT = 2.1

BOX_KINDS = ("wall", "lintel", "furniture", "picture", "lamp")
Rect = tuple[float, float, float, float]  # x0, y0, x1, y1
Side = str  # a side of a room: "w", "s", "e" or "n"


class Face(IntEnum):
    """The six faces of a box, named by the way their outward normal points."""

    WEST = 0  # -x
    EAST = 1  # +x
    SOUTH = 2  # -y
    NORTH = 3  # +y
    BOTTOM = 4  # -z
    TOP = 5  # +z


# the face of a box standing against a room's side that looks into the room
INTO_ROOM = {"w": Face.EAST, "e": Face.WEST, "s": Face.NORTH, "n": Face.SOUTH}


@dataclass(frozen=True)
class Light:
    position: tuple[float, float, float]
    colour: tuple[float, float, float]  # RGB intensity (about 1 = a normal room light)


class Boxes:
    """Accumulates boxes with per-face materials and texture mappings."""

    def __init__(self) -> None:
        self.boxes: list[list[float]] = []
        self.tex: list[list[int]] = []
        self.uv: list[np.ndarray] = []
        self.kind: list[int] = []
        self.room: list[int] = []
        self.item: list[int] = []

    def add(self, lo: tuple[float, float, float], hi: tuple[float, float, float], kind: str,
            room: int, material: str, faces: dict[int, str] | None = None,
            item: int = -1) -> None:
        """A box with `material` on every face except those named in `faces`; `item` is the
        index of the piece of furniture it belongs to (-1: none)."""
        names = [(faces or {}).get(f, material) for f in Face]
        uv = np.zeros((6, 4), np.float32)
        for f, name in enumerate(names):
            uv[f] = face_mapping(Face(f), name, lo, hi)
        self.boxes.append([*lo, *hi])
        self.tex.append([textures.texture_id(n) for n in names])
        self.uv.append(uv)
        self.kind.append(BOX_KINDS.index(kind))
        self.room.append(room)
        self.item.append(item)

    def arrays(self) -> dict[str, np.ndarray]:
        """The boxes as the `Scene` fields boxes, face_tex, face_uv, box_kind/room/item."""
        return {"boxes": np.asarray(self.boxes, np.float32).reshape(-1, 6),
                "face_tex": np.asarray(self.tex, np.int32).reshape(-1, 6),
                "face_uv": np.asarray(self.uv, np.float32).reshape(-1, 6, 4),
                "box_kind": np.asarray(self.kind, np.int32),
                "box_room": np.asarray(self.room, np.int32),
                "box_item": np.asarray(self.item, np.int32)}


# u axis per face (0 x, 1 y) and its sign so U runs left to right seen from in front
_FACE_U = {Face.WEST: (1, -1.0), Face.EAST: (1, 1.0), Face.SOUTH: (0, 1.0),
           Face.NORTH: (0, -1.0), Face.BOTTOM: (0, 1.0), Face.TOP: (0, 1.0)}


def face_mapping(face: Face, name: str, lo, hi) -> np.ndarray:
    """U = (u - u0) * su, V = (v - v0) * sv for material `name` on one face of box lo..hi."""
    axis_u, sign = _FACE_U[face]
    axis_v = 1 if face >= Face.BOTTOM else 2
    size = textures.MATERIALS[textures.texture_id(name)].size_m
    if size is not None:  # tiling, anchored to the world so neighbouring boxes line up
        return np.array([0.0, sign / size[0], 0.0, 1.0 / size[1]], np.float32)
    extent_u, extent_v = hi[axis_u] - lo[axis_u], hi[axis_v] - lo[axis_v]
    u0 = lo[axis_u] if sign > 0 else hi[axis_u]
    return np.array([u0, sign / extent_u, lo[axis_v], 1.0 / extent_v], np.float32)
