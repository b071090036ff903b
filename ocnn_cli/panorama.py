"""Panorama geometry: rolling by a yaw and cutting NFoV views; listing a folder's images.
(Reading, validating and resizing them: `ocnn_cli/models/images.py`.)

Geometry follows docs/CONVENTIONS.md: column ``c`` looks at heading ``yaw + c * 360 / W``,
row ``r`` at elevation ``90 - (r + 0.5) * 180 / H``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ocnn_cli.models.images import PanoramaError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv", ".avi", ".webm")  # what OpenCV reads as video
NFOV_YAWS = (0.0, 90.0, 180.0, 270.0)


def roll_yaw(image: np.ndarray, yaw_deg: float) -> np.ndarray:
    """The panorama a camera turned right by ``yaw_deg`` would see (same position).

    Whole-column yaws are an exact ``np.roll``; others interpolate linearly, wrapping around.
    """
    width = image.shape[1]
    shift = (yaw_deg / 360.0 * width) % width
    if abs(shift - round(shift)) < 1e-6:
        return np.roll(image, -int(round(shift)) % width, axis=1)
    height = image.shape[0]
    map_x = (np.arange(width, dtype=np.float32) + np.float32(shift)) % width
    map_x = np.broadcast_to(map_x, (height, width)).copy()
    map_y = np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], (height, width)).copy()
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def nfov_maps(pano_size: tuple[int, int], size: int, yaw_deg: float) -> tuple[np.ndarray, ...]:
    """cv2.remap maps that cut a 90-degree pinhole view at ``yaw_deg`` out of a panorama."""
    height, width = pano_size
    centres = (np.arange(size, dtype=np.float64) + 0.5 - size / 2.0) / (size / 2.0)
    right, down = np.meshgrid(centres, centres)
    heading = np.degrees(np.arctan2(right, 1.0)) + yaw_deg
    elevation = np.degrees(np.arctan2(-down, np.sqrt(right**2 + 1.0)))
    map_x = (heading / 360.0 * width) % width
    map_y = (90.0 - elevation) / 180.0 * height - 0.5
    return map_x.astype(np.float32), map_y.astype(np.float32)


def nfov_views(
    pano: np.ndarray, size: int = 256, yaws: tuple[float, ...] = NFOV_YAWS
) -> np.ndarray:
    """The four side faces of the cube map (90-degree views at yaw 0/90/180/270), (4, S, S, 3)."""
    views = []
    for yaw in yaws:
        map_x, map_y = nfov_maps(pano.shape[:2], size, yaw)
        views.append(
            cv2.remap(pano, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        )
    return np.stack(views)


@dataclass
class FolderImages:
    """A folder's panoramas: the JPEG/PNG files directly in it, sorted by name, and the
    entries named like images that are not regular files (a broken symbolic link, a FIFO),
    with the reason, which are never opened (reading a FIFO would wait forever)."""

    files: list[Path]
    unusable: list[tuple[Path, str]]


def folder_images(directory: str | Path) -> FolderImages:
    """The panoramas of ``directory`` (see `FolderImages`); PanoramaError if it has none."""
    directory = Path(directory)
    files, unusable, videos = [], [], []
    for entry in sorted(directory.iterdir()):
        suffix = entry.suffix.lower()
        if suffix in VIDEO_SUFFIXES:
            videos.append(entry.name)
        if suffix not in IMAGE_SUFFIXES or entry.is_dir():
            continue
        if entry.is_file():
            files.append(entry)
        elif entry.is_symlink() and not entry.exists():
            unusable.append((entry, "broken symbolic link"))
        else:
            unusable.append((entry, "not a regular file"))
    if not files:
        found = [f"{len(unusable)} unusable ({unusable[0][1]}, ...)"] if unusable else []
        if videos:
            found.append(f"video(s) {', '.join(videos[:3])}: give a video as a file, not "
                         "in a folder")
        raise PanoramaError(f"{directory}: no JPEG or PNG images"
                            + (f" ({'; '.join(found)})" if found else ""))
    return FolderImages(files, unusable)
