"""Reading and validating panoramas, resizing, rolling by a yaw, and cutting NFoV views.

Geometry follows docs/CONVENTIONS.md: column ``c`` looks at heading ``yaw + c * 360 / W``,
row ``r`` at elevation ``90 - (r + 0.5) * 180 / H``.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from ocnn_cli.spelling import PYTHON, Spelling

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv", ".avi", ".webm")  # what OpenCV reads as video
MAX_PIXELS = 100_000_000  # refuse by header before decoding: ~300 MB of RGB
MIN_SIDE = 8
ASPECT_TOLERANCE = 0.01
NFOV_YAWS = (0.0, 90.0, 180.0, 270.0)
REDUCED_JPEG = (
    (8, cv2.IMREAD_REDUCED_COLOR_8),
    (4, cv2.IMREAD_REDUCED_COLOR_4),
    (2, cv2.IMREAD_REDUCED_COLOR_2),
)


class PanoramaError(ValueError):
    """A user's image that cannot be used; the message is one line naming the file."""


def _sniff_format(data: bytes) -> str | None:
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"\xff\xd8"):
        return "jpeg"
    return None


def read_image(
    path: str | Path, max_pixels: int = MAX_PIXELS, at_least: tuple[int, int] | None = None
) -> np.ndarray:
    """Read an 8-bit JPEG or PNG as RGB uint8 (H, W, 3); grayscale becomes 3 channels.

    The size is checked from the header before decoding, so a huge image is refused without
    exhausting memory; truncated and corrupt files are refused rather than half-decoded.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise PanoramaError(f"{path}: is a directory, not an image") from None
    except OSError as exc:
        raise PanoramaError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return decode_image(data, str(path), max_pixels, at_least)


def image_header(data: bytes, name: str, max_pixels: int = MAX_PIXELS) -> tuple[str, int, int]:
    """(format, width, height) of JPEG/PNG bytes, checked without decoding the pixels."""
    fmt = _sniff_format(data)
    if fmt is None:
        raise PanoramaError(f"{name}: not a JPEG or PNG image")
    try:
        with Image.open(io.BytesIO(data)) as header:
            width, height = header.size
            mode = header.mode
    except Image.DecompressionBombError:
        raise PanoramaError(f"{name}: too large to decode safely") from None
    except Exception:  # PIL raises many types for garbage headers
        raise PanoramaError(f"{name}: corrupt {fmt.upper()} header") from None
    if width * height > max_pixels:
        raise PanoramaError(
            f"{name}: {width}x{height} is too large ({width * height / 1e6:.0f} MP, "
            f"limit {max_pixels / 1e6:.0f} MP)"
        )
    if min(width, height) < MIN_SIDE:
        raise PanoramaError(f"{name}: {width}x{height} is too small to be a panorama")
    if mode in ("I;16", "I;16B", "I;16L", "I", "F") or mode.startswith("I;16"):
        raise PanoramaError(f"{name}: {mode} is not 8-bit; convert it to 8-bit RGB first")
    if fmt == "jpeg" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise PanoramaError(f"{name}: truncated JPEG (no end-of-image marker)")
    if fmt == "png" and b"IEND" not in data[-32:]:
        raise PanoramaError(f"{name}: truncated PNG (no IEND chunk)")
    return fmt, width, height


def decode_image(
    data: bytes,
    name: str,
    max_pixels: int = MAX_PIXELS,
    at_least: tuple[int, int] | None = None,
) -> np.ndarray:
    """Decode image bytes (see `read_image`); ``name`` is used in error messages.

    With ``at_least`` = (H, W), a JPEG at least twice that size in both sides is decoded at
    1/2, 1/4 or 1/8 scale (libjpeg's DCT scaling, several times faster than a full decode
    and a resize), never below (H, W): a 1920x960 query for a 128x256 model decodes at 1/4.
    """
    fmt, width, height = image_header(data, name, max_pixels)
    flags = cv2.IMREAD_UNCHANGED
    if fmt == "jpeg" and at_least is not None:
        for factor, reduced in REDUCED_JPEG:
            if height // factor >= at_least[0] and width // factor >= at_least[1]:
                flags = reduced
                break
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if decoded is None:
        raise PanoramaError(f"{name}: corrupt {fmt.upper()} data")
    if decoded.dtype != np.uint8:
        raise PanoramaError(f"{name}: {decoded.dtype} pixels are not 8-bit")
    if decoded.ndim == 2:
        return cv2.cvtColor(decoded, cv2.COLOR_GRAY2RGB)
    if decoded.shape[2] == 4:
        return cv2.cvtColor(decoded, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)


def check_equirectangular(image: np.ndarray, name: str, force: bool = False,
                          spelling: Spelling = PYTHON) -> None:
    """Refuse an image that is not 2:1 (within 1%) unless ``force`` (named as ``spelling``
    spells it)."""
    height, width = image.shape[:2]
    ratio = width / height
    if abs(ratio - 2.0) / 2.0 > ASPECT_TOLERANCE and not force:
        raise PanoramaError(
            f"{name}: {width}x{height} (ratio {ratio:.2f}) is not an equirectangular 2:1 "
            f"panorama; pass {spelling.force} to resize it anyway"
        )


def load_panorama(path: str | Path, force: bool = False) -> np.ndarray:
    """Read an image and check it is an equirectangular panorama."""
    image = read_image(path)
    check_equirectangular(image, str(path), force)
    return image


def resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize to ``size`` = (H, W): area averaging when shrinking, bilinear when growing."""
    height, width = size
    if image.shape[:2] == (height, width):
        return image
    shrinking = width < image.shape[1]
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interpolation)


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
