"""The one reader of `poses.csv` (the world's format, and a user's): rows, and validated poses.

`read_pose_rows` gives the rows as strings (a training set needs its ``scene``, ``room`` and
``place`` columns too); `read_poses` validates the positions and yaws of exemplars. Both
refuse a file they cannot use with a one-line `PosesError` naming it. Here, not under
ocnn_cli/, so that training (models/) reads poses the same way as mapping and the bench.
"""

from __future__ import annotations

import csv
import math
import numbers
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

    def __post_init__(self) -> None:
        """A position and yaw are finite numbers (z and yaw may be unknown: None)."""
        for column in NUMERIC:
            value = getattr(self, column)
            if value is None and column not in REQUIRED:
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real) \
                    or not math.isfinite(value):
                raise PosesError(f"pose of {self.name!r}: {column}={value!r} is not a finite "
                                 "number")


def poses_path(path: str | Path) -> Path:
    """``path`` itself, or the poses.csv inside a dataset folder."""
    path = Path(path)
    return path / "poses.csv" if path.is_dir() else path


def read_pose_rows(path: str | Path, required: tuple[str, ...] = REQUIRED) -> list[dict[str, str]]:
    """The rows of a poses.csv (or of the one in a dataset folder), as strings, in file order;
    PosesError if it cannot be read or lacks a ``required`` column."""
    path = poses_path(path)
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise PosesError(f"{path}: cannot read ({exc.strerror or exc})") from None
    with handle:
        try:
            reader = csv.DictReader(handle)
            header = reader.fieldnames or []
            missing = [c for c in required if c not in header]
            if missing:
                raise PosesError(f"{path}: missing column(s) {', '.join(missing)}")
            return list(reader)
        except (csv.Error, UnicodeDecodeError) as exc:
            raise PosesError(f"{path}: not a readable CSV file ({exc})") from None


def read_poses(path: str | Path) -> dict[str, Pose]:
    """Poses by image name. ``name``, ``x`` and ``y`` are required; ``z``, ``yaw_deg``,
    ``scene`` and ``room`` are optional (empty means unknown)."""
    path = poses_path(path)
    poses: dict[str, Pose] = {}
    for line, row in enumerate(read_pose_rows(path), start=2):
        pose = _parse_row(path, line, row)
        if pose.name in poses:
            raise PosesError(f"{path}:{line}: duplicate name {pose.name!r}")
        poses[pose.name] = pose
    return poses


def parse_number(path: Path, line: int, row: dict[str, str | None], column: str,
                 required: bool, what: str = "") -> float | None:
    """One finite number from a CSV row (None when empty and not ``required``); PosesError
    naming the file, the line and the column otherwise."""
    text = (row.get(column) or "").strip()
    if not text:
        if required:
            raise PosesError(f"{path}:{line}: missing {column}{what}")
        return None
    try:
        value = float(text)
    except ValueError:
        raise PosesError(f"{path}:{line}: {column}={text!r} is not a number") from None
    if not math.isfinite(value):
        raise PosesError(f"{path}:{line}: {column}={text!r} is not finite")
    return value


def _parse_row(path: Path, line: int, row: dict[str, str | None]) -> Pose:
    name = (row.get("name") or "").strip()
    if not name:
        raise PosesError(f"{path}:{line}: empty name")
    values = {
        column: parse_number(path, line, row, column, column in REQUIRED, f" for {name!r}")
        for column in NUMERIC
    }
    return Pose(
        name=name,
        x=values["x"],
        y=values["y"],
        z=values["z"],
        yaw_deg=values["yaw_deg"],
        scene=(row.get("scene") or "").strip() or None,
        room=(row.get("room") or "").strip() or None,
    )
