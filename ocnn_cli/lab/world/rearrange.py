"""The rearranged condition: a scene after people moved, took away or brought furniture.

Homes change between mapping and use: a chair moves, a table turns, a box appears. Only
movable furniture (`furniture.MOVABLE`) changes; walls, doorways, pictures, lamps and fitted
furniture stay. Each movable piece changes with probability `share`: most are put down
elsewhere in the same room (any side, so they may turn), the rest are taken away (as is a
piece that no longer fits); each room also gains about `share` / 2 new movable pieces per
movable piece it had. Every draw comes from a random stream of its own, seeded by the seed
and the scene id, so the mapped scene (`load_scene`) never changes.
"""

from __future__ import annotations

import functools
import zlib
from dataclasses import replace

import numpy as np

from ocnn_cli.lab.world import furniture
from ocnn_cli.lab.world.floorplan import door_gaps
from ocnn_cli.lab.world.furniture import ITEMS, MOVABLE, ROOM_ITEMS, PlacedItem
from ocnn_cli.lab.world.geometry import BOX_KINDS, Boxes
from ocnn_cli.lab.world.scenes import Scene, load_scene

SHARE = 0.5  # probability that a movable piece changes
MOVE = 0.7  # of the pieces that change, the share moved (the rest are taken away)
PICTURE = BOX_KINDS.index("picture")


def _stream(scene_id: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(scene_id.encode()),
                                  zlib.crc32(b"rearranged")])


def _size(placed: PlacedItem) -> tuple[float, float]:
    """(width along its wall, depth into the room) of a placed piece."""
    x0, y0, x1, y1 = placed.footprint
    return (x1 - x0, y1 - y0) if placed.side in "sn" else (y1 - y0, x1 - x0)


def _arrivals(room_kind: str) -> list[str]:
    """What a room of this kind may gain: its own movable kinds, and boxes."""
    always, sometimes = ROOM_ITEMS[room_kind]
    return sorted({n for n in (*always, *sometimes) if n in MOVABLE} | {"storage-box"})


@functools.lru_cache(maxsize=16)
def rearranged_scene(scene_id: str, seed: int = 0, share: float = SHARE) -> Scene:
    """The scene with a seeded share of its movable furniture moved, removed or added."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share must be in [0, 1], got {share}")
    scene = load_scene(scene_id)
    rng = _stream(scene_id, seed)
    kept: list[int] = []  # indices into scene.furniture that stay as they are
    new: list[PlacedItem] = []
    for room in scene.rooms:
        index = [i for i, p in enumerate(scene.furniture) if p.room == room.index]
        movable = [i for i in index if scene.furniture[i].name in MOVABLE]
        changes = rng.random(len(movable)) < share
        moves = rng.random(len(movable)) < MOVE
        changing = {i: bool(m) for i, c, m in zip(movable, changes, moves, strict=True) if c}
        layout = furniture.Layout(room.rect, door_gaps(scene.doors, room.index, room.rect))
        pictures = scene.boxes[(scene.box_kind == PICTURE) & (scene.box_room == room.index)]
        layout.taken += [tuple(float(v) for v in b[[0, 1, 3, 4]]) for b in pictures]
        for i in index:
            if i not in changing:
                kept.append(i)
                layout.taken.append(scene.furniture[i].footprint)
        for i in (i for i in index if changing.get(i)):  # the moved ones, in order
            placed = scene.furniture[i]
            w, d = _size(placed)
            spot = furniture.find_spot(rng, ITEMS[placed.name], w, d, room.rect, layout)
            if spot is not None:
                layout.taken.append(spot[1])
                new.append(replace(placed, side=spot[0], footprint=spot[1]))
        looks = dict(scene.furniture[index[0]].materials) if index else {}
        arrivals = _arrivals(room.kind)
        for _ in range(rng.binomial(len(movable), share / 2)):
            item = ITEMS[arrivals[rng.integers(len(arrivals))]]
            w, d = rng.uniform(*item.width), rng.uniform(*item.depth)
            spot = furniture.find_spot(rng, item, w, d, room.rect, layout)
            if spot is None or not looks:
                continue
            layout.taken.append(spot[1])
            front = item.front[rng.integers(len(item.front))] if item.front else looks["body"]
            materials = tuple({**looks, "front": front}.items())
            new.append(PlacedItem(item.name, room.index, spot[0], spot[1],
                                  tuple(item.parts(w, d, rng)), materials))
    return _with_furniture(scene, kept, new)


def _with_furniture(scene: Scene, kept: list[int], new: list[PlacedItem]) -> Scene:
    """The scene's boxes except the furniture not in `kept`, then the boxes of `new`."""
    renumber = {old: k for k, old in enumerate(kept)}
    stays = np.array([i < 0 or i in renumber for i in scene.box_item.tolist()], bool)
    box_item = np.array([renumber.get(i, -1) for i in scene.box_item[stays].tolist()], np.int32)
    boxes = Boxes()
    items = [scene.furniture[i] for i in kept]
    for placed in new:
        furniture.add_item(boxes, placed, len(items))
        items.append(placed)
    added = boxes.arrays()
    return replace(
        scene,
        boxes=np.concatenate([scene.boxes[stays], added["boxes"]]),
        face_tex=np.concatenate([scene.face_tex[stays], added["face_tex"]]),
        face_uv=np.concatenate([scene.face_uv[stays], added["face_uv"]]),
        box_kind=np.concatenate([scene.box_kind[stays], added["box_kind"]]),
        box_room=np.concatenate([scene.box_room[stays], added["box_room"]]),
        box_item=np.concatenate([box_item, added["box_item"]]),
        furniture=tuple(items),
    )
