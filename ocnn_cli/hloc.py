"""hloc's file formats out of a map: global descriptors (HDF5) and retrieval pairs (text).

hloc (cvg/Hierarchical-Localization) keeps global descriptors in an HDF5 file with one group
per image name (its path relative to the image folder) holding ``global_descriptor`` (1-D)
and ``image_size`` (width, height): `hloc/extract_features.py`; `pairs_from_retrieval.py`
reads ``fd[name]["global_descriptor"]`` and ranks by the inner product. O-CNN's z depends on
the heading, so the file holds its rotation-invariant key (`db/roll_key.py`: |DFT| of z
along the roll axis, unit-norm like z, so the inner product ranks like the key's distance, a
lower bound of ocnn's min-over-rolls distance); a model without roll branching writes z.

The pairs file is hloc's `pairs-*.txt`: one ``query exemplar`` line a retrieved pair, each
query's best first, from ocnn's own search over all rolls (the `Localizer`), so hloc's local
matching runs on ocnn's shortlist. Both files are written whole or not at all.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ocnn_cli.db.maps import Location, as_location, open_store
from ocnn_cli.db.roll_key import roll_key
from ocnn_cli.localize import Localizer, expand_queries
from ocnn_cli.models.images import PanoramaError, image_header, load_panorama

DESCRIPTOR = "global_descriptor"
IMAGE_SIZE = "image_size"
KIND = "ocnn_descriptor"  # a root attribute saying what the descriptors are (hloc ignores it)


class ExportError(ValueError):
    """An export that cannot be made (names that collide, nothing to write); nothing written."""


@dataclass
class ExportReport:
    written: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file, reason)


def global_descriptors(z: np.ndarray, roll: bool) -> np.ndarray:
    """What hloc's file holds for descriptors ``z`` (N, w, d): the key, or z flattened."""
    z = np.asarray(z, np.float32)
    return roll_key(z) if roll else z.reshape(len(z), -1)


Progress = Callable[[int, int], None]


def export_global_features(map_path: Location, out: Path, queries: list[Path] | None = None,
                           force: bool = False, progress: Progress | None = None,
                           prefixes: tuple[str, str] = ("", "")) -> ExportReport:
    """Every exemplar's global descriptor (and each query image's, embedded by the map's
    model) into ``out`` in hloc's global-features layout; bad query images are skipped.
    ``prefixes`` (exemplars', queries') start the names, as hloc names images by their path
    in its image folder (``db/``, ``query/``). ``progress(done, total)`` follows the queries."""
    import h5py

    map_prefix, query_prefix = prefixes
    with Localizer.open(map_path) as localizer, open_store(as_location(map_path)) as store:
        meta = store.meta
        rows = store.list()
        ids, vectors = store.vectors()
        roll = bool(meta["roll"])
        z = vectors.reshape(len(vectors), int(meta["w"]), int(meta["d"]))
        by_id = dict(zip(ids.tolist(), global_descriptors(z, roll)))
        entries = {hloc_name(map_prefix + row["name"]): (by_id[row["id"]],
                                                         (row["width"], row["height"]))
                   for row in rows}
        report = ExportReport()
        files = expand_queries(list(queries or []))
        for done, path in enumerate(files, start=1):
            name = hloc_name(query_prefix + path.name)
            if name in entries:
                raise ExportError(f"{path}: {name!r} names an exemplar or another query too; "
                                  "hloc needs one name an image (--map-prefix, --query-prefix)")
            try:
                entries[name] = _describe(localizer, path, force)
            except PanoramaError as exc:
                report.skipped.append((str(path), str(exc).removeprefix(f"{path}: ")))
            if progress is not None:
                progress(done, len(files))
    if not entries:
        raise ExportError(f"{map_path}: nothing to export (the map is empty)")
    kind = (f"ocnn roll key: |DFT| along the roll axis of {meta['model']}'s z "
            f"(w {meta['w']}, d {meta['d']}), rotation-invariant" if roll
            else f"{meta['model']}'s descriptor as the map holds it")
    with _replacing(out) as partial, h5py.File(partial, "w", libver="latest") as fd:
        fd.attrs[KIND] = kind
        for name, (descriptor, size) in entries.items():
            group = fd.create_group(name)
            group.create_dataset(DESCRIPTOR, data=descriptor)
            group.create_dataset(IMAGE_SIZE, data=np.array(size, np.int64))
    report.written = len(entries)
    return report


def export_pairs(map_path: Location, queries: list[Path], out: Path, top_k: int,
                 force: bool = False, progress: Progress | None = None,
                 prefixes: tuple[str, str] = ("", "")) -> ExportReport:
    """hloc's pairs file: each query's ``top_k`` exemplars by ocnn's search, best first;
    names as in `export_global_features`. ``progress(done, total)`` follows the queries."""
    (map_prefix, query_prefix), lines, report = prefixes, [], ExportReport()
    files = expand_queries(queries)
    with Localizer.open(map_path) as localizer:
        for done, path in enumerate(files, start=1):
            query = hloc_name(query_prefix + path.name)
            try:
                answer = localizer.query(path, top_k, name=path.name, force=force)
                lines.extend(f"{query} {hloc_name(map_prefix + m.name)}" for m in answer.top)
                report.written += 1
            except PanoramaError as exc:
                report.skipped.append((str(path), str(exc).removeprefix(f"{path}: ")))
            if progress is not None:
                progress(done, len(files))
    if not report.written:
        raise ExportError(f"no query image could be read among {', '.join(map(str, queries))}")
    with _replacing(out) as partial:
        partial.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return report


def hloc_name(name: str) -> str:
    """``name`` if hloc can key an image by it: a relative path (HDF5 groups) without
    whitespace (the pairs format splits on it)."""
    if not name or name.startswith("/") or "//" in name or any(c.isspace() for c in name):
        raise ExportError(f"{name!r}: hloc names an image by a relative path without spaces")
    return name


def _describe(localizer: Localizer, path: Path, force: bool) -> tuple[np.ndarray, tuple]:
    embedder = localizer.embedder
    pixels = load_panorama(path, force, embedder.input_size)
    _, width, height = image_header(path.read_bytes(), str(path))
    return global_descriptors(embedder.embed([pixels]), embedder.roll)[0], (width, height)


@contextmanager
def _replacing(out: Path) -> Iterator[Path]:
    """A temporary path beside ``out`` that replaces it when the block succeeds."""
    out = Path(out)
    if out.is_dir():
        raise ExportError(f"{out}: is a directory")
    if not out.parent.is_dir():
        raise ExportError(f"{out.parent}: no such directory")
    partial = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        yield partial
        os.replace(partial, out)
    finally:
        partial.unlink(missing_ok=True)
