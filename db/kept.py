"""A directory map's kept images: the panoramas added through the API, in ``images/`` inside
the map directory (``images/<sha256>.jpg|png``), so that a rebuild with another model can
embed them again. Each is written whole or not at all, and removed again if its add fails.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from ocnn_cli.db.interface import KEPT_IMAGES, kept_source


def kept_path(map_dir: Path, row: Mapping[str, Any]) -> Path | None:
    """Where the image of an exemplar added through the API is kept; None for others."""
    source = row.get("source") or ""
    return map_dir / source if source.startswith(f"{KEPT_IMAGES}/") else None


@contextmanager
def keeping(map_dir: Path, data: bytes, sha256: str) -> Iterator[str]:
    """The image written into the map directory (atomically) for the change in the block,
    and removed again if the change fails; yields its path relative to the map."""
    folder = map_dir / KEPT_IMAGES
    made_folder = not folder.is_dir()
    relative = kept_source(sha256, data)
    target = map_dir / relative
    wrote = not target.exists()  # one there already (an orphan) stays as it was
    try:
        folder.mkdir(exist_ok=True)
        if wrote:
            _write_file(target, data)
        yield relative
    except BaseException:
        if wrote:
            target.unlink(missing_ok=True)
        if made_folder:
            with suppress(OSError):
                folder.rmdir()
        raise


def kept_problems(map_dir: Path, rows: list[dict[str, Any]]) -> list[str]:
    """Kept images without an exemplar, and exemplars whose kept image is gone."""
    folder = map_dir / KEPT_IMAGES
    on_disk = set(folder.iterdir()) if folder.is_dir() else set()
    kept = {kept_path(map_dir, row): row["name"] for row in rows}
    kept.pop(None, None)
    problems = [f"{KEPT_IMAGES}/{path.name}: a kept image no exemplar uses (left by a "
                "failed or interrupted add); remove it"
                for path in sorted(on_disk - set(kept))]
    problems += [f"{name!r}: its kept image {path.relative_to(map_dir)} is missing, so "
                 "a rebuild cannot keep it"
                 for path, name in kept.items() if path not in on_disk]
    return problems


def has_kept_images(map_dir: Path) -> bool:
    """Whether the directory holds any kept image (whether or not its map can be opened)."""
    folder = map_dir / KEPT_IMAGES
    return folder.is_dir() and any(folder.iterdir())


def _write_file(target: Path, data: bytes) -> None:
    """``data`` as ``target``, whole or not at all (a partial file never stays)."""
    partial = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        with open(partial, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(partial, target)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
