"""MapStore: the exemplar map, a directory holding `map.db` (SQLite) and `index.faiss` (FAISS).

Layout: `map.db` has the `exemplars` rows (`id` = FAISS id), the `meta` key/values and, in
a map created with a `fine_dim`, the `fine` descriptors that a query's second stage compares
(one blob of int8 codes an exemplar, added and removed with its row); `index.faiss` holds one
float32 vector per row; `map.lock` is the writer lock. See
`db.schema` for the tables and `db.index` for the index kinds and how IVF gets trained.

Crash safety. `map.db` is the single point of truth: its `meta` records the committed index
generation g with the sha256 and size of that index file. A change (1) writes the whole new
index to `index.faiss.<g+1>.tmp`, fsyncs it and the directory; (2) commits, in one SQLite
transaction, the row changes together with generation g+1 and the new sha256; (3) renames
the temp file over `index.faiss` (`os.replace`) and fsyncs the directory. A crash before (2)
commits leaves g and the old `index.faiss` intact (the temp file is stale and deleted at the
next writable open); a crash after it leaves `index.faiss.<g+1>.tmp`, which the next
writable open renames into place (a read-only open reads it where it lies). Every open checks
the file's size and sha256 against map.db and the index's ids against the rows, so any other
state is reported as a `MapError`, never used. A new map is built the same way and becomes a
map only when its finished `map.db` is renamed into place.

Concurrency: one writer at a time (`map.lock`, flock, non-blocking: a second writer gets
`MapLocked`); any number of readers, each working on the snapshot it opened (a reader that
catches a writer mid-change simply retries); `generation()` tells a long-lived reader that
a newer snapshot was committed. A store may be used from several threads, one at a time
(its caller serialises them). Every change rewrites the index file, so add
exemplars in batches.
"""

from __future__ import annotations

import os
import sqlite3
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import AbstractContextManager, suppress
from pathlib import Path
from types import TracebackType
from typing import Any

import faiss
import numpy as np
from ocnn_cli.db.band_index import BandIndex, search_bands
from ocnn_cli.db.errors import (
    MapEmpty,
    MapError,
    MapLocked,
    NameTaken,
    UnknownExemplar,
    listing,
)
from ocnn_cli.db.index import (
    Hit,
    all_vectors,
    build_ivf,
    describe,
    file_sha256,
    index_ids,
    is_ivf,
    needs_training,
    new_flat,
    read_index,
    search_rolls,
    tune_nprobe,
    write_index,
)
from ocnn_cli.db.inputs import (
    checked_fine,
    checked_queries,
    checked_vectors,
    fine_codes,
    key_column,
    one_query,
)
from ocnn_cli.db.kept import keeping, kept_path, kept_problems
from ocnn_cli.db.lock import WriterLock
from ocnn_cli.db.schema import (
    FINE,
    FINE_DTYPE,
    FORMAT_VERSION,
    check_records,
    check_user_meta,
    create_schema,
    is_map_db,
    now,
    ocnn_version,
    read_meta,
    rows_in,
    write_meta,
)
from sqlite_utils import Database

__all__ = [
    "Hit", "MapEmpty", "MapError", "MapLocked", "MapStore", "NameTaken", "UnknownExemplar",
    "replace_map",
]

DB_NAME = "map.db"
INDEX_NAME = "index.faiss"
INDEX_TYPES = ("flat", "ivf")
_OPEN_RETRIES = 5


def _pending(path: Path, generation: int) -> Path:
    return path / f"{INDEX_NAME}.{generation}.tmp"


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _can_write(path: Path) -> bool:
    """Whether this process may write the map at ``path`` (its directory and map.db)."""
    return os.access(path, os.W_OK) and os.access(path / DB_NAME, os.W_OK)


def _db_key(path: Path) -> tuple[int, int] | None:
    """map.db's (device, inode): a `--rebuild` swaps in another file."""
    try:
        st = os.stat(path / DB_NAME)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _generation_of(path: Path) -> int:
    """The index generation that the map.db in ``path`` committed (0: none readable)."""
    try:
        db = Database(sqlite3.connect(path / DB_NAME))
    except sqlite3.Error:
        return 0
    try:
        return int(read_meta(db).get("index_generation", 0)) if is_map_db(db) else 0
    except (sqlite3.Error, ValueError, TypeError):
        return 0
    finally:
        db.close()


def replace_map(new: str | os.PathLike[str], path: str | os.PathLike[str]) -> None:
    """Make the finished, closed map in ``new`` the map in ``path``, in place (the caller
    holds ``path``'s writer lock): ``path`` itself is never renamed, so this works where it
    cannot be (a mount point), and the files in it that are not the map's stay.

    The new index goes in as a pending generation above the old map's (module docstring),
    then the new map.db replaces the old in one rename: the commit. A reader sees the old
    map or the new one, never a mix. An error (raised) leaves the old map and no file of the
    new one in ``path``; after the commit nothing is raised: what a crash or an error leaves
    undone, the next writable open finishes.
    """
    new, path = Path(new), Path(path)
    generation = max(_generation_of(new), _generation_of(path) + 1)
    db = Database(sqlite3.connect(new / DB_NAME))
    try:
        with db.atomic():
            write_meta(db, {"index_generation": generation})
    finally:
        db.close()
    for stale in path.glob(f"{INDEX_NAME}.*.tmp"):  # the old map's: it is being replaced
        stale.unlink()
    pending = _pending(path, generation)
    try:
        os.replace(new / INDEX_NAME, pending)
        _fsync_dir(path)
        os.replace(new / DB_NAME, path / DB_NAME)
    except BaseException:
        pending.unlink(missing_ok=True)
        raise
    with suppress(OSError):  # committed: what is left, the next writable open finishes
        _fsync_dir(path)
        os.replace(pending, path / INDEX_NAME)
        _fsync_dir(path)


class MapStore:
    """An open map. Make one with `MapStore.create` or `MapStore.open`; close it after use."""

    def __init__(
        self,
        path: Path,
        db: Database,
        index: faiss.Index,
        meta: dict[str, Any],
        lock: WriterLock | None,
    ) -> None:
        self.path = path
        self._db = db
        self._index = index
        self._meta = meta
        self._lock = lock
        self._db_key = _db_key(path)
        self._bands: BandIndex | None = None  # built by the first search of a flat map

    # ----------------------------------------------------------------- opening and closing

    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str],
        meta: Mapping[str, Any],
        dim: int,
        index_type: str = "flat",
        exist_ok: bool = False,
        fine_dim: int | None = None,
    ) -> MapStore:
        """Create an empty map at `path` and return it open for writing.

        `meta` is stored in the `meta` table (model, variant, w, d, ...); its `w`, the number
        of descriptor columns, tells IVF tuning how to roll a vector. With `fine_dim`, every
        exemplar also keeps a fine descriptor of that many values (`add`'s ``fine``). With
        `exist_ok`, an existing map is opened instead, provided its dim, index type and the
        given meta keys agree (new meta keys are added; one without fine descriptors stays so).
        """
        path = Path(path)
        if index_type not in INDEX_TYPES:
            raise MapError(f"{path}: index_type must be one of {INDEX_TYPES}, not {index_type!r}")
        if not isinstance(dim, int) or dim < 1:
            raise MapError(f"{path}: dim must be a positive integer, not {dim!r}")
        if fine_dim is not None and (not isinstance(fine_dim, int) or fine_dim < 1):
            raise MapError(f"{path}: fine_dim must be a positive integer, not {fine_dim!r}")
        user_meta = check_user_meta(path, meta)
        w = user_meta.get("w", 1)
        if not isinstance(w, int) or w < 1 or dim % w:
            raise MapError(f"{path}: meta w (descriptor columns) must divide dim {dim}, not {w!r}")
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise MapError(f"{path}: cannot create the map directory ({e.strerror})") from e
        lock = WriterLock(path)
        try:
            if (path / DB_NAME).exists():
                if not exist_ok:
                    raise MapError(f"{path}: a map already exists here")
                store = cls._open(path, lock)
                try:
                    store._adopt_meta(user_meta, dim, index_type)
                except BaseException:
                    store.close()
                    raise
                return store
            cls._build(path, user_meta, dim, index_type, fine_dim)
            return cls._open(path, lock)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _build(cls, path: Path, user_meta: dict[str, Any], dim: int, index_type: str,
               fine_dim: int | None) -> None:
        building = path / f"{DB_NAME}.creating"
        try:
            sha, size = write_index(new_flat(dim), path / INDEX_NAME)
            building.unlink(missing_ok=True)
            db = Database(building)
            with db.atomic():
                create_schema(db)
                write_meta(
                    db,
                    {
                        **user_meta,
                        "format_version": FORMAT_VERSION,
                        "dim": dim,
                        "fine_dim": fine_dim,
                        "index_type": index_type,
                        "ocnn_version": ocnn_version(),
                        "created": now(),
                        "next_id": 0,
                        "index_generation": 1,
                        "index_sha256": sha,
                        "index_bytes": size,
                    },
                )
            db.close()
            os.replace(building, path / DB_NAME)
            _fsync_dir(path)
        except (OSError, sqlite3.Error) as e:
            raise MapError(f"{path}: cannot create the map ({e})") from e

    @classmethod
    def open(cls, path: str | os.PathLike[str], writable: bool = False) -> MapStore:
        """Open an existing map; `writable` takes the writer lock (`MapLocked` if held)."""
        path = Path(path)
        if not path.is_dir():
            raise MapError(f"{path}: no map here (no such directory)")
        if not (path / DB_NAME).is_file():
            raise MapError(f"{path}: no map here (no {DB_NAME})")
        if not writable:
            return cls._open(path, None)
        if not (os.access(path, os.W_OK) and os.access(path / DB_NAME, os.W_OK)):
            raise MapError(f"{path}: the map is read-only here; open it read-only to search it")
        lock = WriterLock(path)
        try:
            return cls._open(path, lock)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _open(cls, path: Path, lock: WriterLock | None) -> MapStore:
        db = cls._connect(path, lock is not None)
        try:
            index, meta = cls._load(path, db, lock is not None)
        except BaseException:
            db.close()
            raise
        return cls(path, db, index, meta, lock)

    @staticmethod
    def _connect(path: Path, writable: bool) -> Database:
        can_write = writable or _can_write(path)
        file = path / DB_NAME
        try:
            if can_write:  # lets SQLite roll back a journal left by a crashed writer
                conn = sqlite3.connect(file, check_same_thread=False)
            else:
                conn = sqlite3.connect(
                    f"{file.resolve().as_uri()}?mode=ro", uri=True, check_same_thread=False
                )
            db = Database(conn)
            if not is_map_db(db):
                db.close()
                raise MapError(f"{path}: {DB_NAME} is not a map database")
        except sqlite3.Error as e:
            raise MapError(f"{path}: cannot read {DB_NAME} ({e})") from e
        return db

    @classmethod
    def _load(cls, path: Path, db: Database, writable: bool) -> tuple[faiss.Index, dict[str, Any]]:
        """Read a consistent (meta, rows, index) snapshot, finishing a committed change."""
        for attempt in range(_OPEN_RETRIES):
            try:
                with db.atomic():  # one read transaction: meta and rows from the same commit
                    meta = read_meta(db)
                    ids = cls._db_ids(db)
            except sqlite3.Error as e:
                raise MapError(f"{path}: cannot read {DB_NAME} ({e})") from e
            if meta.get("format_version", 0) > FORMAT_VERSION:
                raise MapError(f"{path}: map format {meta['format_version']} is newer than this")
            try:
                index = cls._read_generation(path, meta, writable)
                break
            except (OSError, ValueError) as e:
                problem = e.strerror if isinstance(e, OSError) else str(e)
                changed = read_meta(db)["index_generation"] != meta["index_generation"]
                if writable or not changed or attempt == _OPEN_RETRIES - 1:
                    raise MapError(f"{path}: {INDEX_NAME}: {problem}") from e
        if index.d != meta["dim"]:
            raise MapError(f"{path}: {INDEX_NAME} has dim {index.d}, map.db says {meta['dim']}")
        problem = cls._compare_ids(index_ids(index), ids)
        if problem:
            raise MapError(f"{path}: {problem}")
        return index, meta

    @staticmethod
    def _read_generation(path: Path, meta: dict[str, Any], writable: bool) -> faiss.Index:
        generation = meta["index_generation"]
        pending = _pending(path, generation)
        final = path / INDEX_NAME
        if writable:
            for stale in path.glob(f"{INDEX_NAME}.*.tmp"):
                if stale != pending:
                    stale.unlink()
            if pending.exists():
                os.replace(pending, final)
                _fsync_dir(path)
            return read_index(final, meta["index_sha256"], meta["index_bytes"])
        try:  # a reader takes a committed index where it lies ...
            return read_index(pending, meta["index_sha256"], meta["index_bytes"])
        except FileNotFoundError:  # ... unless it was never there or a writer renamed it
            return read_index(final, meta["index_sha256"], meta["index_bytes"])

    @staticmethod
    def _db_ids(db: Database) -> np.ndarray:
        rows = db.execute("select id from exemplars order by id")
        return np.fromiter((r[0] for r in rows), dtype=np.int64)

    @staticmethod
    def _compare_ids(index_side: np.ndarray, db_side: np.ndarray) -> str | None:
        if len(index_side) != len(db_side):
            return (
                f"{INDEX_NAME} holds {len(index_side)} vectors but {DB_NAME} "
                f"has {len(db_side)} exemplars"
            )
        if not np.array_equal(index_side, db_side):
            only = np.setdiff1d(index_side, db_side)
            return f"{INDEX_NAME} and {DB_NAME} disagree on ids (e.g. {only[:3].tolist()})"
        return None

    def _adopt_meta(self, user_meta: dict[str, Any], dim: int, index_type: str) -> None:
        """Check a re-`create`d map's settings against the stored ones; store new meta keys."""
        if self.dim != dim or self._meta["index_type"] != index_type:
            stored = (self.dim, self._meta["index_type"])
            raise MapError(
                f"{self.path}: existing map has (dim, index_type) {stored}, not {(dim, index_type)}"
            )
        for key, value in user_meta.items():
            if key in self._meta and self._meta[key] != value:
                raise MapError(
                    f"{self.path}: existing map has {key}={self._meta[key]!r}, not {value!r}"
                )
        new = {k: v for k, v in user_meta.items() if k not in self._meta}
        if new:
            with self._db.atomic():
                write_meta(self._db, new)
            self._meta.update(new)

    def close(self) -> None:
        """Close the database and release the writer lock (idempotent)."""
        self._db.close()
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> MapStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------------- properties

    @property
    def writable(self) -> bool:
        """Whether this store holds the writer lock."""
        return self._lock is not None

    @property
    def dim(self) -> int:
        """Length of every stored vector."""
        return int(self._meta["dim"])

    @property
    def fine_dim(self) -> int | None:
        """Values in each exemplar's fine descriptor; None: the map keeps none (made before
        they were, or without them)."""
        value = self._meta.get("fine_dim")
        return None if value is None else int(value)

    @property
    def meta(self) -> dict[str, Any]:
        """A copy of the `meta` table (the caller's keys and the store's own)."""
        return dict(self._meta)

    def __len__(self) -> int:
        return int(self._index.ntotal)

    def info(self) -> dict[str, Any]:
        """Meta plus the live state: path, exemplar count, index description, and whether this
        process may change the map (its directory and database are writable; `writable` is
        whether this store holds the writer lock)."""
        return {
            **self._meta,
            "path": str(self.path),
            "exemplars": len(self),
            "index": describe(self._index),
            "writable": _can_write(self.path),
        }

    # ----------------------------------------------------------------------------- changes

    def add(self, records: Sequence[Mapping[str, Any]], vectors: np.ndarray,
            fine: np.ndarray | None = None) -> list[int]:
        """Add exemplars (one record and one row of `vectors` (N, dim) each); return their ids.

        Records hold `name` (unique in the map) and optionally source, sha256, scene, room,
        x, y, z, yaw_deg, width, height. `fine` (N, fine_dim) is required in a map with a
        `fine_dim` and refused in one without. Nothing changes if any name is already taken.
        """
        self._check_writable()
        rows = check_records(self.path, records)
        x = checked_vectors(self.path, vectors, len(rows), self.dim)
        blobs = checked_fine(self.path, fine, len(rows), self.fine_dim)
        if not rows:
            return []
        names = [row["name"] for row in rows]
        taken = sorted({n for n, c in Counter(names).items() if c > 1})
        taken += sorted(row["name"] for row in rows_in(self._db, "name", set(names)))
        if taken:
            raise NameTaken(
                f"{self.path}: names already in the map or repeated: {listing(taken)}"
            )
        first = int(self._meta["next_id"])
        ids = np.arange(first, first + len(rows), dtype=np.int64)
        added = now()
        for row, i in zip(rows, ids, strict=True):
            row.update(id=int(i), added=added)
        updates: dict[str, Any] = {"next_id": first + len(rows)}
        n_after = len(self) + len(rows)
        wants_ivf = self._meta["index_type"] == "ivf"
        if wants_ivf and needs_training(n_after, self._meta.get("trained_n")):
            old_ids, old_x = all_vectors(self._index)
            all_x = np.concatenate([old_x, x]) if len(old_x) else x
            all_ids = np.concatenate([old_ids, ids])
            index = build_ivf(all_ids, all_x)
            nprobe = tune_nprobe(index, all_ids, all_x, int(self._meta.get("w", 1)))
            updates.update(nlist=index.nlist if nprobe else None, nprobe=nprobe, trained_n=n_after)
            if nprobe is None:  # IVF would not pay off: stay (or become) exact
                index = new_flat(self.dim)
                index.add_with_ids(all_x, all_ids)
        else:
            index = self._index
            index.add_with_ids(x, ids)
        def insert() -> None:
            self._db.table("exemplars").insert_all(rows)
            if blobs is not None:
                self._db.table(FINE).insert_all(
                    {"id": int(i), "data": blob} for i, blob in zip(ids, blobs))

        self._commit(index, insert, updates)
        if self._bands is not None:
            self._bands.add(ids, x)
        return ids.tolist()

    def remove(self, names: Iterable[str]) -> int:
        """Remove exemplars by name; return how many. Nothing changes if a name is unknown."""
        self._check_writable()
        names = list(dict.fromkeys(names))
        found = {row["name"]: row["id"] for row in rows_in(self._db, "name", names)}
        missing = [n for n in names if n not in found]
        if missing:
            raise UnknownExemplar(f"{self.path}: not in the map: {listing(missing)}")
        if not names:
            return 0
        ids = np.array(sorted(found.values()), dtype=np.int64)
        kept = [kept_path(self.path, row) for row in rows_in(self._db, "id", ids.tolist())]
        self._index.remove_ids(ids)

        tables = ["exemplars"] + ([FINE] if FINE in self._db.table_names() else [])

        def delete() -> None:
            for start in range(0, len(ids), 500):
                part = ids[start : start + 500].tolist()
                for table in tables:
                    self._db.table(table).delete_where(
                        f"id in ({', '.join('?' * len(part))})", part)

        self._commit(self._index, delete, {})
        if self._bands is not None:
            self._bands.remove(ids)
        for path in kept:  # after the commit: a failed removal keeps the images
            if path is not None:
                path.unlink(missing_ok=True)
        return len(ids)

    def keep_image(self, data: bytes, sha256: str) -> AbstractContextManager[str]:
        """The image kept in the map directory (`db.kept`) for the add in the block."""
        self._check_writable()
        return keeping(self.path, data, sha256)

    def kept_image(self, row: Mapping[str, Any]) -> Callable[[], bytes] | None:
        """Reads the kept image of a row added through the API; None for others."""
        path = kept_path(self.path, row)
        return None if path is None else path.read_bytes

    def _commit(
        self, index: faiss.Index, apply_rows: Callable[[], object], updates: dict[str, Any]
    ) -> None:
        """Make `index` and the row changes the map's new state, atomically (module docstring)."""
        generation = int(self._meta["index_generation"]) + 1
        pending = _pending(self.path, generation)
        try:
            sha, size = write_index(index, pending)
            _fsync_dir(self.path)
            updates = {
                **updates,
                "index_generation": generation,
                "index_sha256": sha,
                "index_bytes": size,
            }
            with self._db.atomic():
                apply_rows()
                write_meta(self._db, updates)
        except BaseException as e:
            if self._committed_generation() != generation:
                pending.unlink(missing_ok=True)
            self._index, self._meta = self._load(self.path, self._db, writable=True)
            self._bands = None
            if isinstance(e, (OSError, sqlite3.Error)):
                raise MapError(f"{self.path}: change not saved ({e})") from e
            raise
        self._index = index
        self._meta.update(updates)
        os.replace(pending, self.path / INDEX_NAME)
        _fsync_dir(self.path)

    def _committed_generation(self) -> int | None:
        try:
            return self.generation()
        except sqlite3.Error:
            return None

    def generation(self) -> int:
        """The index generation last committed to map.db (by any process): one indexed read.

        It differs from `meta["index_generation"]` once another process has changed the
        map, telling a long-lived reader to reopen it.
        """
        row = self._db.execute(
            "select value from meta where key = 'index_generation'"
        ).fetchone()
        return int(row[0])

    def snapshot(self) -> tuple[object, int]:
        """map.db's file and the generation of the snapshot this store holds."""
        return self._db_key, int(self._meta["index_generation"])

    def is_current(self) -> bool:
        """False once another process committed a change or swapped in a rebuilt map.db;
        True while nothing newer can be read (map.db moved away, a writer holds it)."""
        key = _db_key(self.path)
        if key is None:
            return True
        if key != self._db_key:
            return False
        try:
            return self.generation() == self._meta["index_generation"]
        except sqlite3.Error:
            return True

    def _check_writable(self) -> None:
        if not self.writable:
            raise MapError(f"{self.path}: the map is open read-only")

    # ----------------------------------------------------------------------------- queries

    def search(self, query_rolls: np.ndarray, k: int = 1,
               exclude: Iterable[int] = ()) -> list[Hit]:
        """Top-k exemplars for one query given as its R rolls (R, dim), best first.

        Distance to an exemplar is the minimum over rolls of the L2 distance; `Hit.best_roll`
        is the roll reaching it (CONVENTIONS.md: times 360 / w gives yaw_e - yaw_q).
        """
        return self.search_batch(one_query(self.path, query_rolls, self.dim), k, exclude)[0]

    def search_batch(self, queries: np.ndarray, k: int = 1,
                     exclude: Iterable[int] = ()) -> list[list[Hit]]:
        """`search` for B queries at once: `queries` is (B, R, dim); one list of hits each.
        Exemplars whose ids are in `exclude` are left out (fewer than k hits if few remain).

        On an exact index, each query row's nearest roll bands shortlist the exemplars, which
        are re-scored at all rolls (db/band_index.py); an IVF index searches FAISS at every
        row (db/index.py `search_rolls`). The bands are computed from the stored vectors at
        the first search and follow this store's adds and removals.
        """
        if len(self) == 0:
            raise MapEmpty(f"{self.path}: the map is empty; add exemplars before searching")
        q = checked_queries(self.path, queries, k, self.dim)
        exclude = np.fromiter(exclude, np.int64)
        w = int(self._meta.get("w", 1))
        if not is_ivf(self._index):
            if self._bands is None:
                self._bands = BandIndex.of(*all_vectors(self._index), w)
            return search_bands(self._bands, self._index, q, int(k), exclude)
        return search_rolls(self._index, q, int(k), self._meta.get("nprobe"), exclude)

    def get(self, keys: Iterable[int] | Iterable[str]) -> list[dict[str, Any]]:
        """Rows for the given ids or names, in the same order (`MapError` if one is missing)."""
        column, keys = key_column(self.path, keys)
        by_key = {row[column]: row for row in rows_in(self._db, column, set(keys))}
        missing = [k for k in keys if k not in by_key]
        if missing:
            raise UnknownExemplar(f"{self.path}: not in the map: {listing(missing)}")
        return [by_key[k] for k in keys]

    def fine(self, ids: Sequence[int]) -> np.ndarray | None:
        """(M, fine_dim) int8 fine descriptors of the exemplars ``ids``, in that order; None
        where the map keeps none, or lacks one of these (`verify` names it)."""
        if self.fine_dim is None or not len(ids):
            return None
        wanted = [int(i) for i in ids]
        found: dict[int, bytes] = {}
        for start in range(0, len(wanted), 500):
            part = sorted(set(wanted[start : start + 500]))
            marks = ", ".join("?" * len(part))
            found.update(self._db.execute(
                f"select id, data from {FINE} where id in ({marks})", part).fetchall())
        return fine_codes(found, wanted, self.fine_dim)

    def list(self) -> list[dict[str, Any]]:
        """Every exemplar row, by id."""
        return list(self._db.table("exemplars").rows_where(order_by="id"))

    def vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids, vectors) of every exemplar, ids sorted (the order of `list`)."""
        return all_vectors(self._index)

    def has_sha256(self, sha256: str) -> bool:
        """Whether an exemplar with this image sha256 is in the map."""
        return self.name_with_sha256(sha256) is not None

    def name_with_sha256(self, sha256: str) -> str | None:
        """The name of the exemplar with this image sha256, or None."""
        row = self._db.execute("select name from exemplars where sha256 = ? limit 1",
                               [sha256]).fetchone()
        return None if row is None else row[0]

    def verify(self) -> list[str]:
        """Check the map on disk and in memory; return the problems found (empty if none)."""
        problems: list[str] = []
        check = [r[0] for r in self._db.execute("pragma integrity_check")]
        if check != ["ok"]:
            problems.append(f"{DB_NAME} integrity check: {'; '.join(check[:3])}")
        with self._db.atomic():
            meta = read_meta(self._db)
            db_ids = self._db_ids(self._db)
        generation = meta["index_generation"]
        pending = _pending(self.path, generation)
        file = pending if pending.exists() else self.path / INDEX_NAME
        if not file.exists():
            problems.append(f"{INDEX_NAME} is missing")
        elif file.stat().st_size != meta["index_bytes"]:
            problems.append(
                f"{file.name} has {file.stat().st_size} bytes, expected {meta['index_bytes']}"
            )
        elif file_sha256(file) != meta["index_sha256"]:
            problems.append(f"{file.name} sha256 differs from the one in {DB_NAME}")
        if generation != self._meta["index_generation"]:
            problems.append(
                f"the map changed since it was opened (generation "
                f"{self._meta['index_generation']} -> {generation}); reopen it"
            )
        else:
            problem = self._compare_ids(index_ids(self._index), db_ids)
            if problem:
                problems.append(problem)
        if self._index.d != meta["dim"]:
            problems.append(f"index dim {self._index.d} differs from meta dim {meta['dim']}")
        if len(db_ids) and db_ids[-1] >= meta["next_id"]:
            problems.append(f"id {db_ids[-1]} is not below next_id {meta['next_id']}")
        if is_ivf(self._index) and not self._index.is_trained:
            problems.append("IVF index is not trained")
        problems += self._verify_fine(meta, db_ids)
        return problems + kept_problems(self.path, self.list())

    def _verify_fine(self, meta: dict[str, Any], db_ids: np.ndarray) -> list[str]:
        """Every exemplar's fine descriptor is there, whole, and no other is."""
        if meta.get("fine_dim") is None:
            return []
        if FINE not in self._db.table_names():
            return [f"{DB_NAME} has no {FINE} table, but fine_dim is {meta['fine_dim']}"]
        size = int(meta["fine_dim"]) * np.dtype(FINE_DTYPE).itemsize
        problems, seen = [], set()
        for i, data in self._db.execute(f"select id, data from {FINE} order by id"):
            seen.add(i)
            blob = data if isinstance(data, bytes) else b""
            if len(blob) != size:
                problems.append(f"exemplar id {i}: fine descriptor has {len(blob)} bytes, "
                                f"expected {size}")
        missing = sorted(set(db_ids.tolist()) - seen)
        orphans = sorted(seen - set(db_ids.tolist()))
        if missing:
            problems.append(f"{len(missing)} exemplar(s) without a fine descriptor (ids "
                            f"{listing(missing)}); rebuild the map (map build --rebuild)")
        if orphans:
            problems.append(f"{len(orphans)} fine descriptor(s) of no exemplar (ids "
                            f"{listing(orphans)})")
        return problems
