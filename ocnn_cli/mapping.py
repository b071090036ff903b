"""`map build`: a map from a folder of panoramas or a 360 video, through the Localizer.

A rerun adds only what the map does not hold (by sha256). ``rebuild`` builds a fresh map
beside the old one and swaps it in only when done, so a failed rebuild leaves the old map.
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ocnn_cli.defaults import DEFAULT_EVERY
from ocnn_cli.exemplars import BuildError, BuildReport, Source
from ocnn_cli.localize import Localizer
from ocnn_cli.models.poses import read_poses
from ocnn_cli.panorama import folder_images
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


def map_sources(
    source: Path,
    poses_path: Path | None = None,
    every: float = DEFAULT_EVERY,
    force: bool = False,
) -> MapSources:
    """The panoramas of a folder (with its poses.csv) or of a video (frames every ``every``
    seconds, posed from a ``time_s,x,y`` CSV)."""
    source = Path(source)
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
    if poses_path is None and (source / "poses.csv").exists():
        poses_path = source / "poses.csv"
    poses = read_poses(poses_path) if poses_path else {}
    named = {p.name for p in found.files} | {p.name for p, _ in found.unusable}
    items = [Source(name=p.name, source=str(p.resolve()), pose=poses.get(p.name),
                    read=p.read_bytes) for p in found.files]
    items += [Source(name=p.name, source=str(p.absolute()), problem=why)
              for p, why in found.unusable]
    return MapSources(iter(items), len(items), poses_path,
                      [name for name in poses if name not in named])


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
    found = map_sources(source, poses_path, every, force)
    sources, total = found.items, found.total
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
    else:
        report = _add(map_path, embedder, index_type, sources, total, force, progress)
    report.poses_file, report.unused_poses = found.poses_file, found.unused_poses
    return report


def _add(map_path, embedder, index_type, sources, total, force, progress) -> BuildReport:
    with Localizer.open(map_path, embedder, create=True, index_type=index_type,
                        spelling=CLI) as localizer:
        return localizer.add_many(sources, total, force, progress)
