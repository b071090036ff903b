"""A reconstruction's registered cameras as ocnn's poses (docs/CONVENTIONS.md).

- Position: the camera centre ``-R^T t``, times the scale.
- Up: the reconstruction's z (OpenSfM aligns z up, to GPS or to upright cameras). Where the
  cameras' mean up axis (their -y) is more than `MAX_TILT_DEG` from z, the reconstruction is
  not gravity-aligned (COLMAP's frame is arbitrary) and is refused, unless ``level`` rotates
  it so that the cameras' mean up axis becomes z (the camera was carried upright).
- Yaw: the heading of the panorama's column 0 in the ground plane. For an equirectangular
  camera that is the camera's -z; for a perspective view cut from the panorama, the view's
  optical axis turned right by ``view_heading`` degrees (180: the view looks at the
  panorama's centre column, as COLMAP's panorama_sfm.py renders its reference view).
- Scale: a factor, or a known distance between two named images; without either, GPS
  (OpenSfM) says the frame is in metres, and otherwise a warning says it is not known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ocnn_cli.defaults import DEFAULT_VIEW_HEADING
from ocnn_cli.models.poses import Pose
from ocnn_cli.sfm.colmap import is_colmap, read_colmap
from ocnn_cli.sfm.geometry import Model, ReconstructionError, View, rotation_between
from ocnn_cli.sfm.opensfm import read_opensfm

MAX_TILT_DEG = 10.0  # the cameras' mean up axis within this of z: the frame is level
MIN_HORIZONTAL = math.sin(math.radians(5.0))  # a view looking within 5 deg of vertical: refused


@dataclass(frozen=True)
class SfmOptions:
    """How to read a reconstruction (the `map build` options of the same names)."""

    reconstruction: int | None = None  # which of several; default the largest
    scale: str | None = None  # a factor, or "NAME_A,NAME_B,METRES"
    level: bool = False
    view_prefix: str | None = None  # perspective views named PREFIX + panorama name
    view_heading: float = DEFAULT_VIEW_HEADING


@dataclass
class SfmPoses:
    """Poses by panorama name, and what the user should be told about them."""

    path: Path
    poses: dict[str, Pose]
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def match(self, files: list[Path]) -> tuple[list[tuple[Path, Pose]], list[tuple[str, str]]]:
        """The image files that have a pose, with it; and the (file or name, reason) of the
        images without a pose and of the poses without an image."""
        by_name = {p.name: p for p in files}
        matched = [(p, self.poses[p.name]) for p in files if p.name in self.poses]
        skipped = [(str(p), f"no camera for it in {self.path.name}") for p in files
                   if p.name not in self.poses]
        folder = files[0].parent if files else Path(".")
        skipped += [(name, f"in {self.path.name} but not an image in {folder}")
                    for name in self.poses if name not in by_name]
        return matched, skipped


def is_reconstruction(path: str | Path) -> bool:
    """Whether ``path`` is an OpenSfM reconstruction (a .json file) or a COLMAP model."""
    path = Path(path)
    return (path.suffix.lower() == ".json" and path.is_file()) or is_colmap(path)


def read_reconstruction(path: str | Path, options: SfmOptions | None = None) -> SfmPoses:
    """The poses of the reconstruction at ``path``; ReconstructionError (one line) if it
    cannot be used."""
    path, options = Path(path), options or SfmOptions()
    if not math.isfinite(options.view_heading):
        raise ReconstructionError(f"--view-heading {options.view_heading}: not a finite angle")
    if path.suffix.lower() == ".json":
        model = read_opensfm(path, options.reconstruction)
    else:
        model = read_colmap(path, options.reconstruction)
    views = _named_views(model, options.view_prefix)
    if not views:
        what = (f"no registered image's name starts with --view-prefix {options.view_prefix!r}"
                if options.view_prefix else "no registered images")
        raise ReconstructionError(f"{model.path}: {what}")
    scale, warnings = _scale(model, views, options.scale)
    level = _levelling(model, views, options.level)
    poses = {name: _pose(model.path, name, view, level, scale, options.view_heading)
             for name, view in views.items()}
    return SfmPoses(path=model.path, poses=poses, notes=list(model.notes or []),
                    warnings=warnings)


def _named_views(model: Model, prefix: str | None) -> dict[str, View]:
    """Views by panorama name: with ``prefix``, only views named PREFIX + name."""
    if prefix is None:
        return {v.name: v for v in model.views}
    return {v.name[len(prefix):]: v for v in model.views if v.name.startswith(prefix)}


def _scale(model: Model, views: dict[str, View], scale: str | None) -> tuple[float, list[str]]:
    if scale is None:
        if model.metric:
            return 1.0, []
        return 1.0, [f"{model.path}: the reconstruction's scale is not known (no GPS); its "
                     "units are taken as metres, which --max-metres and the metres estimate "
                     "assume: pass --scale FACTOR or --scale NAME_A,NAME_B,METRES"]
    parts = [p.strip() for p in scale.split(",")]
    if len(parts) == 1:
        factor = _positive(parts[0], scale)
    elif len(parts) == 3:
        metres = _positive(parts[2], scale)
        for name in parts[:2]:
            if name not in views:
                raise ReconstructionError(f"--scale {scale}: {name!r} is not a registered "
                                          f"image of {model.path}")
        span = float(np.linalg.norm(views[parts[0]].centre - views[parts[1]].centre))
        if span < 1e-12:
            raise ReconstructionError(f"--scale {scale}: the two cameras are at the same place")
        factor = metres / span
    else:
        raise ReconstructionError(f"--scale {scale!r}: give a factor or NAME_A,NAME_B,METRES")
    return factor, []


def _positive(text: str, scale: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ReconstructionError(f"--scale {scale!r}: {text!r} is not a number") from None
    if not math.isfinite(value) or value <= 0:
        raise ReconstructionError(f"--scale {scale!r}: {text!r} must be positive")
    return value


def _levelling(model: Model, views: dict[str, View], level: bool) -> np.ndarray:
    """The rotation of the world frame that makes it z up (see the module docstring)."""
    ups = np.array([-v.rotation[1] for v in views.values()])  # each camera's -y in the world
    mean = ups.sum(axis=0)
    norm = float(np.linalg.norm(mean))
    if norm < 1e-9:
        raise ReconstructionError(f"{model.path}: the cameras' up axes cancel out; no up "
                                  "direction can be told")
    mean /= norm
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(mean[2])))))
    if level:
        return rotation_between(mean, np.array([0.0, 0.0, 1.0]))
    if tilt > MAX_TILT_DEG:
        raise ReconstructionError(
            f"{model.path}: not gravity-aligned: the cameras' mean up axis is {tilt:.1f} deg "
            f"from the reconstruction's z; align it first, or pass --level to take that axis "
            "as up (cameras carried upright)")
    return np.eye(3)


def _pose(path: Path, name: str, view: View, level: np.ndarray, scale: float,
          view_heading: float) -> Pose:
    centre = np.round(level @ view.centre * scale, 9)  # nanometres: no -0.0 or 0.999...9
    axis = level @ view.rotation[2]  # the camera's z in the (levelled) world
    horizontal = math.hypot(axis[0], axis[1])
    if horizontal < MIN_HORIZONTAL:
        raise ReconstructionError(f"{path}: {name!r}: the camera looks straight up or down, "
                                  "so it has no heading")
    heading = math.degrees(math.atan2(axis[0], axis[1]))
    yaw = (heading + (180.0 if view.spherical else view_heading)) % 360.0
    return Pose(name=name, x=float(centre[0]) + 0.0, y=float(centre[1]) + 0.0,
                z=float(centre[2]) + 0.0,
                yaw_deg=0.0 if yaw >= 360.0 else yaw)
