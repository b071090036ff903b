"""Localizing a stream of frames: the filter (models/tracking.py) over the Localizer's answers.

Each frame is first answered alone, as any query (its shortlist is the answer's ranked
matches); the filter then takes the shortlist, the time since the last frame and any
odometry, and adds the filtered answer to it as ``Answer.filtered`` (docs/API.md). The
query is the slow part and needs no track state; the filter step is under a millisecond
and is the only part that reads and writes it, so the service can keep a track's state
in a store its worker processes share (`track_store.py`).

A map without positions, or a model without a "not in the map" rule (which calibrates the
emissions), cannot be filtered: its frames get their per-frame answer, with a note.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ocnn_cli.models.openset import TOP_K
from ocnn_cli.models.tracking import (
    Emission,
    Exemplars,
    FilterSettings,
    Observation,
    Odometry,
    TrackError,
    TrackState,
    Update,
    advance,
    emission_from_rule,
    frame_time,
)
from ocnn_cli.video import DEFAULT_EVERY, read_frames

if TYPE_CHECKING:
    from ocnn_cli.localize import Answer, ImageInput, Localizer
    from ocnn_cli.odometry import OdometryLog

NO_POSITIONS = "the map's exemplars have no positions: per-frame answers, not filtered"
NO_RULE = ("the model has no 'not in the map' rule to calibrate the filter's emissions: "
           "per-frame answers, not filtered")


@dataclass
class QueriedFrame:
    """One frame answered alone: its answer (shortlist in ``top``) and its pixel size."""

    answer: Answer
    size: tuple[int, int]
    time_s: float


class Tracking:
    """What every track over one Localizer shares: the map's exemplar table (re-read when
    the map changes) and the model's emission calibration."""

    def __init__(self, localizer: Localizer, settings: FilterSettings | None = None) -> None:
        self.localizer = localizer
        self.settings = settings or FilterSettings()
        self._lock = threading.Lock()
        self._snapshot: tuple[object, int] | None = None
        self._exemplars: Exemplars | None = None
        self._rows: dict[str, dict[str, Any]] = {}
        self._emission: Emission | None = None

    @property
    def emission(self) -> Emission | None:
        return self.current()[2]

    def exemplars(self) -> tuple[Exemplars | None, dict[str, dict[str, Any]]]:
        """The map's exemplar table (None if any exemplar lacks a position), and rows by name."""
        return self.current()[:2]

    def current(self) -> tuple[Exemplars | None, dict[str, dict[str, Any]], Emission | None]:
        """The exemplar table, rows by name and the model's emission calibration, read again
        only when the snapshot the queries search has changed (no database read a frame)."""
        with self._lock:
            if self.localizer.snapshot() != self._snapshot:
                rows = self.localizer.list()
                self._rows = {row["name"]: row for row in rows}
                positioned = rows and all(r.get("x") is not None for r in rows)
                self._exemplars = Exemplars(
                    np.array([r["name"] for r in rows]),
                    np.array([[r["x"], r["y"]] for r in rows], np.float64),
                    np.array([np.nan if r.get("yaw_deg") is None else r["yaw_deg"]
                              for r in rows], np.float64),
                ) if positioned else None
                self._emission = emission_from_rule(self.localizer.embedder.openset)
                self._snapshot = self.localizer.snapshot()  # the one `list` read
            return self._exemplars, self._rows, self._emission

    def note(self) -> str | None:
        """Why this map and model answer per frame instead of filtered, or None."""
        return _why_not(self.emission, self.exemplars()[0])

    def frame(self, image: ImageInput, time_s: float, name: str | None = None,
              force: bool = False) -> QueriedFrame:
        """The query half of a frame: its answer alone, with a shortlist the filter reads."""
        time_s = frame_time(time_s)  # before the query's cost
        label = name or f"frame@{time_s:g}"
        pixels = self.localizer._pixels(image, label, force,
                                        self.localizer.embedder.input_size)
        result = self.localizer.query(pixels, TOP_K, name=label)
        result.time_s = float(time_s)
        return QueriedFrame(result, pixels.shape[:2], float(time_s))

    def step(self, state: TrackState, frame: QueriedFrame, odometry: Odometry | None,
             top_k: int) -> Answer:
        """The filter half: ``frame`` taken into ``state`` (changed in place); the answer
        trimmed to ``top_k`` with its ``filtered`` fields. TrackError for a bad stream."""
        result = frame.answer
        exemplars, rows, emission = self.current()
        note = _why_not(emission, exemplars)
        if note is not None:
            update = None
            state.admit(frame.time_s, frame.size, self.settings.max_gap_s)
        else:
            top = result.top
            rotations = [np.nan if m.rotation_deg is None else m.rotation_deg for m in top]
            observation = Observation(np.array([m.name for m in top]),
                                      np.array([m.feature_distance for m in top]),
                                      np.array(rotations, np.float64),
                                      np.nan if result.confidence is None
                                      else float(result.confidence))
            update = advance(state, exemplars, observation, frame.time_s, frame.size,
                             odometry, emission, self.settings)
        result.top = result.top[:top_k]
        result.filtered = filtered_fields(result, update, rows, note)
        return result


def _why_not(emission: Emission | None, exemplars: Exemplars | None) -> str | None:
    return NO_RULE if emission is None else NO_POSITIONS if exemplars is None else None


def _place(name: str, rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    row = rows.get(name, {})
    x = row.get("x")
    return {"exemplar": name, "scene": row.get("scene"), "room": row.get("room"),
            "position": None if x is None else [x, row["y"]]}


def filtered_fields(result: Answer, update: Update | None, rows: dict[str, dict[str, Any]],
                    note: str | None) -> dict[str, Any]:
    """The ``filtered`` object of a tracked answer (docs/API.md)."""
    if update is None:  # per-frame, with the note saying why
        best = result.best
        return {**_place(best.name, rows), "rotation_deg": best.rotation_deg,
                "in_map": result.in_map, "confidence": result.confidence, "p_off": None,
                "reset": None, "note": note, "smoothed": None}
    step, estimate = update.step, update.filtered
    i = estimate.index
    name = str(step.names[i])
    yaw = rows.get(name, {}).get("yaw_deg")
    rotation = step.rotation[i]
    if yaw is not None and not np.isnan(step.heading[i]):
        rotation = (yaw - step.heading[i]) % 360.0
    smoothed = None
    if update.smoothed is not None:
        past = update.smoothed_step
        smoothed = {"time_s": round(past.time_s, 3),
                    **_place(str(past.names[update.smoothed.index]), rows),
                    "in_map": update.smoothed.in_map,
                    "confidence": round(update.smoothed.confidence, 4)}
    return {**_place(name, rows),
            "rotation_deg": None if np.isnan(rotation) else round(float(rotation), 2),
            "in_map": estimate.in_map, "confidence": round(estimate.confidence, 4),
            "p_off": round(estimate.p_off, 4), "reset": update.reset, "note": None,
            "smoothed": smoothed}


class Tracker:
    """One stream's filter over a Localizer (`Localizer.track()`):

    >>> tracker = loc.track()
    >>> answer = tracker.update(image, time_s=0.2, odometry=Odometry(0.1, 0.0, 2.0))
    >>> answer.filtered["exemplar"], answer.filtered["confidence"]

    Frames must come in time order and keep one size (TrackError otherwise); a gap over
    the settings' ``max_gap_s`` restarts the filter (``filtered["reset"] == "gap"``).
    """

    def __init__(self, tracking: Tracking, top_k: int = 5, force: bool = False) -> None:
        self.tracking = tracking
        self.top_k, self.force = top_k, force
        self.state = TrackState()
        self.note = tracking.note()

    def update(self, image: ImageInput, time_s: float, odometry: Odometry | None = None,
               name: str | None = None) -> Answer:
        """Localize one frame taken at ``time_s`` seconds, moved by ``odometry`` since the
        last frame (None: unknown)."""
        frame = self.tracking.frame(image, time_s, name, self.force)
        return self.tracking.step(self.state, frame, odometry, self.top_k)


def track_video(localizer: Localizer, path: str | os.PathLike, every: float = DEFAULT_EVERY,
                top_k: int = 5, force: bool = False,
                odometry: OdometryLog | None = None) -> Iterator[Answer]:
    """One tracked answer for each frame sampled every ``every`` seconds, the odometry (when
    given) composed between consecutive frames."""
    tracker = localizer.track(top_k=top_k, force=force)
    last: float | None = None
    for frame in read_frames(path, every, force):
        moved = None if odometry is None or last is None else odometry.between(
            last, frame.time_s)
        last = frame.time_s
        yield tracker.update(frame.image, frame.time_s, moved, name=frame.name)


def track_files(paths: list[Path], map_path: Path, top_k: int = 5, force: bool = False,
                every: float = DEFAULT_EVERY, odometry: Path | None = None) -> Iterator[Any]:
    """`ocnn query --sequence`: each video is one track; a bad video yields its error and
    the rest go on. Images (which carry no time) are refused up front."""
    from ocnn_cli.localize import Localizer
    from ocnn_cli.models.images import PanoramaError
    from ocnn_cli.odometry import OdometryLog
    from ocnn_cli.video import is_video

    stills = [p for p in paths if not is_video(p)]
    if stills:
        raise TrackError(f"{stills[0]}: --sequence takes videos (a frame needs its time); "
                         "query images without --sequence")
    log = None if odometry is None else OdometryLog(odometry)
    with Localizer.open(map_path) as localizer:
        for path in paths:
            try:
                yield from track_video(localizer, path, every, top_k, force, log)
            except PanoramaError as exc:
                yield exc
