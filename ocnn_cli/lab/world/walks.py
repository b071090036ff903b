"""Robot walks through a scene's free space, for the sequence benchmark (issue 26).

A walk is a robot's path at 5 Hz: it drives in straight legs between random free points of
its room at about 0.5 m/s, facing where it drives (it turns on the spot between legs), and
now and then drives through a door into the next room. Optionally it is kidnapped once:
carried, between two frames, to a free point of another room, where it walks on. Every
position on a leg is free space (0.3 m from walls and furniture) except the few inside a
doorway. A walk knows its true poses; its odometry is the true motion between frames with
noise (`noisy_odometry`), and across a kidnap the odometry reports what the wheels did:
nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocnn_cli.lab.world.scenes import Scene

HZ = 5.0
SPEED = 0.5  # metres a second: 0.1 m a frame
DOOR_SHARE = 0.35  # of the legs: through a door of the room, when it has one
APPROACH = 0.5  # metres from the wall where a door leg starts and ends


@dataclass
class Walk:
    """True poses (N, 3) x, y, yaw_deg at 5 Hz, and the frame the robot was carried at."""

    poses: np.ndarray
    kidnap: int | None = None

    @property
    def times(self) -> np.ndarray:
        return np.arange(len(self.poses)) / HZ


def _door_legs(scene: Scene, room: int) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """(approach in this room, exit in the other, other room) for each door of ``room``."""
    legs = []
    for door in scene.doors:
        if room not in door.rooms:
            continue
        other = door.rooms[1] if door.rooms[0] == room else door.rooms[0]
        mid = 0.5 * (door.span[0] + door.span[1])
        centre = scene.rooms[room].centre
        axis = 0 if door.axis == "x" else 1
        side = 1.0 if centre[axis] > door.at else -1.0
        inside, outside = np.zeros(2), np.zeros(2)
        inside[axis], outside[axis] = door.at + side * APPROACH, door.at - side * APPROACH
        inside[1 - axis] = outside[1 - axis] = mid
        if scene.is_free(inside)[0] and scene.is_free(outside)[0]:
            legs.append((inside, outside, other))
    return legs


def _leg(start: np.ndarray, end: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` from ``start`` (excluded) to ``end`` (included)."""
    length = float(np.linalg.norm(end - start))
    n = max(1, int(np.ceil(length / step)))
    return start + (end - start) * (np.arange(1, n + 1) / n)[:, None]


def _heading(a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    return float(np.degrees(np.arctan2(d[0], d[1])) % 360.0)  # 0 along +y, 90 along +x


def random_walk(scene: Scene, rng: np.random.Generator, frames: int,
                kidnap: bool = False, start_room: int | None = None) -> Walk:
    """A walk of ``frames`` frames from a random free point (of ``start_room`` if given);
    with ``kidnap``, carried once, between a third and two thirds of the way."""
    step = SPEED / HZ
    position = scene.sample_free(rng, 1, start_room)[0]
    room = int(scene.room_at(position)[0])
    points: list[np.ndarray] = [position]
    headings: list[float] = [float(rng.uniform(0, 360))]
    carried_at = int(rng.integers(frames // 3, 2 * frames // 3)) if kidnap else None
    carried = None
    tries = 0
    while len(points) < frames:
        tries += 1
        if tries > 10_000:
            raise RuntimeError(f"{scene.id}: no walk found from {position}")
        if carried_at is not None and carried is None and len(points) >= carried_at:
            others = [r.index for r in scene.rooms if r.index != room]
            room = int(rng.choice(others))
            position = scene.sample_free(rng, 1, room)[0]
            carried = len(points)
            points.append(position)
            headings.append(float(rng.uniform(0, 360)))
            continue
        doors = _door_legs(scene, room)
        if doors and rng.random() < DOOR_SHARE:
            inside, outside, other = doors[int(rng.integers(len(doors)))]
            approach = _leg(position, inside, step)
            if not scene.is_free(approach).all():
                continue
            leg = np.r_[approach, _leg(inside, outside, step)]
            room = other
        else:
            target = scene.sample_free(rng, 1, room)[0]
            leg = _leg(position, target, step)
            if not scene.is_free(leg).all():
                continue
        heading = _heading(position, leg[-1])
        if carried is None and carried_at is not None:  # carried off in the middle of a leg
            leg = leg[: max(1, carried_at - len(points))]
        for point in leg:
            points.append(point)
            headings.append(heading)
        position = leg[-1]
        room = int(scene.room_at(position)[0]) if scene.room_at(position)[0] >= 0 else room
    poses = np.c_[np.array(points[:frames]), np.array(headings[:frames])]
    return Walk(poses, carried)


def true_odometry(poses: np.ndarray) -> np.ndarray:
    """(N, 3) dx, dy, dyaw_deg of each frame since the one before (row 0: zeros), in the
    robot's frame at the frame before (docs/CONVENTIONS.md)."""
    out = np.zeros((len(poses), 3))
    d = np.diff(poses[:, :2], axis=0)
    h = np.radians(poses[:-1, 2])
    out[1:, 0] = d[:, 0] * np.sin(h) + d[:, 1] * np.cos(h)  # forward (sin h, cos h)
    out[1:, 1] = d[:, 0] * np.cos(h) - d[:, 1] * np.sin(h)  # right (cos h, -sin h)
    out[1:, 2] = (np.diff(poses[:, 2]) + 180.0) % 360.0 - 180.0
    return out


def noisy_odometry(walk: Walk, rng: np.random.Generator, translation: float = 0.05,
                   rotation_deg: float = 1.0) -> np.ndarray:
    """The walk's odometry with noise: each translation off by a Gaussian share (sd
    ``translation``) plus 1 cm, each turn by ``rotation_deg`` plus 5% of it; zero motion
    across a kidnap (the wheels did not turn)."""
    odometry = true_odometry(walk.poses)
    moved = np.linalg.norm(odometry[:, :2], axis=1, keepdims=True)
    odometry[:, :2] += rng.normal(0, 1, (len(odometry), 2)) * (translation * moved + 0.01)
    odometry[:, 2] += rng.normal(0, 1, len(odometry)) * (rotation_deg
                                                          + 0.05 * np.abs(odometry[:, 2]))
    if walk.kidnap is not None:
        odometry[walk.kidnap] = 0.0
    odometry[0] = 0.0
    return odometry
