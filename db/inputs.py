"""The checks of what a caller hands a store, the same for every store: vectors to add,
queries to search, keys to get. Each raises a one-line `MapError` naming the map."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from ocnn_cli.db.errors import MapError
from ocnn_cli.db.schema import FINE_DTYPE


def checked_vectors(where: Path | str, vectors: np.ndarray, n: int, dim: int) -> np.ndarray:
    """``vectors`` as contiguous float32 (n, dim), all finite."""
    x = np.asarray(vectors)
    if x.shape != (n, dim) or not np.issubdtype(x.dtype, np.floating):
        raise MapError(f"{where}: vectors are {x.dtype} {x.shape}, expected float ({n}, {dim})")
    x = np.ascontiguousarray(x, dtype=np.float32)
    if not np.isfinite(x).all():
        raise MapError(f"{where}: vectors contain NaN or infinity")
    return x


def checked_fine(where: Path | str, fine: np.ndarray | None, n: int,
                 fine_dim: int | None) -> list[bytes] | None:
    """The fine descriptors (n, fine_dim) int8 as one blob each; None for a map without them
    (which refuses any)."""
    if fine_dim is None:
        if fine is not None:
            raise MapError(f"{where}: this map keeps no fine descriptors")
        return None
    x = None if fine is None else np.asarray(fine)
    if x is None or x.shape != (n, fine_dim) or x.dtype != np.dtype(FINE_DTYPE):
        got = "none" if x is None else f"{x.dtype} {x.shape}"
        raise MapError(f"{where}: fine descriptors are {got}, expected int8 ({n}, {fine_dim})")
    return [row.tobytes() for row in x]


def one_query(where: Path | str, query_rolls: np.ndarray, dim: int) -> np.ndarray:
    """One query's rolls (R, dim) as a batch of one (1, R, dim)."""
    q = np.asarray(query_rolls)
    if q.ndim != 2:
        raise MapError(f"{where}: search takes one query as (R, {dim}) rolls, got {q.shape}; "
                       "use search_batch for (B, R, dim)")
    return q[None]


def checked_queries(where: Path | str, queries: np.ndarray, k: Any, dim: int) -> np.ndarray:
    """Queries (B, R, dim) as contiguous float32, all finite, and ``k`` a positive integer."""
    q = np.asarray(queries)
    if q.ndim != 3 or q.shape[2] != dim or 0 in q.shape[:2]:
        raise MapError(f"{where}: queries are {q.shape}, expected (B, R, {dim})")
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise MapError(f"{where}: k must be a positive integer, not {k!r}")
    q = np.ascontiguousarray(q, dtype=np.float32)
    if not np.isfinite(q).all():
        raise MapError(f"{where}: queries contain NaN or infinity")
    return q


def key_column(where: Path | str, keys: Iterable[int] | Iterable[str]) -> tuple[str, list]:
    """Which column `get` looks keys up in ("id" or "name"), and the keys as that type."""
    keys = list(keys)
    if all(isinstance(k, str) for k in keys):
        return "name", keys
    if all(isinstance(k, (int, np.integer)) and not isinstance(k, bool) for k in keys):
        return "id", [int(k) for k in keys]
    raise MapError(f"{where}: get takes either all ids or all names")


def fine_codes(found: dict[int, Any], wanted: list[int], fine_dim: int) -> np.ndarray | None:
    """(M, fine_dim) fine codes of ``wanted`` from a store's ``found`` id -> blob, in that
    order; None where one is missing or not of the map's size."""
    size = fine_dim * np.dtype(FINE_DTYPE).itemsize
    if any(len(found.get(i) or b"") != size for i in wanted):
        return None
    return np.frombuffer(b"".join(bytes(found[i]) for i in wanted), FINE_DTYPE).reshape(
        len(wanted), fine_dim)
