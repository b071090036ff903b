"""The one interface of a map store, which the `Localizer` uses and every store implements:
the embedded one (`store.MapStore`: FAISS + SQLite in a directory) and the shared one
(`pg_store.PgStore`: PostgreSQL + pgvector, by URI). `maps.py` opens either from the map
argument. Neither store knows the other.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from ocnn_cli.db.hits import Hit

KEPT_IMAGES = "images"  # a kept image's `source`: images/<sha256>.jpg|png


class Store(Protocol):
    """An open map: rows (exemplars), one vector each, and the model's meta.

    `path` names the map in messages (a directory, or a URI without its password).
    """

    path: Path | str

    @property
    def meta(self) -> dict[str, Any]: ...

    @property
    def dim(self) -> int: ...

    @property
    def writable(self) -> bool: ...

    @property
    def fine_dim(self) -> int | None:
        """Values in each exemplar's fine descriptor (the re-rank's); None: none kept."""

    def __len__(self) -> int: ...

    def __enter__(self) -> Store: ...

    def __exit__(self, *exc: object) -> None: ...

    def close(self) -> None: ...

    def info(self) -> dict[str, Any]:
        """Meta plus path, exemplars, index, index_generation and writable."""

    def add(self, records: Sequence[Mapping[str, Any]], vectors: np.ndarray,
            fine: np.ndarray | None = None) -> list[int]:
        """Add exemplars (with their int8 fine descriptors where the map keeps them)
        atomically; return their ids."""

    def remove(self, names: Iterable[str]) -> int:
        """Remove exemplars by name (and their kept images) atomically."""

    def search(self, query_rolls: np.ndarray, k: int = 1,
               exclude: Iterable[int] = ()) -> list[Hit]: ...

    def search_batch(self, queries: np.ndarray, k: int = 1,
                     exclude: Iterable[int] = ()) -> list[list[Hit]]:
        """Top-k by min-over-rolls distance for (B, R, dim) queries, `exclude` ids left out."""

    def get(self, keys: Iterable[int] | Iterable[str]) -> list[dict[str, Any]]: ...

    def fine(self, ids: Sequence[int]) -> np.ndarray | None:
        """(M, fine_dim) int8 fine descriptors of ``ids`` in order; None if any is missing."""

    def list(self) -> list[dict[str, Any]]: ...

    def vectors(self) -> tuple[np.ndarray, np.ndarray]: ...

    def has_sha256(self, sha256: str) -> bool: ...

    def name_with_sha256(self, sha256: str) -> str | None: ...

    def verify(self) -> list[str]:
        """The problems found (empty if none), kept images included."""

    def generation(self) -> int:
        """The generation last committed (by any process); it grows with every change."""

    def snapshot(self) -> tuple[object, int]:
        """Which state of the map the last search or listing read (its file or map, and its
        generation), without reading the database."""

    def is_current(self) -> bool:
        """Whether this open store still answers as the map now is (False: reopen it)."""

    def keep_image(self, data: bytes, sha256: str) -> AbstractContextManager[str]:
        """Keep an added image where every reader of the map can read it, for the `add` in
        the block (yields the row's `source`); nothing stays if the block fails."""

    def kept_image(self, row: Mapping[str, Any]) -> Callable[[], bytes] | None:
        """How to read the kept image of a row added through the API; None for others."""


def kept_source(sha256: str, data: bytes) -> str:
    """The `source` of a kept image: ``images/<sha256>.png`` or ``.jpg``."""
    suffix = "png" if data.startswith(b"\x89PNG") else "jpg"
    return f"{KEPT_IMAGES}/{sha256}.{suffix}"
