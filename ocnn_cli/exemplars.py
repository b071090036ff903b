"""Turning panoramas into map rows: validate, skip what the map holds (by sha256), embed in
batches, add each batch atomically.

A source is anything that yields a panorama: a file, an upload (bytes), a video frame. Each
batch is one atomic `Store.add`, so a writer killed halfway leaves a valid map holding the
batches before the kill; a rerun skips what is there and adds the rest.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Container, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ocnn_cli.db.errors import NameTaken
from ocnn_cli.db.interface import Store
from ocnn_cli.models.images import (
    PanoramaError,
    check_equirectangular,
    decode_image,
    image_header,
)
from ocnn_cli.models.poses import Pose
from ocnn_cli.rerank import encode
from ocnn_cli.spelling import PYTHON, Spelling

if TYPE_CHECKING:  # descriptors loads a runtime
    from ocnn_cli.descriptors import Embedder

BATCH = 32
MAX_NAME = 255


class BuildError(ValueError):
    """A change that cannot start as a whole (no images, another model's map); nothing changed."""


class ExemplarNameError(ValueError):
    """An exemplar name that cannot be used (empty, too long, a path, control characters)."""


@dataclass
class Source:
    """One panorama to add: its map name, where it came from, and how to get its pixels.

    ``data`` is the encoded JPEG/PNG (its sha256 identifies the image), or ``read`` gives the
    encoded bytes (a file, read when its turn comes), or ``image`` is decoded RGB (a video
    frame; its sha256 is that of the pixels).
    """

    name: str
    source: str
    pose: Pose | None = None
    data: bytes | None = None
    read: Callable[[], bytes] | None = None
    image: np.ndarray | None = None
    problem: str | None = None  # why it cannot be read at all (a broken link): skipped


@dataclass
class BuildReport:
    map_path: Path | str  # the map, as messages name it
    added: list[str] = field(default_factory=list)
    already: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (source, reason)
    total: int = 0
    kept: list[str] = field(default_factory=list)  # added through the API, kept by a rebuild
    unposed: list[str] = field(default_factory=list)  # added without a position
    poses_file: Path | None = None  # where the positions came from (None: nowhere)
    unused_poses: list[str] = field(default_factory=list)  # its rows that named no source


def check_name(name: str) -> str:
    """The name, if it can name an exemplar: 1-255 characters, no path separator, no control
    characters, not ``.`` or ``..`` (names are never used as paths, but stay safe to be)."""
    if not isinstance(name, str) or not name.strip():
        raise ExemplarNameError("exemplar name is empty")
    if len(name) > MAX_NAME:
        raise ExemplarNameError(f"exemplar name is longer than {MAX_NAME} characters")
    if "\ufffd" in name or any("\ud800" <= c <= "\udfff" for c in name):
        raise ExemplarNameError(  # U+FFFD: what a decoder puts for bytes that are not UTF-8
            f"exemplar name {name!r} is not valid UTF-8 text")
    if name in (".", ".."):
        raise ExemplarNameError(f"exemplar name {name!r} is reserved (it names a folder)")
    if "/" in name or "\\" in name:
        raise ExemplarNameError(f"exemplar name {name!r} must not contain '/' or '\\'")
    if not name.isprintable():
        raise ExemplarNameError(f"exemplar name {name!r} must not contain control characters")
    return name


def sha256_of(data: bytes | np.ndarray) -> str:
    """The sha256 that identifies an image in the map: of its encoded bytes, or its pixels."""
    return hashlib.sha256(data if isinstance(data, bytes) else data.tobytes()).hexdigest()


def fine_dim(embedder: Embedder) -> int | None:
    """Values in the fine descriptor a new map keeps for each exemplar (None: none)."""
    shape = embedder.fine_shape
    return None if shape is None else int(np.prod(shape))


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


def check_model(store: Store, embedder: Embedder) -> None:
    """Refuse a map that was built with another model: its descriptors are not comparable."""
    built_with = store.meta.get("model_sha256")
    if built_with != embedder.sha256:
        raise BuildError(
            f"{store.path}: built with model {store.meta.get('model')!r} "
            f"({str(built_with)[:12]}), not {embedder.name!r} ({embedder.sha256[:12]}); "
            "use that model or rebuild the map (--rebuild)"
        )


def add_sources(
    store: Store,
    embedder: Embedder,
    sources: Iterable[Source],
    total: int,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
    spelling: Spelling = PYTHON,
) -> BuildReport:
    """Add every source not in the (writable) map yet; bad ones are skipped with a reason
    (naming parameters as ``spelling`` spells them)."""
    report = BuildReport(map_path=store.path, total=total)
    pending: list[tuple[dict, np.ndarray]] = []
    names_in_map = {row["name"] for row in store.list()}
    done = 0
    for done, source in enumerate(sources, start=1):
        try:
            entry = prepare(source, store, embedder, names_in_map, force, spelling)
        except (PanoramaError, ExemplarNameError, NameTaken) as exc:
            report.skipped.append((source.source, str(exc).removeprefix(f"{source.source}: ")))
            entry = None
        else:
            if entry is None:
                report.already.append(source.name)
        if entry is not None:
            pending.append(entry)
            names_in_map.add(entry[0]["name"])
        if len(pending) == BATCH:
            add_batch(store, embedder, pending, report)
            pending = []
        if progress is not None:
            progress(done, max(total, done))
    if pending:
        add_batch(store, embedder, pending, report)
    report.total = max(total, done)
    return report


def prepare(
    source: Source,
    store: Store,
    embedder: Embedder,
    names_in_map: Container[str],
    force: bool = False,
    spelling: Spelling = PYTHON,
) -> tuple[dict, np.ndarray] | None:
    """The map row and the pixels of one source, or None if the map holds its image (by
    sha256). `PanoramaError` for an image that cannot be read or used, `ExemplarNameError`
    for a bad name, `NameTaken` for a name of ``names_in_map`` (another image's); ``spelling``
    names `force` in the caller's words."""
    if source.problem is not None:
        raise PanoramaError(f"{source.source}: {source.problem}")
    try:
        data = source.data if source.data is not None or source.read is None else source.read()
    except OSError as exc:
        raise PanoramaError(f"{source.source}: cannot read ({exc.strerror or exc})") from None
    pixels = source.image
    sha = sha256_of(data if data is not None else pixels)
    if store.has_sha256(sha):
        return None
    if source.name in names_in_map:
        raise NameTaken(f"{source.source}: a different image of this name is already in the map")
    check_name(source.name)
    if data is not None:
        _, width, height = image_header(data, source.source)
    if pixels is None:
        pixels = decode_image(data, source.source, at_least=embedder.input_size)
    if data is None:
        height, width = pixels.shape[:2]
    check_equirectangular(pixels, source.source, force, spelling.force)
    pose = source.pose
    record = {
        "name": source.name,
        "source": source.source,
        "sha256": sha,
        "scene": pose.scene if pose else None,
        "room": pose.room if pose else None,
        "x": pose.x if pose else None,
        "y": pose.y if pose else None,
        "z": pose.z if pose else None,
        "yaw_deg": pose.yaw_deg if pose else None,
        "width": width,
        "height": height,
    }
    return record, pixels


def add_batch(store: Store, embedder: Embedder, pending: list[tuple[dict, np.ndarray]],
              report: BuildReport | None = None) -> None:
    """Embed prepared sources (`prepare`) and add them to the map in one atomic change, with
    their fine descriptors where the map keeps them (a map made before they were does not:
    it stays single-stage until rebuilt)."""
    records = [record for record, _ in pending]
    z, fine = embedder.embed_with_fine([image for _, image in pending])
    kept = None if store.fine_dim is None or fine is None else encode(fine)
    store.add(records, z.reshape(len(pending), -1), kept)
    if report is not None:
        report.added.extend(r["name"] for r in records)
        report.unposed.extend(r["name"] for r in records if r["x"] is None)
