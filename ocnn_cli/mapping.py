"""`map build`: a map from a folder of panoramas or a 360 video, through the Localizer.

A rerun adds only what the map does not hold (by sha256). ``rebuild`` builds a fresh map in
a folder inside the map directory, under the old map's writer lock, embeds again the
exemplars added through the API (from their kept images; it refuses, changing nothing,
where one cannot be), and swaps the new map's files in (`replace_map`) only when done: the
directory itself is never renamed (it may be a mount point), a failed or interrupted
rebuild (SIGTERM included) leaves the old map and no folder behind, and a reader sees the
old map or the new one.
"""

from __future__ import annotations

import itertools
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from ocnn_cli.db.errors import MapError
from ocnn_cli.db.lock import WriterLock
from ocnn_cli.db.store import DB_NAME, replace_map
from ocnn_cli.defaults import DEFAULT_EVERY
from ocnn_cli.exemplars import BuildError, BuildReport, Source
from ocnn_cli.localize import KEPT_IMAGES, Localizer
from ocnn_cli.models.poses import Pose, read_poses
from ocnn_cli.panorama import list_images
from ocnn_cli.sfm.poses import SfmPoses
from ocnn_cli.video import TimedPoses, is_video, read_frames

if TYPE_CHECKING:
    from ocnn_cli.descriptors import Embedder

__all__ = ["BuildError", "BuildReport", "build_map", "map_sources"]

STAGING_PREFIX = ".rebuild-"  # the new map's folder inside the map directory, while built


def map_sources(
    source: Path,
    poses_path: Path | SfmPoses | None = None,
    every: float = DEFAULT_EVERY,
    force: bool = False,
) -> tuple[Iterator[Source], int, list[tuple[str, str]]]:
    """The panoramas of a folder (with its poses.csv, or a reconstruction's poses) or of a
    video (frames every ``every`` seconds, posed from a ``time_s,x,y`` CSV), how many there
    are (0: unknown), and the (file or name, reason) of those left out: with a
    reconstruction, the images without a camera and the cameras without an image."""
    source = Path(source)
    if isinstance(poses_path, SfmPoses) and not source.is_dir():
        raise BuildError(f"{poses_path.path}: a reconstruction poses a folder of panoramas, "
                         f"not {source}")
    if is_video(source):
        poses = TimedPoses(poses_path) if poses_path else None
        video = str(source.resolve())
        decoded = read_frames(source, every, force)
        first = next(decoded)  # a video that cannot be used fails here, before any change

        def frames() -> Iterator[Source]:
            for frame in itertools.chain([first], decoded):
                pose = poses.at(frame.time_s, every / 2) if poses else None
                yield Source(name=frame.name, source=f"{video}@{frame.time_s:.2f}",
                             pose=pose, image=frame.image)

        return frames(), 0, []
    if not source.is_dir():
        raise BuildError(f"{source}: not a directory or a video file")
    files = list_images(source)
    if not files:
        raise BuildError(f"{source}: no JPEG or PNG images")
    if isinstance(poses_path, SfmPoses):
        posed, skipped = poses_path.match(files)
        if not posed:
            raise BuildError(f"{source}: no image has a camera in {poses_path.path}")
    else:
        if poses_path is None and (source / "poses.csv").exists():
            poses_path = source / "poses.csv"
        poses = read_poses(poses_path) if poses_path else {}
        posed, skipped = [(p, poses.get(p.name)) for p in files], []
    return (
        (Source(name=p.name, source=str(p.resolve()), pose=pose, read=p.read_bytes)
         for p, pose in posed),
        len(posed),
        skipped,
    )


def build_map(
    source: Path,
    map_path: Path,
    embedder: Embedder,
    poses_path: Path | SfmPoses | None = None,
    index_type: str = "flat",
    rebuild: bool = False,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
    every: float = DEFAULT_EVERY,
) -> BuildReport:
    """Embed every panorama of ``source`` (a folder or a video) into the map at ``map_path``
    (created if missing) with ``embedder``; ``poses_path`` is a poses CSV or the poses of a
    reconstruction (`ocnn_cli.sfm.poses.read_reconstruction`); see the module docstring."""
    source, map_path = Path(source), Path(map_path)
    sources, total, left_out = map_sources(source, poses_path, every, force)
    if rebuild and (map_path / DB_NAME).exists():
        with _terminate_raises():
            report = _rebuild(map_path, embedder, index_type, sources, total, force, progress)
    else:
        report = _add(map_path, embedder, index_type, sources, total, force, progress)
    report.skipped[:0] = left_out
    report.total += len(left_out)
    return report


def _rebuild(map_path, embedder, index_type, sources, total, force, progress) -> BuildReport:
    """The map built anew in a folder inside it, then swapped in (module docstring)."""
    lock = WriterLock(map_path)  # no change to the old map meanwhile: it would be lost
    try:
        for stale in map_path.glob(f"{STAGING_PREFIX}*"):  # left by a killed rebuild
            shutil.rmtree(stale, ignore_errors=True)
        kept = _kept_sources(map_path)
        try:
            staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=map_path))
        except OSError as exc:
            raise BuildError(f"{map_path}: cannot rebuild the map here ({exc.strerror})") from None
        try:
            report = _add(staging, embedder, index_type, sources, total, force, progress)
            if kept:  # accepted once, so not refused as not 2:1 now
                again = _add(staging, embedder, index_type, kept, len(kept), True, None)
                _refuse_losses(map_path, kept, again.skipped)
                report.kept = again.added + again.already
            replace_map(staging, map_path)
        except OSError as exc:
            raise BuildError(f"{map_path}: cannot rebuild the map here "
                             f"({exc.strerror or exc}); the map is as it was") from None
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    finally:
        lock.release()
    report.map_path = map_path
    return report


def _kept_sources(map_path: Path) -> list[Source]:
    """The exemplars added through the API, to be embedded again from their kept images."""
    try:
        localizer = Localizer.open(map_path)
    except MapError as exc:
        folder = map_path / KEPT_IMAGES
        if folder.is_dir() and any(folder.iterdir()):
            raise BuildError(f"{exc}; so the exemplars added through the API cannot be kept: "
                             f"move {folder} away to rebuild without them") from None
        return []
    with localizer:
        rows = localizer.list()
        return [Source(name=row["name"], source=row["source"], pose=_pose(row),
                       read=image.read_bytes)
                for row in rows if (image := localizer.kept_image(row)) is not None]


def _pose(row: dict) -> Pose | None:
    if row.get("x") is None:
        return None
    return Pose(name=row["name"], x=row["x"], y=row["y"], z=row.get("z"),
                yaw_deg=row.get("yaw_deg"), scene=row.get("scene"), room=row.get("room"))


def _refuse_losses(map_path: Path, kept: list[Source], skipped: list[tuple[str, str]]) -> None:
    """A rebuild that cannot keep an exemplar added through the API does not happen."""
    if skipped:
        names = {source.source: source.name for source in kept}
        first = "; ".join(f"{names[source]!r}: {reason}" for source, reason in skipped[:3])
        raise BuildError(
            f"{map_path}: the rebuild would lose {len(skipped)} exemplar(s) added through the "
            f"API ({first}); remove them first (ocnn map remove NAME) or keep their images; "
            "the map is as it was")


@contextmanager
def _terminate_raises() -> Iterator[None]:
    """SIGTERM raises SystemExit (exit status 143) in the block, once, so that its cleanups
    run; a second SIGTERM during them is ignored. Only in the main thread (Python's rule)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = False

    def stop(signum: int, frame: object) -> None:
        nonlocal fired
        if not fired:
            fired = True
            raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _add(map_path, embedder, index_type, sources, total, force, progress) -> BuildReport:
    with Localizer.open(map_path, embedder, create=True, index_type=index_type) as localizer:
        return localizer.add_many(sources, total, force, progress)
