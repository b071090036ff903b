"""Reading a user's `poses.csv` (the world's format): positions and yaws of exemplars."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

REQUIRED = ("name", "x", "y")
NUMERIC = ("x", "y", "z", "yaw_deg")


class PosesError(ValueError):
    """A poses file that cannot be used; one line naming the file, the row and the problem."""


@dataclass(frozen=True)
class Pose:
    name: str
    x: float
    y: float
    z: float | None = None
    yaw_deg: float | None = None
    scene: str | None = None
    room: str | None = None


def read_poses(path: str | Path) -> dict[str, Pose]:
    """Poses by image name. ``name``, ``x`` and ``y`` are required; ``z``, ``yaw_deg``,
    ``scene`` and ``room`` are optional (empty means unknown)."""
    path = Path(path)
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise PosesError(f"{path}: cannot read ({exc.strerror or exc})") from None
    with handle:
        try:
            reader = csv.DictReader(handle)
            header = reader.fieldnames or []
            missing = [c for c in REQUIRED if c not in header]
            if missing:
                raise PosesError(f"{path}: missing column(s) {', '.join(missing)}")
            poses: dict[str, Pose] = {}
            for line, row in enumerate(reader, start=2):
                poses_row = _parse_row(path, line, row)
                if poses_row.name in poses:
                    raise PosesError(f"{path}:{line}: duplicate name {poses_row.name!r}")
                poses[poses_row.name] = poses_row
        except (csv.Error, UnicodeDecodeError) as exc:
            raise PosesError(f"{path}: not a readable CSV file ({exc})") from None
    return poses


def _parse_row(path: Path, line: int, row: dict[str, str | None]) -> Pose:
    name = (row.get("name") or "").strip()
    if not name:
        raise PosesError(f"{path}:{line}: empty name")
    values: dict[str, float | None] = {}
    for column in NUMERIC:
        text = (row.get(column) or "").strip()
        if not text:
            if column in REQUIRED:
                raise PosesError(f"{path}:{line}: missing {column} for {name!r}")
            values[column] = None
            continue
        try:
            value = float(text)
        except ValueError:
            raise PosesError(f"{path}:{line}: {column}={text!r} is not a number") from None
        if not math.isfinite(value):
            raise PosesError(f"{path}:{line}: {column}={text!r} is not finite")
        values[column] = value
    return Pose(
        name=name,
        x=values["x"],
        y=values["y"],
        z=values["z"],
        yaw_deg=values["yaw_deg"],
        scene=(row.get("scene") or "").strip() or None,
        room=(row.get("room") or "").strip() or None,
    )
