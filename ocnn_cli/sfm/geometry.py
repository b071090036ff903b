"""Registered cameras (world-to-camera rotation and translation) and the rotations they use.

Both OpenSfM and COLMAP store a camera as ``x_cam = R x_world + t`` with the camera frame x
right, y down, z forward; the camera centre is ``-R^T t``. An equirectangular (spherical)
camera's centre column looks along its z axis, so its column 0 looks along -z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ocnn_cli.models.poses import PosesError


class ReconstructionError(PosesError):
    """A reconstruction that cannot be used; one line naming the file and the problem."""


@dataclass(frozen=True)
class View:
    """One registered image: its name, ``R`` (3, 3) and ``t`` (3,) world to camera, and
    whether its camera is equirectangular (else a perspective view cut from a panorama)."""

    name: str
    rotation: np.ndarray
    translation: np.ndarray
    spherical: bool

    @property
    def centre(self) -> np.ndarray:
        return -self.rotation.T @ self.translation


@dataclass
class Model:
    """What a reader found: the registered views, whether the frame is in metres (OpenSfM
    aligned to GPS), and notes for the user (which reconstruction of several was used)."""

    path: Path
    views: list[View]
    metric: bool = False
    notes: list[str] | None = None


def finite_vector(path: Path, where: str, field: str, value: object, size: int) -> np.ndarray:
    """``value`` as ``size`` finite floats; ReconstructionError naming ``where`` otherwise."""
    if not isinstance(value, (list, tuple)) or len(value) != size:
        raise ReconstructionError(f"{path}: {where}: {field} must be a list of {size} numbers, "
                                  f"not {_short(value)}")
    try:
        out = np.array([float(v) for v in value], np.float64)
    except (TypeError, ValueError):
        raise ReconstructionError(f"{path}: {where}: {field} {_short(value)} is not numbers"
                                  ) from None
    if not np.isfinite(out).all():
        raise ReconstructionError(f"{path}: {where}: {field} {_short(value)} is not finite")
    return out


def rotation_from_axis_angle(vector: np.ndarray) -> np.ndarray:
    """The rotation matrix of an axis-angle vector (Rodrigues; OpenSfM's ``rotation``)."""
    angle = float(np.linalg.norm(vector))
    if angle < 1e-15:
        return np.eye(3)
    k = cross_matrix(vector / angle)
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def rotation_from_quaternion(path: Path, where: str, q: np.ndarray) -> np.ndarray:
    """The rotation matrix of a quaternion (w, x, y, z), normalised (COLMAP's ``QW..QZ``)."""
    norm = float(np.linalg.norm(q))
    if norm < 1e-12:
        raise ReconstructionError(f"{path}: {where}: the quaternion is zero")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def cross_matrix(v: np.ndarray) -> np.ndarray:
    """[v]x: ``cross_matrix(v) @ u == np.cross(v, u)``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return rotation_from_axis_angle(axis / np.linalg.norm(axis) * math.pi)
    k = cross_matrix(v)
    return np.eye(3) + k + (k @ k) * ((1.0 - c) / (s * s))


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
