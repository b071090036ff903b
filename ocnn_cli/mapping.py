"""`map build`: a map from a folder of panoramas or a 360 video, through the Localizer.

A rerun adds only what the map does not hold (by sha256). ``rebuild`` builds a fresh map
beside the old one (`ocnn_cli.db.maps.staging`: a folder inside the map directory, or a
staging map in the same database), under the old map's writer lock, embeds again the
exemplars added through the API (from their kept images; it refuses, changing nothing,
where one cannot be), and swaps the new map in (`ocnn_cli.db.maps.replace`: one rename, or
one transaction) only when done: a directory itself is never renamed (it may be a mount
point), a failed or interrupted rebuild (SIGTERM included) leaves the old map and no
staging map behind, and a reader sees the old map or the new one.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ocnn_cli.db.errors import MapError
from ocnn_cli.db.maps import (
    Location,
    as_location,
    display,
    has_kept_images,
    map_exists,
    replace,
    staging,
    writer_lock,
)
from ocnn_cli.defaults import DEFAULT_EVERY
from ocnn_cli.exemplars import BuildError, BuildReport, Source
from ocnn_cli.localize import Localizer
from ocnn_cli.models.poses import Pose, read_poses
from ocnn_cli.panorama import folder_images
from ocnn_cli.sfm.poses import SfmPoses
from ocnn_cli.signals import sigterm_raises
from ocnn_cli.spelling import CLI
from ocnn_cli.video import TimedPoses, is_video, read_frames

if TYPE_CHECKING:
    from ocnn_cli.descriptors import Embedder

__all__ = ["BuildError", "BuildReport", "MapSources", "build_map", "map_sources"]


@dataclass
class MapSources:
    """What a folder or a video gives `map build`: its sources, how many (0: unknown), the
    poses file read (None: none) and that file's names that no image of the folder has."""

    items: Iterator[Source]
    total: int
    poses_file: Path | None = None
    unused_poses: list[str] = field(default_factory=list)
    # (file or name, reason) left out by a reconstruction: images without a camera, and
    # cameras without an image.
    left_out: list[tuple[str, str]] = field(default_factory=list)



def map_sources(
    source: Path,
    poses_path: Path | SfmPoses | None = None,
    every: float = DEFAULT_EVERY,
    force: bool = False,
) -> MapSources:
    """The panoramas of a folder (with its poses.csv, or a reconstruction's poses) or of a
    video (frames every ``every`` seconds, posed from a ``time_s,x,y`` CSV); with a
    reconstruction, the images without a camera and the cameras without an image are left
    out and named."""
    source = Path(source)
    if isinstance(poses_path, SfmPoses) and not source.is_dir():
        raise BuildError(f"{poses_path.path}: a reconstruction poses a folder of panoramas, "
                         f"not {source}")
    if is_video(source):
        poses = TimedPoses(poses_path) if poses_path else None
        video = str(source.resolve())
        decoded = read_frames(source, every, force, CLI)
        first = next(decoded)  # a video that cannot be used fails here, before any change

        def frames() -> Iterator[Source]:
            for frame in itertools.chain([first], decoded):
                pose = poses.at(frame.time_s, every / 2) if poses else None
                yield Source(name=frame.name, source=f"{video}@{frame.time_s:.2f}",
                             pose=pose, image=frame.image)

        return MapSources(frames(), 0, poses_path)
    if not source.is_dir():
        raise BuildError(f"{source}: not a directory or a video file")
    found = folder_images(source)
    unusable = [Source(name=p.name, source=str(p.absolute()), problem=why)
                for p, why in found.unusable]
    if isinstance(poses_path, SfmPoses):
        posed, left_out = poses_path.match(found.files)
        if not posed:
            raise BuildError(f"{source}: no image has a camera in {poses_path.path}")
        items = [Source(name=p.name, source=str(p.resolve()), pose=pose, read=p.read_bytes)
                 for p, pose in posed] + unusable
        return MapSources(iter(items), len(items), poses_path.path, left_out=left_out)
    if poses_path is None and (source / "poses.csv").exists():
        poses_path = source / "poses.csv"
    poses = read_poses(poses_path) if poses_path else {}
    named = {p.name for p in found.files} | {p.name for p, _ in found.unusable}
    items = [Source(name=p.name, source=str(p.resolve()), pose=poses.get(p.name),
                    read=p.read_bytes) for p in found.files] + unusable
    return MapSources(iter(items), len(items), poses_path,
                      [name for name in poses if name not in named])


def build_map(
    source: Path,
    map_path: Location,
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
    source, map_path = Path(source), as_location(map_path)
    found = map_sources(source, poses_path, every, force)
    sources, total = found.items, found.total
    if rebuild and map_exists(map_path):
        with sigterm_raises():
            report = _rebuild(map_path, embedder, index_type, sources, total, force, progress)
    else:
        report = _add(map_path, embedder, index_type, sources, total, force, progress)
    report.skipped[:0] = found.left_out
    report.total += len(found.left_out)
    report.poses_file, report.unused_poses = found.poses_file, found.unused_poses
    return report


def _rebuild(map_path, embedder, index_type, sources, total, force, progress) -> BuildReport:
    """The map built anew beside the old one, then swapped in (module docstring)."""
    lock = writer_lock(map_path)  # no change to the old map meanwhile: it would be lost
    try:
        with staging(map_path) as new:
            kept = _kept_sources(map_path)
            try:
                report = _add(new, embedder, index_type, sources, total, force, progress)
                if kept:  # accepted once, so not refused as not 2:1 now
                    again = _add(new, embedder, index_type, kept, len(kept), True, None)
                    _refuse_losses(map_path, kept, again.skipped)
                    report.kept = again.added + again.already
                replace(new, map_path)
            except OSError as exc:
                raise BuildError(f"{display(map_path)}: cannot rebuild the map here "
                                 f"({exc.strerror or exc}); the map is as it was") from None
    finally:
        lock.release()
    report.map_path = as_location(display(map_path))  # the map's, not the staging map's
    return report


def _kept_sources(map_path: Location) -> list[Source]:
    """The exemplars added through the API, to be embedded again from their kept images."""
    try:
        localizer = Localizer.open(map_path)
    except MapError as exc:
        if has_kept_images(map_path):
            raise BuildError(f"{exc}; so the exemplars added through the API cannot be kept: "
                             f"move {Path(map_path) / 'images'} away to rebuild without them"
                             ) from None
        return []
    with localizer:
        rows = localizer.list()
        return [Source(name=row["name"], source=row["source"], pose=_pose(row), read=read)
                for row in rows if (read := localizer.kept_image(row)) is not None]


def _pose(row: dict) -> Pose | None:
    if row.get("x") is None:
        return None
    return Pose(name=row["name"], x=row["x"], y=row["y"], z=row.get("z"),
                yaw_deg=row.get("yaw_deg"), scene=row.get("scene"), room=row.get("room"))


def _refuse_losses(map_path: Location, kept: list[Source], skipped: list[tuple[str, str]]) -> None:
    """A rebuild that cannot keep an exemplar added through the API does not happen."""
    if skipped:
        names = {source.source: source.name for source in kept}
        first = "; ".join(f"{names[source]!r}: {reason}" for source, reason in skipped[:3])
        raise BuildError(
            f"{display(map_path)}: the rebuild would lose {len(skipped)} exemplar(s) added "
            f"through the API ({first}); remove them first (ocnn map remove NAME) or keep "
            "their images; the map is as it was")


def _add(map_path, embedder, index_type, sources, total, force, progress) -> BuildReport:
    with Localizer.open(map_path, embedder, create=True, index_type=index_type,
                        spelling=CLI) as localizer:
        return localizer.add_many(sources, total, force, progress)
