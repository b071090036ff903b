"""Which store a map argument names, and the operations on a map as a whole: open, create,
the writer lock, and a rebuild's staging and swap. A directory path is the embedded store
(`store.MapStore`); ``postgresql://user@host:port/db?map=NAME`` the shared one
(`pg_store.PgStore`). Each store's module loads only when a map of its kind is used.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any, Protocol

from ocnn_cli.db.errors import MapError, MapLocked
from ocnn_cli.db.interface import Store

URI_SCHEMES = ("postgresql://", "postgres://")
STAGING_PREFIX = ".rebuild-"  # a directory map's new map, inside it, while rebuilt

Location = str | os.PathLike[str]


class Lock(Protocol):
    def release(self) -> None: ...


def _pg():
    """The database store's module; a one-line `MapError` where psycopg is not installed."""
    try:
        from ocnn_cli.db import pg_store
    except ImportError as exc:
        raise MapError(f"a postgresql:// map needs psycopg ({exc.name} is not installed): "
                       "pip install 'ocnn[postgres]'") from None
    return pg_store


def is_uri(location: Location) -> bool:
    """Whether ``location`` names a database map (a URI) rather than a directory."""
    return isinstance(location, str) and location.startswith(URI_SCHEMES)


def as_location(text: Location) -> str | Path:
    """A map argument as given: a URI stays a string, anything else is a directory path."""
    return text if is_uri(text) else Path(text)


def display(location: Location) -> str:
    """The map's name in messages: the URI without its password, or the directory."""
    if is_uri(location):
        return _pg().redact(str(location))
    return str(location)


def open_store(location: Location, writable: bool = False) -> Store:
    """Open an existing map; ``writable`` takes its writer lock (`MapLocked` if held)."""
    if is_uri(location):
        return _pg().PgStore.open(str(location), writable)
    from ocnn_cli.db.store import MapStore

    return MapStore.open(location, writable)


def create_store(location: Location, meta: Mapping[str, Any], dim: int,
                 index_type: str = "flat", exist_ok: bool = False,
                 fine_dim: int | None = None) -> Store:
    """Create an empty map (open for writing); with ``exist_ok`` open a matching one;
    ``fine_dim``: each exemplar keeps a fine descriptor of that many int8 values."""
    if is_uri(location):
        return _pg().PgStore.create(str(location), meta, dim, index_type, exist_ok, fine_dim)
    from ocnn_cli.db.store import MapStore

    return MapStore.create(location, meta, dim, index_type, exist_ok, fine_dim)


def map_exists(location: Location) -> bool:
    """Whether a map is there (`MapUnavailable` where its database cannot be reached)."""
    if is_uri(location):
        return _pg().map_exists(str(location))
    from ocnn_cli.db.store import DB_NAME

    return (Path(location) / DB_NAME).exists()


def writer_lock(location: Location) -> Lock:
    """The map's writer lock, held until ``release()`` (`MapLocked` if another holds it)."""
    if is_uri(location):
        return _pg().PgWriterLock(str(location))
    from ocnn_cli.db.lock import WriterLock

    return WriterLock(Path(location))


def verify_lock(location: Location):
    """What `verify` holds so that an add in progress is not a problem: a directory's writer
    lock where it is writable (none where it is read-only: nobody can be adding); nothing for
    a database, whose verify reads one snapshot."""
    if is_uri(location):
        return nullcontext()
    from ocnn_cli.db.lock import WriterLock

    try:
        lock = WriterLock(Path(location))
    except MapLocked:
        raise
    except MapError:
        return nullcontext()
    return _releasing(lock)


@contextmanager
def _releasing(lock: Lock) -> Iterator[None]:
    try:
        yield
    finally:
        lock.release()


def has_kept_images(location: Location) -> bool:
    """Whether a directory map that cannot be opened still holds kept images (a database's
    are only reachable through its map)."""
    if is_uri(location):
        return False
    from ocnn_cli.db.kept import has_kept_images as dir_has_kept

    return dir_has_kept(Path(location))


@contextmanager
def staging(location: Location) -> Iterator[str | Path]:
    """Where a rebuild builds the new map (the caller holds the writer lock): a folder inside
    the map directory, or a map beside it in the database; gone at the end, and the stale ones
    a killed rebuild left go first."""
    if is_uri(location):
        with _pg().staging(str(location)) as new:
            yield new
        return
    path = Path(location)
    for stale in path.glob(f"{STAGING_PREFIX}*"):
        shutil.rmtree(stale, ignore_errors=True)
    try:
        new_dir = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=path))
    except OSError as exc:
        raise MapError(f"{path}: cannot rebuild the map here ({exc.strerror})") from None
    try:
        yield new_dir
    finally:
        shutil.rmtree(new_dir, ignore_errors=True)


def replace(new: Location, location: Location) -> None:
    """Make the finished map ``new`` (from `staging`) the map at ``location``, in one commit:
    a reader sees the old map or the new one (the caller holds the writer lock)."""
    if is_uri(location):
        _pg().replace_map(str(new), str(location))
        return
    from ocnn_cli.db.store import replace_map

    replace_map(new, location)
