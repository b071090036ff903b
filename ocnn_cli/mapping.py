"""`map build`: a map from a folder of panoramas or a 360 video, through the Localizer.

A rerun adds only what the map does not hold (by sha256). ``rebuild`` builds a fresh map
beside the old one and swaps it in only when done, so a failed rebuild leaves the old map.
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from ocnn_cli.defaults import DEFAULT_EVERY
from ocnn_cli.exemplars import BuildError, BuildReport, Source
from ocnn_cli.localize import Localizer
from ocnn_cli.models.poses import read_poses
from ocnn_cli.panorama import list_images
from ocnn_cli.video import TimedPoses, is_video, read_frames

if TYPE_CHECKING:
    from ocnn_cli.descriptors import Embedder

__all__ = ["BuildError", "BuildReport", "build_map", "map_sources"]


def map_sources(
    source: Path,
    poses_path: Path | None = None,
    every: float = DEFAULT_EVERY,
    force: bool = False,
) -> tuple[Iterator[Source], int]:
    """The panoramas of a folder (with its poses.csv) or of a video (frames every ``every``
    seconds, posed from a ``time_s,x,y`` CSV), and how many there are (0: unknown)."""
    source = Path(source)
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

        return frames(), 0
    if not source.is_dir():
        raise BuildError(f"{source}: not a directory or a video file")
    files = list_images(source)
    if not files:
        raise BuildError(f"{source}: no JPEG or PNG images")
    if poses_path is None and (source / "poses.csv").exists():
        poses_path = source / "poses.csv"
    poses = read_poses(poses_path) if poses_path else {}
    return (
        (Source(name=p.name, source=str(p.resolve()), pose=poses.get(p.name), read=p.read_bytes)
         for p in files),
        len(files),
    )


def build_map(
    source: Path,
    map_path: Path,
    embedder: Embedder,
    poses_path: Path | None = None,
    index_type: str = "flat",
    rebuild: bool = False,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
    every: float = DEFAULT_EVERY,
) -> BuildReport:
    """Embed every panorama of ``source`` (a folder or a video) into the map at ``map_path``
    (created if missing) with ``embedder``; see the module docstring."""
    source, map_path = Path(source), Path(map_path)
    sources, total = map_sources(source, poses_path, every, force)
    if rebuild and map_path.exists():
        staging = Path(tempfile.mkdtemp(prefix=f".{map_path.name}.rebuild-", dir=map_path.parent))
        try:
            report = _add(staging, embedder, index_type, sources, total, force, progress)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        old = map_path.with_name(f".{map_path.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        map_path.rename(old)
        staging.rename(map_path)
        shutil.rmtree(old, ignore_errors=True)
        report.map_path = map_path
        return report
    return _add(map_path, embedder, index_type, sources, total, force, progress)


def _add(map_path, embedder, index_type, sources, total, force, progress) -> BuildReport:
    with Localizer.open(map_path, embedder, create=True, index_type=index_type) as localizer:
        return localizer.add_many(sources, total, force, progress)
