"""Equirectangular 360 video as a source of panoramas: frames sampled every N seconds.

A frame is named by its video and time (``walk.mp4@12.40``); a poses CSV
``time_s,x,y[,yaw_deg,room]`` gives each sampled frame the pose nearest its time, within half
a sampling step. OpenCV decodes the video (whatever its FFmpeg build reads: MP4/H.264, ...).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ocnn_cli.defaults import DEFAULT_EVERY
from ocnn_cli.models.images import ASPECT_TOLERANCE, MAX_PIXELS, PanoramaError
from ocnn_cli.models.poses import Pose, PosesError, parse_number, read_pose_lines
from ocnn_cli.panorama import VIDEO_SUFFIXES
from ocnn_cli.spelling import PYTHON, Spelling

# FFmpeg's own log lines ("moov atom not found") would follow our one-line error: quiet them.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")



class VideoError(PanoramaError):
    """A video that cannot be used; one line naming the file and the problem."""


@dataclass(frozen=True)
class Frame:
    time_s: float
    name: str  # ``<video file name>@<time_s, 2 decimals>``
    image: np.ndarray  # RGB uint8 (H, W, 3)


def is_video(path: str | Path) -> bool:
    """Whether ``path`` names a video file (by its suffix)."""
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def frame_name(path: str | Path, time_s: float) -> str:
    return f"{Path(path).name}@{time_s:.2f}"


def read_frames(path: str | Path, every: float = DEFAULT_EVERY, force: bool = False,
                spelling: Spelling = PYTHON) -> Iterator[Frame]:
    """The frames nearest t = 0, every, 2 every, ... (RGB), refused unless 2:1 (or ``force``).

    Raises `VideoError` before the first frame when the file is missing, cannot be decoded,
    or is not an equirectangular video.
    """
    path = Path(path)
    if not every > 0:
        raise VideoError(f"{path}: {spelling.every} must be a positive number of seconds, "
                         f"not {every}")
    if not path.is_file():
        raise VideoError(f"{path}: no such video file")
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise VideoError(f"{path}: cannot be decoded as a video")
        fps = capture.get(cv2.CAP_PROP_FPS)
        width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if not (fps > 0 and math.isfinite(fps)) or min(width, height) <= 0:
            raise VideoError(f"{path}: cannot be decoded as a video (no frame rate or size)")
        if width * height > MAX_PIXELS:
            raise VideoError(f"{path}: {width}x{height} frames are too large")
        if abs(width / height - 2.0) / 2.0 > ASPECT_TOLERANCE and not force:
            raise VideoError(f"{path}: {width}x{height} frames (ratio {width / height:.2f}) are "
                             f"not equirectangular 2:1; pass {spelling.force} to resize them "
                             "anyway")
        yield from _sample(capture, path, fps, every)
    finally:
        capture.release()


def _sample(capture: cv2.VideoCapture, path: Path, fps: float, every: float) -> Iterator[Frame]:
    step = every * fps  # frames between samples
    next_index, index, decoded = 0.0, 0, 0
    while capture.grab():
        if index + 0.5 >= next_index:  # the frame nearest the sampling time
            ok, bgr = capture.retrieve()
            if not ok:
                raise VideoError(f"{path}: frame {index} cannot be decoded")
            time_s = index / fps
            yield Frame(time_s, frame_name(path, time_s), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            decoded += 1
            next_index += step
        index += 1
    if decoded == 0:
        raise VideoError(f"{path}: cannot be decoded as a video (no frames)")


class TimedPoses:
    """Poses by time from a CSV ``time_s,x,y[,yaw_deg,room]``; `at` finds the nearest."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        times, poses = [], []
        for line, row in read_pose_lines(self.path, required=("time_s", "x", "y")):
            time_s, x, y, yaw = (
                parse_number(self.path, line, row, column, column != "yaw_deg")
                for column in ("time_s", "x", "y", "yaw_deg")
            )
            times.append(time_s)
            poses.append(Pose(name="", x=x, y=y, yaw_deg=yaw,
                              room=(row.get("room") or "").strip() or None))
        order = np.argsort(times, kind="stable")
        self.times = np.asarray(times, dtype=np.float64)[order]
        self.poses = [poses[i] for i in order]
        if len(self.times) > 1 and (np.diff(self.times) == 0).any():
            raise PosesError(f"{self.path}: two rows have the same time_s")

    def at(self, time_s: float, tolerance: float) -> Pose | None:
        """The pose whose time is nearest ``time_s``, if within ``tolerance`` seconds."""
        if not len(self.times):
            return None
        i = int(np.searchsorted(self.times, time_s))
        near = [j for j in (i - 1, i) if 0 <= j < len(self.times)]
        best = min(near, key=lambda j: abs(self.times[j] - time_s))
        return self.poses[best] if abs(self.times[best] - time_s) <= tolerance else None
