"""Reading and validating images, and resizing them: the one reader of panoramas for the
product (queries, maps), the benchmark and training alike.

It knows arrays and files only (no map, no network), so `models/` uses it too.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

MAX_PIXELS = 100_000_000  # refuse by header before decoding: ~300 MB of RGB
MIN_SIDE = 8
ASPECT_TOLERANCE = 0.01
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
                          force_hint: str = "force=True") -> None:
    """Refuse an image that is not 2:1 (within 1%) unless ``force``; the message tells to
    pass ``force_hint`` (the caller's spelling: `--force`, `force=true`, ...)."""
    height, width = image.shape[:2]
    ratio = width / height
    if abs(ratio - 2.0) / 2.0 > ASPECT_TOLERANCE and not force:
        raise PanoramaError(
            f"{name}: {width}x{height} (ratio {ratio:.2f}) is not an equirectangular 2:1 "
            f"panorama; pass {force_hint} to resize it anyway"
        )


def load_panorama(path: str | Path, force: bool = False,
                  at_least: tuple[int, int] | None = None,
                  force_hint: str = "force=True") -> np.ndarray:
    """Read a panorama file (see `read_image`, and ``at_least`` in `decode_image`) and check
    that it is equirectangular (`check_equirectangular`)."""
    image = read_image(path, at_least=at_least)
    check_equirectangular(image, str(path), force, force_hint)
    return image


def resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize to ``size`` = (H, W): area averaging when shrinking, bilinear when growing."""
    height, width = size
    if image.shape[:2] == (height, width):
        return image
    shrinking = width < image.shape[1]
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interpolation)
