"""Building a map from a folder of panoramas: validate, embed in batches, add atomically.

Each batch is one atomic `MapStore.add`, so a build killed halfway leaves a valid map holding
the batches before the kill; a rerun skips what is there (by sha256) and adds the rest.
"""

from __future__ import annotations

import hashlib
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from db.store import MapStore
from models.poses import Pose, read_poses
from ocnn_cli.descriptors import Embedder
from ocnn_cli.panorama import PanoramaError, check_equirectangular, decode_image, list_images

BATCH = 32


class BuildError(ValueError):
    """The build as a whole cannot start (no images, bad poses, wrong model); nothing changed."""


@dataclass
class BuildReport:
    map_path: Path
    added: list[str] = field(default_factory=list)
    already: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file, reason)
    total: int = 0


def map_meta(embedder: Embedder) -> dict:
    """What the map records about the model that made its descriptors."""
    return {
        "model": embedder.name,
        "model_source": embedder.source,
        "model_sha256": embedder.sha256,
        "variant": embedder.meta.get("variant", embedder.name),
        "input_size": list(embedder.input_size),
        "w": embedder.w,
        "d": embedder.d,
        "roll": embedder.roll,
    }


def check_model(store: MapStore, embedder: Embedder, map_path: Path) -> None:
    """Refuse a map that was built with another model: its descriptors are not comparable."""
    built_with = store.meta.get("model_sha256")
    if built_with != embedder.sha256:
        raise BuildError(
            f"{map_path}: built with model {store.meta.get('model')!r} "
            f"({str(built_with)[:12]}), not {embedder.name!r} ({embedder.sha256[:12]}); "
            "use that model or --rebuild"
        )


def build_map(
    directory: Path,
    map_path: Path,
    embedder: Embedder,
    poses_path: Path | None = None,
    index_type: str = "flat",
    rebuild: bool = False,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> BuildReport:
    """Embed every JPEG/PNG in ``directory`` into the map at ``map_path`` (created if missing).

    ``--rebuild`` builds a fresh map beside the old one and swaps it in only when done, so a
    failed rebuild leaves the old map as it was.
    """
    directory, map_path = Path(directory), Path(map_path)
    if not directory.is_dir():
        raise BuildError(f"{directory}: not a directory")
    files = list_images(directory)
    if not files:
        raise BuildError(f"{directory}: no JPEG or PNG images")
    poses_path = poses_path or (directory / "poses.csv" if (directory / "poses.csv").exists()
                                else None)
    poses = read_poses(poses_path) if poses_path else {}
    if rebuild and map_path.exists():
        staging = Path(tempfile.mkdtemp(prefix=f".{map_path.name}.rebuild-", dir=map_path.parent))
        report = _build_into(staging, files, embedder, poses, index_type, force, progress, True)
        old = map_path.with_name(f".{map_path.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        map_path.rename(old)
        staging.rename(map_path)
        shutil.rmtree(old, ignore_errors=True)
        report.map_path = map_path
        return report
    return _build_into(map_path, files, embedder, poses, index_type, force, progress,
                       not map_path.exists())


def _build_into(
    map_path: Path,
    files: list[Path],
    embedder: Embedder,
    poses: dict[str, Pose],
    index_type: str,
    force: bool,
    progress: Callable[[int, int], None] | None,
    create: bool,
) -> BuildReport:
    if create:
        store = MapStore.create(map_path, map_meta(embedder), dim=embedder.dim,
                                index_type=index_type, exist_ok=True)
    else:
        store = MapStore.open(map_path, writable=True)
        check_model(store, embedder, map_path)
    report = BuildReport(map_path=map_path, total=len(files))
    with store:
        pending: list[tuple[dict, np.ndarray]] = []
        names_in_map = {row["name"] for row in store.list()}
        for done, path in enumerate(files, start=1):
            entry = _prepare(path, store, names_in_map, poses, force, report)
            if entry is not None:
                pending.append(entry)
                names_in_map.add(entry[0]["name"])
            if len(pending) == BATCH or (done == len(files) and pending):
                _add_batch(store, embedder, pending, report)
                pending = []
            if progress is not None:
                progress(done, len(files))
    return report


def _prepare(path, store, names_in_map, poses, force, report) -> tuple[dict, np.ndarray] | None:
    try:
        data = path.read_bytes()
    except OSError as exc:
        report.skipped.append((str(path), f"cannot read ({exc.strerror or exc})"))
        return None
    sha = hashlib.sha256(data).hexdigest()
    if store.has_sha256(sha):
        report.already.append(path.name)
        return None
    if path.name in names_in_map:
        report.skipped.append((str(path), "a different image of this name is already in the map"))
        return None
    try:
        image = decode_image(data, str(path))
        check_equirectangular(image, str(path), force)
    except PanoramaError as exc:
        report.skipped.append((str(path), str(exc).removeprefix(f"{path}: ")))
        return None
    pose = poses.get(path.name)
    record = {
        "name": path.name,
        "source": str(path.resolve()),
        "sha256": sha,
        "scene": pose.scene if pose else None,
        "room": pose.room if pose else None,
        "x": pose.x if pose else None,
        "y": pose.y if pose else None,
        "z": pose.z if pose else None,
        "yaw_deg": pose.yaw_deg if pose else None,
        "width": image.shape[1],
        "height": image.shape[0],
    }
    return record, image


def _add_batch(store: MapStore, embedder: Embedder, pending, report: BuildReport) -> None:
    records = [record for record, _ in pending]
    vectors = embedder.embed([image for _, image in pending]).reshape(len(pending), -1)
    store.add(records, vectors)
    report.added.extend(r["name"] for r in records)
