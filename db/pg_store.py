"""PgStore: a map in PostgreSQL with pgvector, shared by every process of a fleet.

The map argument is ``postgresql://user@host:port/db?map=NAME``: several maps live in one
database (``ocnn_maps``, one row a map; ``ocnn_exemplars`` and ``ocnn_images`` keyed by it).
Every other query parameter (``sslmode``, ``sslrootcert``, ``connect_timeout``, ...) goes to
libpq as it is; the password may come from the URI, ``PGPASSWORD`` or a ``.pgpass`` and
never appears in a message (`redact`). ``&replica=HOST:PORT`` sends the reads of a read-only
store to a streaming hot standby; writes always go to the primary.

Search. A descriptor of 20 x 160 values is too long for pgvector's indexes (2,000 at most),
and a query is the minimum over its rolls. So each exemplar also stores its roll band
(`db.roll_band`: the lowest harmonics along the roll axis, phases kept, 1,760 values, whose
L2 distance is a lower bound of the feature distance at one roll) in an IVFFlat index of the
map's rows (a partial index per map). Each of the query's rolls is searched for its
nearest bands, in one statement, and the nearest of those by band distance
(`db.roll_band.shortlist_sizes`) are re-scored exactly at all rolls from their stored
float32 descriptors (`db.hits.rescore`), as the embedded store does with its own. Nothing is
cached: each query reads the map as committed, so a process sees another's adds at its next
query without reloading. The index is built in one pass (k-means over the map's bands)
when a writer closes a map that has rows and no index (a new map after `map build`; a
writer's open rebuilds one a killed build left invalid), concurrently, so other maps'
writers go on; until then, and for bands too long to index, a search scans the map's bands
exactly. Later adds join their nearest list. (Schema version 1 stored the rotation-invariant
key, `db.roll_key`, instead; it drops the phases, and on large maps the exhaustive answer
fell outside its reach; the upgrade to version 2 replaces it.)

Changes. Every add and remove is one transaction that also bumps the map's generation; a
writer holds a session advisory lock on the map's name (`MapLocked` for a second writer),
which Postgres drops with the connection, so a writer killed with -9 leaves neither a lock
nor a partial exemplar. Images added through the API are kept in ``ocnn_images`` (bytea),
inserted in the add's transaction. A rebuild builds a staging map beside the old one and
swaps it in with one transaction (`replace_map`). The schema has a version
(``ocnn_schema``) and an upgrade path (`MIGRATIONS`, applied in order at a writable open).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import secrets
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl, quote, unquote, urlencode, urlsplit, urlunsplit

import numpy as np
import psycopg
from ocnn_cli.db.errors import (
    MapEmpty,
    MapError,
    MapLocked,
    MapUnavailable,
    NameTaken,
    UnknownExemplar,
    listing,
)
from ocnn_cli.db.hits import Hit, rescore
from ocnn_cli.db.inputs import (
    checked_fine,
    checked_queries,
    checked_vectors,
    fine_codes,
    key_column,
    one_query,
)
from ocnn_cli.db.interface import KEPT_IMAGES, kept_source
from ocnn_cli.db.roll_band import (
    MAX_DIMS,
    PER_ROLL,
    SHORTLIST,
    band_dims,
    band_frequencies,
    roll_band,
    shortlist_sizes,
)
from ocnn_cli.db.schema import (
    FINE_DTYPE,
    RECORD_FIELDS,
    check_records,
    check_user_meta,
    now,
    ocnn_version,
)
from psycopg import sql
from psycopg.adapt import Dumper
from psycopg.pq import Format

SCHEMA_VERSION = 2
# MIGRATIONS[v] takes the schema from version v to v + 1 (version 0: no ocnn tables yet).
MIGRATIONS: tuple[str | Callable[[psycopg.Connection], None], ...] = (
    """
    create extension if not exists vector;
    create table ocnn_schema (version integer not null);
    insert into ocnn_schema values (0);
    create table ocnn_maps (
        id serial primary key,
        name text not null unique,
        meta jsonb not null,
        generation bigint not null,
        epoch bigint not null,
        next_id bigint not null
    );
    create table ocnn_exemplars (
        map_id integer not null references ocnn_maps (id) on delete cascade,
        id bigint not null,
        name text not null,
        source text, sha256 text, scene text, room text,
        x double precision, y double precision, z double precision, yaw_deg double precision,
        width integer, height integer,
        added text not null,
        vector bytea not null,
        key vector not null,
        fine bytea,
        primary key (map_id, id),
        unique (map_id, name)
    );
    alter table ocnn_exemplars alter column vector set storage external;
    create index ocnn_exemplars_sha256 on ocnn_exemplars (map_id, sha256);
    create table ocnn_images (
        map_id integer not null references ocnn_maps (id) on delete cascade,
        sha256 text not null,
        data bytea not null,
        primary key (map_id, sha256)
    );
    """,
    lambda conn: _key_to_band(conn),
)
# The index: IVFFlat, sqrt(N) lists (k-means over the map's bands when it is built), each
# roll's search scanning the PROBES lists nearest it. Chosen on synthetic maps drawn from the
# validation split's descriptors (benchmarks/fleet.py scale; 10 bands a roll, 50 re-scored,
# 300 queries, 50,000 exemplars): 10 probes of 224 lists reached the exhaustive answer for
# every query (20 probes too, 1.7x slower). HNSW did not, at any setting tried: its graph
# left the exhaustive answer out of reach for 1.7% of queries at 10,000 exemplars with
# pgvector's defaults (m 16, ef_construction 64, ef_search 100), and at 50,000 for 3% with
# m 16 / 200, 0.33% to 1% with m 32 / 256 at ef_search 100 to 400, varying from build to
# build; it also took 20x longer to build (122 s against 6).
PROBES = 10
INDEX_MEMORY = "2GB"  # maintenance_work_mem of a build
INDEX_TYPE = "ivfflat"  # what `map info` calls the index: the bands' IVFFlat, then exact re-scoring
CONNECT_TIMEOUT_S = "5"
_MIGRATION_LOCK = 0x6F636E6E  # an advisory lock key ("ocnn"): one upgrade at a time
_ROW_COLUMNS = ("id", *RECORD_FIELDS, "added")
_SELECT_ROWS = ", ".join(_ROW_COLUMNS)
_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")
_OWN_PARAMS = ("map", "replica")


# --------------------------------------------------------------------------- the URI


@dataclass(frozen=True)
class Target:
    """A parsed map URI: libpq's part, the map's name, the replica, and what to hide."""

    conninfo: str  # the URI without ocnn's own parameters, for libpq
    map_name: str
    replica: tuple[str, str] | None  # (host, port)
    shown: str  # the URI without its password, for messages
    secrets: tuple[str, ...]  # passwords to scrub from any message

    def scrub(self, text: str) -> str:
        for secret in self.secrets:
            text = text.replace(secret, "***")
        return " ".join(text.split())

    def with_map(self, name: str) -> str:
        """The conninfo of another map of the same database, as a map URI."""
        parts = urlsplit(self.conninfo)
        query = urlencode([*parse_qsl(parts.query), ("map", name)], safe=":/")
        return urlunsplit(parts._replace(query=query))


def parse(uri: str) -> Target:
    """Split a map URI; `MapError` naming the problem (the URI shown without its password)."""
    parts = urlsplit(uri)
    params = parse_qsl(parts.query, keep_blank_values=True)
    password = unquote(parts.password) if parts.password else None
    hidden = [v for k, v in params if k == "password"] + ([password] if password else [])
    hidden += [os.environ["PGPASSWORD"]] if os.environ.get("PGPASSWORD") else []
    netloc = parts.netloc.rsplit("@", 1)[-1]
    if parts.username:
        netloc = f"{quote(unquote(parts.username), safe='')}@{netloc}"
    shown_params = [(k, v) for k, v in params if k != "password"]
    shown = urlunsplit(parts._replace(netloc=netloc, query=urlencode(shown_params, safe=":/")))
    own = dict((k, v) for k, v in params if k in _OWN_PARAMS)
    name = own.get("map", "")
    if not name:
        raise MapError(f"{shown}: no map named in the URI; add ?map=NAME")
    if len(name) > 63 or not set(name) <= _NAME_CHARS:
        raise MapError(f"{shown}: map name {name!r} must be 1-63 letters, digits, '_', '.' "
                       "or '-'")
    replica = None
    if "replica" in own:
        host, _, port = own["replica"].rpartition(":")
        if not host or not port.isdigit():
            raise MapError(f"{shown}: replica must be HOST:PORT, not {own['replica']!r}")
        replica = (host.strip("[]"), port)
    libpq = [(k, v) for k, v in params if k not in _OWN_PARAMS]
    if not any(k == "connect_timeout" for k, _ in libpq):
        libpq.append(("connect_timeout", CONNECT_TIMEOUT_S))
    if not any(k == "application_name" for k, _ in libpq):
        libpq.append(("application_name", "ocnn"))
    conninfo = urlunsplit(parts._replace(query=urlencode(libpq, safe=":/")))
    return Target(conninfo, name, replica, shown, tuple(s for s in hidden if s))


def redact(uri: str) -> str:
    """The URI without its password (what messages, `map info` and logs show)."""
    try:
        return parse(uri).shown
    except MapError as exc:
        return str(exc).split(": ", 1)[0]


# ---------------------------------------------------------------------- connections


class _VectorDumper(Dumper):
    """A band (float32 array) in pgvector's binary format: dims, 0, big-endian floats. The
    parameter's type comes from its ``::vector`` cast in the query."""

    format = Format.BINARY

    def dump(self, obj: _Vector) -> bytes:
        return struct.pack(">HH", len(obj.values), 0) + obj.values.astype(">f4").tobytes()


@dataclass(frozen=True)
class _Vector:
    values: np.ndarray


def _connect(target: Target, replica: bool = False) -> psycopg.Connection:
    where = {"host": target.replica[0], "port": target.replica[1]} if replica else {}
    try:
        conn = psycopg.connect(target.conninfo, autocommit=True, **where)
    except psycopg.OperationalError as exc:
        server = "replica" if replica else "database"
        raise MapUnavailable(f"{target.shown}: cannot reach the {server} "
                             f"({target.scrub(str(exc).splitlines()[0])})") from None
    except psycopg.Error as exc:  # a parameter libpq does not know, and the like
        raise MapError(f"{target.shown}: {target.scrub(str(exc))}") from None
    conn.adapters.register_dumper(_Vector, _VectorDumper)
    return conn


def _schema_version(conn: psycopg.Connection) -> int:
    if conn.execute("select to_regclass('ocnn_schema')").fetchone()[0] is None:
        return 0
    return int(conn.execute("select version from ocnn_schema").fetchone()[0])


def _upgrade(conn: psycopg.Connection, target: Target) -> None:
    """Bring the database's ocnn tables to `SCHEMA_VERSION` (one process at a time)."""
    if _schema_version(conn) == SCHEMA_VERSION:
        return
    with conn.transaction():
        conn.execute("select pg_advisory_xact_lock(%s)", [_MIGRATION_LOCK])
        version = _schema_version(conn)
        if version > SCHEMA_VERSION:
            raise MapError(f"{target.shown}: the database's ocnn schema is version {version}, "
                           f"newer than this ocnn's {SCHEMA_VERSION}; upgrade ocnn")
        try:
            for step in range(version, SCHEMA_VERSION):
                migration = MIGRATIONS[step]
                if callable(migration):
                    migration(conn)
                else:
                    conn.execute(migration)
                conn.execute("update ocnn_schema set version = %s", [step + 1])
        except psycopg.errors.FeatureNotSupported as exc:
            raise MapError(f"{target.shown}: pgvector is not installed on the server "
                           f"({target.scrub(str(exc))})") from None
        except psycopg.errors.InsufficientPrivilege as exc:
            raise MapError(f"{target.shown}: cannot create ocnn's tables or the vector "
                           f"extension ({target.scrub(str(exc))}); ask the database's "
                           "owner to run `create extension vector`") from None


def _checked_schema(conn: psycopg.Connection, target: Target, writable: bool) -> bool:
    """Whether ocnn's tables are there (upgraded first where this process may write)."""
    version = _schema_version(conn)
    if version > SCHEMA_VERSION:
        raise MapError(f"{target.shown}: the database's ocnn schema is version {version}, "
                       f"newer than this ocnn's {SCHEMA_VERSION}; upgrade ocnn")
    if version < SCHEMA_VERSION and writable:
        _upgrade(conn, target)
        return True
    if 0 < version < SCHEMA_VERSION:
        raise MapError(f"{target.shown}: the database's ocnn schema is version {version}; "
                       "open the map for writing once (e.g. `ocnn map build`) to upgrade it")
    return version == SCHEMA_VERSION


def _lock_key(name: str) -> psycopg.sql.Composable:
    return sql.SQL("hashtextextended({}, 0)").format(sql.Literal(f"ocnn-map:{name}"))


def _take_lock(conn: psycopg.Connection, target: Target, name: str) -> None:
    query = sql.SQL("select pg_try_advisory_lock({})").format(_lock_key(name))
    if not conn.execute(query).fetchone()[0]:
        raise MapLocked(f"{target.shown}: map is being written by another process; wait for "
                        "it to finish or open the map read-only")


class PgWriterLock:
    """A map's writer lock held on a connection of its own until `release`."""

    def __init__(self, uri: str) -> None:
        target = parse(uri)
        self._conn: psycopg.Connection | None = _connect(target)
        try:
            _take_lock(self._conn, target, target.map_name)
        except BaseException:
            self.release()
            raise

    def release(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


def map_exists(uri: str) -> bool:
    """Whether the database holds the map (`MapUnavailable` if it cannot be reached)."""
    target = parse(uri)
    with _connect(target) as conn:
        if _schema_version(conn) == 0:
            return False
        row = conn.execute("select 1 from ocnn_maps where name = %s", [target.map_name])
        return row.fetchone() is not None


# ---------------------------------------------------------------------------- the store


class PgStore:
    """An open database map. Make one with `PgStore.create` or `PgStore.open`; close it."""

    def __init__(self, target: Target, conn: psycopg.Connection | None, row: tuple,
                 writable: bool) -> None:
        self.path = target.shown
        self._target = target
        self._conn = conn  # the primary (None: connected when first needed)
        self._reader: psycopg.Connection | None = None  # the replica, when one is named
        self._writable = writable
        self._pending_images: dict[str, bytes] = {}
        self._map_id, meta, self._epoch = int(row[0]), row[1], int(row[2])
        self._meta = dict(meta)
        w = int(self._meta.get("w", 1))
        self._w = w
        self._frequencies = band_frequencies(w, self.dim // w)
        self._band_dims = band_dims(w, self.dim // w)
        self.per_roll = PER_ROLL  # bands a roll shortlists (the benchmark varies them)
        self.shortlist = SHORTLIST  # candidates re-scored
        self.probes = PROBES
        self._seen = -1  # the generation the last search or listing read

    # ----------------------------------------------------------------- opening and closing

    @classmethod
    def create(cls, uri: str, meta: Mapping[str, Any], dim: int, index_type: str = "flat",
               exist_ok: bool = False, fine_dim: int | None = None) -> PgStore:
        """Create an empty map (open for writing); ``exist_ok`` opens a matching one;
        ``fine_dim``: each exemplar keeps a fine descriptor (int8) of that many values."""
        target = parse(uri)
        if index_type != "flat":
            raise MapError(f"{target.shown}: a database map indexes the roll bands with IVFFlat "
                           f"and re-scores exactly; index_type {index_type!r} is for "
                           "directory maps")
        if not isinstance(dim, int) or dim < 1:
            raise MapError(f"{target.shown}: dim must be a positive integer, not {dim!r}")
        if fine_dim is not None and (not isinstance(fine_dim, int) or fine_dim < 1):
            raise MapError(f"{target.shown}: fine_dim must be a positive integer, not "
                           f"{fine_dim!r}")
        user_meta = check_user_meta(target.shown, meta)
        w = user_meta.get("w", 1)
        if not isinstance(w, int) or w < 1 or dim % w:
            raise MapError(f"{target.shown}: meta w (descriptor columns) must divide dim "
                           f"{dim}, not {w!r}")
        conn = _connect(target)
        try:
            _checked_schema(conn, target, writable=True)
            _take_lock(conn, target, target.map_name)
            stored = {**user_meta, "format_version": SCHEMA_VERSION, "dim": dim,
                      "fine_dim": fine_dim,
                      "index_type": INDEX_TYPE, "ocnn_version": ocnn_version(),
                      "created": now()}
            with conn.transaction():
                found = conn.execute("select id from ocnn_maps where name = %s",
                                     [target.map_name]).fetchone()
                if found is None:
                    conn.execute(
                        "insert into ocnn_maps (name, meta, generation, epoch, next_id) "
                        "values (%s, %s, 1, 1, 0)", [target.map_name, json.dumps(stored)])
            if found is not None and not exist_ok:
                raise MapError(f"{target.shown}: a map already exists here")
            store = cls(target, conn, _map_row(conn, target), writable=True)
        except BaseException:
            conn.close()
            raise
        if found is not None:
            try:
                store._adopt_meta(user_meta, dim)
            except BaseException:
                store.close()
                raise
        return store

    @classmethod
    def open(cls, uri: str, writable: bool = False) -> PgStore:
        """Open an existing map; ``writable`` takes the writer lock (`MapLocked` if held)."""
        target = parse(uri)
        replica = target.replica is not None and not writable  # it alone serves the reads
        conn = _connect(target, replica)
        try:
            if not _checked_schema(conn, target, writable):
                raise MapError(f"{target.shown}: no map here (the database has no ocnn maps)")
            if writable:
                _take_lock(conn, target, target.map_name)
            store = cls(target, None if replica else conn, _map_row(conn, target), writable)
            if writable:  # one a killed build left without its index
                _ensure_band_index(conn, store._map_id, store._band_dims)
        except BaseException:
            conn.close()
            raise
        store._reader = conn if replica else None
        return store

    def _adopt_meta(self, user_meta: dict[str, Any], dim: int) -> None:
        if self.dim != dim:
            raise MapError(f"{self.path}: existing map has dim {self.dim}, not {dim}")
        for key, value in user_meta.items():
            if key in self._meta and self._meta[key] != value:
                raise MapError(f"{self.path}: existing map has {key}={self._meta[key]!r}, "
                               f"not {value!r}")
        new = {k: v for k, v in user_meta.items() if k not in self._meta}
        if new:
            with self._changing() as conn:
                conn.execute("update ocnn_maps set meta = meta || %s, epoch = epoch + 1, "
                             "generation = generation + 1 where id = %s",
                             [json.dumps(new), self._map_id])
            self._meta.update(new)
            self._epoch += 1

    def close(self) -> None:
        """Build the band index if a writer leaves the map without one (module docstring),
        then close the connections (which drops the writer lock); idempotent."""
        if self._writable and self._conn is not None and not self._conn.broken:
            try:
                _ensure_band_index(self._conn, self._map_id, self._band_dims)
            except psycopg.OperationalError:
                pass  # the database went away: the next writer builds it
        for conn in (self._conn, self._reader):
            if conn is not None:
                conn.close()
        self._conn = self._reader = None

    def __enter__(self) -> PgStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --------------------------------------------------------------------- connections

    def _connection(self, read: bool) -> psycopg.Connection:
        """A live connection: the replica for a read-only store's reads, else the primary;
        a broken one is opened again (a writer's is not: its lock went with it)."""
        replica = read and self._target.replica is not None and not self._writable
        conn = self._reader if replica else self._conn
        if conn is not None and not conn.closed and not conn.broken:
            return conn
        if self._writable:
            raise MapUnavailable(f"{self.path}: the connection to the database was lost "
                                 "during a change; reopen the map")
        conn = _connect(self._target, replica)
        if replica:
            self._reader = conn
        else:
            self._conn = conn
        return conn

    @contextmanager
    def _reading(self, snapshot: bool = False) -> Iterator[psycopg.Connection]:
        """A connection for reads (one repeatable-read snapshot with ``snapshot``); a lost
        database is `MapUnavailable`."""
        try:
            conn = self._connection(read=True)
            if snapshot:
                with conn.transaction():
                    conn.execute("set transaction isolation level repeatable read, read only")
                    yield conn
            else:
                yield conn
        except psycopg.OperationalError as exc:
            raise self._unavailable(exc) from None

    @contextmanager
    def _changing(self) -> Iterator[psycopg.Connection]:
        """One transaction on the primary under the writer lock; the generation grows."""
        if not self._writable:
            raise MapError(f"{self.path}: the map is open read-only")
        try:
            conn = self._connection(read=False)
            with conn.transaction():
                yield conn
                conn.execute("update ocnn_maps set generation = generation + 1 where id = %s",
                             [self._map_id])
        except psycopg.OperationalError as exc:
            raise self._unavailable(exc) from None

    def _unavailable(self, exc: Exception) -> MapUnavailable:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return MapUnavailable(f"{self.path}: the database is unavailable "
                              f"({self._target.scrub(why)}); retry")

    # ------------------------------------------------------------------------- properties

    @property
    def writable(self) -> bool:
        return self._writable

    @property
    def dim(self) -> int:
        return int(self._meta["dim"])

    @property
    def fine_dim(self) -> int | None:
        value = self._meta.get("fine_dim")
        return None if value is None else int(value)

    @property
    def meta(self) -> dict[str, Any]:
        """A copy of the map's meta (the caller's keys and the store's own)."""
        return dict(self._meta)

    def __len__(self) -> int:
        with self._reading() as conn:
            return int(conn.execute("select count(*) from ocnn_exemplars where map_id = %s",
                                    [self._map_id]).fetchone()[0])

    def info(self) -> dict[str, Any]:
        """Meta plus the live state: exemplars, generation, next id, the index, and whether
        this process may change the map (it reaches a primary that accepts writes)."""
        with self._reading(snapshot=True) as conn:
            count = conn.execute("select count(*) from ocnn_exemplars where map_id = %s",
                                 [self._map_id]).fetchone()[0]
            generation, next_id = conn.execute(
                "select generation, next_id from ocnn_maps where id = %s",
                [self._map_id]).fetchone()
            indexed = self._band_dims <= MAX_DIMS and _index_state(conn, self._map_id)
        scan = f"IVFFlat ({self.probes} lists probed a roll)" if indexed else "exact scan"
        index = (f"{scan} on the {self._band_dims}-d roll band, {self.per_roll} a roll, top "
                 f"{self.shortlist} re-scored exactly")
        return {**self._meta, "path": self.path, "exemplars": int(count),
                "index": index, "index_generation": int(generation),
                "next_id": int(next_id), "writable": self._writable or self._primary_writes()}

    def _primary_writes(self) -> bool:
        try:
            conn = self._connection(read=False)
            return not conn.execute("select pg_is_in_recovery()").fetchone()[0]
        except (psycopg.Error, MapError):
            return False

    # ----------------------------------------------------------------------------- changes

    def add(self, records: Sequence[Mapping[str, Any]], vectors: np.ndarray,
            fine: np.ndarray | None = None) -> list[int]:
        """Add exemplars (one record and one row of ``vectors`` each, and of ``fine`` in a map
        with a ``fine_dim``) in one transaction, with the images kept for them
        (`keep_image`); nothing changes if a name is taken."""
        if not self._writable:
            raise MapError(f"{self.path}: the map is open read-only")
        rows = check_records(self.path, records)
        x = checked_vectors(self.path, vectors, len(rows), self.dim)
        blobs = checked_fine(self.path, fine, len(rows), self.fine_dim) or [None] * len(rows)
        if not rows:
            return []
        names = [row["name"] for row in rows]
        taken = sorted({n for n, c in Counter(names).items() if c > 1})
        bands = roll_band(x.reshape(len(x), self._w, -1), self._frequencies)
        with self._changing() as conn:
            taken += sorted(r[0] for r in conn.execute(
                "select name from ocnn_exemplars where map_id = %s and name = any(%s)",
                [self._map_id, names]))
            if taken:
                raise NameTaken(f"{self.path}: names already in the map or repeated: "
                                f"{listing(taken)}")
            first = conn.execute(
                "update ocnn_maps set next_id = next_id + %s where id = %s "
                "returning next_id - %s", [len(rows), self._map_id, len(rows)]).fetchone()[0]
            added = now()
            ids = list(range(int(first), int(first) + len(rows)))
            self._insert(conn, [
                [self._map_id, i, *(row[f] for f in RECORD_FIELDS), added,
                 vector.tobytes(), blob, _Vector(band)]
                for i, row, vector, blob, band in zip(ids, rows, x, blobs, bands, strict=True)])
            kept = [(row["sha256"], self._pending_images[row["sha256"]]) for row in rows
                    if row.get("sha256") in self._pending_images
                    and (row.get("source") or "").startswith(f"{KEPT_IMAGES}/")]
            if kept:
                with conn.cursor() as cur:
                    cur.executemany(
                        "insert into ocnn_images (map_id, sha256, data) values (%s, %s, %s) "
                        "on conflict do nothing", [[self._map_id, s, d] for s, d in kept])
        return ids

    def _insert(self, conn: psycopg.Connection, values: list[list[Any]]) -> None:
        columns = ", ".join(("map_id", "id", *RECORD_FIELDS, "added", "vector", "fine", "band"))
        marks = ", ".join(["%s"] * (len(RECORD_FIELDS) + 5) + ["%b::vector"])
        with conn.cursor() as cur:
            cur.executemany(f"insert into ocnn_exemplars ({columns}) values ({marks})", values)

    def remove(self, names: Iterable[str]) -> int:
        """Remove exemplars by name, and their kept images, in one transaction; nothing
        changes if a name is unknown."""
        names = list(dict.fromkeys(names))
        if not names:
            return 0
        with self._changing() as conn:
            gone = conn.execute(
                "delete from ocnn_exemplars where map_id = %s and name = any(%s) "
                "returning name, sha256", [self._map_id, names]).fetchall()
            missing = sorted(set(names) - {name for name, _ in gone})
            if missing:
                raise UnknownExemplar(f"{self.path}: not in the map: {listing(missing)}")
            conn.execute(
                "delete from ocnn_images i where i.map_id = %s and i.sha256 = any(%s) and "
                "not exists (select 1 from ocnn_exemplars e where e.map_id = i.map_id and "
                "e.sha256 = i.sha256)", [self._map_id, [sha for _, sha in gone]])
        return len(gone)

    @contextmanager
    def keep_image(self, data: bytes, sha256: str) -> Iterator[str]:
        """The image goes into ``ocnn_images`` with the rows of the `add` in the block, in
        its transaction: a failed or killed add keeps nothing."""
        if not self._writable:
            raise MapError(f"{self.path}: the map is open read-only")
        self._pending_images[sha256] = data
        try:
            yield kept_source(sha256, data)
        finally:
            self._pending_images.pop(sha256, None)

    def kept_image(self, row: Mapping[str, Any]) -> Callable[[], bytes] | None:
        """Reads the kept image of a row added through the API from the database (over a
        connection of its own: the store may be closed by then); None for others."""
        if not (row.get("source") or "").startswith(f"{KEPT_IMAGES}/"):
            return None
        target, map_name, sha = self._target, self._target.map_name, row["sha256"]

        def read() -> bytes:
            with _connect(target) as conn:
                found = conn.execute(
                    "select i.data from ocnn_images i join ocnn_maps m on m.id = i.map_id "
                    "where m.name = %s and i.sha256 = %s", [map_name, sha]).fetchone()
            if found is None:
                raise FileNotFoundError(f"{row['source']}: not in the database")
            return bytes(found[0])

        return read

    # ----------------------------------------------------------------------------- queries

    def generation(self) -> int:
        """The generation last committed (by any process): one indexed read."""
        with self._reading() as conn:
            row = conn.execute("select generation from ocnn_maps where id = %s",
                               [self._map_id]).fetchone()
        return -1 if row is None else int(row[0])

    def snapshot(self) -> tuple[object, int]:
        """The map and the generation the last search or listing read."""
        return self._map_id, self._seen

    def _note_generation(self, conn: psycopg.Connection) -> None:
        row = conn.execute("select generation from ocnn_maps where id = %s",
                           [self._map_id]).fetchone()
        self._seen = -1 if row is None else int(row[0])

    def is_current(self) -> bool:
        """False once the map was rebuilt or its meta changed (reopen it); rows need no
        reloading: every query reads them as committed."""
        with self._reading() as conn:
            row = conn.execute("select id, epoch from ocnn_maps where name = %s",
                               [self._target.map_name]).fetchone()
        return row is None or (int(row[0]), int(row[1])) == (self._map_id, self._epoch)

    def search(self, query_rolls: np.ndarray, k: int = 1,
               exclude: Iterable[int] = ()) -> list[Hit]:
        """Top-k exemplars for one query given as its R rolls (R, dim), best first."""
        return self.search_batch(one_query(self.path, query_rolls, self.dim), k, exclude)[0]

    def search_batch(self, queries: np.ndarray, k: int = 1,
                     exclude: Iterable[int] = ()) -> list[list[Hit]]:
        """Top-k for B queries (B, R, dim) by min-over-rolls distance: each roll's
        `per_roll` nearest bands from SQL, the `shortlist` nearest of those re-scored
        exactly at all rolls (module docstring)."""
        q = checked_queries(self.path, queries, k, self.dim)
        excluded = sorted({int(i) for i in exclude})
        per_roll, depth = shortlist_sizes(int(k), self.per_roll, self.shortlist)
        bands = roll_band(q.reshape(*q.shape[:2], self._w, -1), self._frequencies)
        query = self._band_query(q.shape[1])
        results: list[list[Hit]] = []
        with self._reading(snapshot=True) as conn:
            self._note_generation(conn)  # in the snapshot the rows are read in
            # the index, never a scan and sort of every band, which pgvector's rough
            # index costs chose on maps of a few thousand (6x slower at 3,000 exemplars,
            # reading each band from TOAST); a map without an index is still scanned
            conn.execute("select set_config('ivfflat.probes', %s, true), "
                         "set_config('enable_seqscan', 'off', true), "
                         "set_config('enable_bitmapscan', 'off', true), "
                         "set_config('enable_sort', 'off', true)", [str(self.probes)])
            for rolls, roll_bands in zip(q, bands):
                params = {"excluded": excluded, "per_roll": per_roll, "depth": depth,
                          **{f"q{r}": _Vector(b) for r, b in enumerate(roll_bands)}}
                ids = [r[0] for r in conn.execute(query, params).fetchall()]
                found = conn.execute("select id, vector from ocnn_exemplars where map_id = %s "
                                     "and id = any(%s)", [self._map_id, ids]).fetchall()
                if not found:
                    if not results and not self._any_rows(conn):
                        raise MapEmpty(f"{self.path}: the map is empty; add exemplars "
                                       "before searching")
                    results.append([])
                    continue
                ids = np.array([r[0] for r in found], np.int64)
                stored = np.stack([np.frombuffer(r[1], np.float32) for r in found])
                results.append(rescore(rolls, ids, stored, int(k)))
        return results

    def _band_query(self, rolls: int) -> sql.Composed:
        """One statement for a query of ``rolls`` rows: each row's nearest bands (the index's
        order), merged by their nearest band distance: the candidates' ids."""
        nearest = " union all ".join(
            f"(select id, band::vector({{dims}}) <-> %(q{r})b::vector({{dims}}) as d from "
            f"ocnn_exemplars where map_id = {{map}} and id <> all(%(excluded)s) order by "
            f"band::vector({{dims}}) <-> %(q{r})b::vector({{dims}}) limit %(per_roll)s)"
            for r in range(rolls))
        return sql.SQL(
            "select id from (" + nearest + ") c group by id order by min(d), id "
            "limit %(depth)s").format(
                dims=sql.Literal(self._band_dims), map=sql.Literal(self._map_id))

    def _any_rows(self, conn: psycopg.Connection) -> bool:
        return conn.execute("select exists (select 1 from ocnn_exemplars where map_id = %s)",
                            [self._map_id]).fetchone()[0]

    def get(self, keys: Iterable[int] | Iterable[str]) -> list[dict[str, Any]]:
        """Rows for the given ids or names, in the same order (`UnknownExemplar` if one is
        missing)."""
        column, keys = key_column(self.path, keys)
        with self._reading() as conn:
            found = self._rows(conn, sql.SQL("and {} = any(%s)").format(sql.Identifier(column)),
                               [keys])
        by_key = {row[column]: row for row in found}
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
        with self._reading() as conn:
            found = dict(conn.execute("select id, fine from ocnn_exemplars where map_id = %s "
                                      "and id = any(%s)", [self._map_id, wanted]).fetchall())
        return fine_codes(found, wanted, self.fine_dim)

    def _rows(self, conn: psycopg.Connection, where: sql.Composable,
              params: list[Any]) -> list[dict[str, Any]]:
        query = sql.SQL("select {} from ocnn_exemplars where map_id = %s {} order by id").format(
            sql.SQL(_SELECT_ROWS), where)
        cur = conn.execute(query, [self._map_id, *params])
        return [dict(zip(_ROW_COLUMNS, r)) for r in cur]

    def list(self) -> list[dict[str, Any]]:
        """Every exemplar row, by id."""
        with self._reading(snapshot=True) as conn:
            self._note_generation(conn)
            return self._rows(conn, sql.SQL(""), [])

    def vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids, vectors) of every exemplar, ids sorted."""
        with self._reading() as conn:
            found = conn.execute("select id, vector from ocnn_exemplars where map_id = %s "
                                 "order by id", [self._map_id]).fetchall()
        ids = np.array([r[0] for r in found], np.int64)
        if not found:
            return ids, np.empty((0, self.dim), np.float32)
        return ids, np.stack([np.frombuffer(r[1], np.float32) for r in found])

    def has_sha256(self, sha256: str) -> bool:
        return self.name_with_sha256(sha256) is not None

    def name_with_sha256(self, sha256: str) -> str | None:
        """The name of the exemplar with this image sha256, or None."""
        with self._reading() as conn:
            row = conn.execute("select name from ocnn_exemplars where map_id = %s and "
                               "sha256 = %s limit 1", [self._map_id, sha256]).fetchone()
        return None if row is None else row[0]

    def verify(self) -> list[str]:
        """Check the map in one snapshot: every vector's length, every band against its
        vector, ids below next_id, the band index, and the kept images."""
        problems: list[str] = []
        with self._reading(snapshot=True) as conn:
            row = conn.execute("select id, next_id from ocnn_maps where name = %s",
                               [self._target.map_name]).fetchone()
            if row is None or row[0] != self._map_id:
                return ["the map was removed or rebuilt since it was opened; reopen it"]
            next_id = int(row[1])
            bad = conn.execute(
                "select name from ocnn_exemplars where map_id = %s and (length(vector) <> %s "
                "or vector_dims(band) <> %s or id >= %s) order by id limit 6",
                [self._map_id, 4 * self.dim, self._band_dims, next_id]).fetchall()
            if self.fine_dim is not None:
                short = conn.execute(
                    "select name from ocnn_exemplars where map_id = %s and (fine is null or "
                    "length(fine) <> %s) order by id limit 6",
                    [self._map_id, self.fine_dim * np.dtype(FINE_DTYPE).itemsize]).fetchall()
                if short:
                    problems.append("exemplars without a whole fine descriptor: "
                                    f"{listing([r[0] for r in short])}; rebuild the map "
                                    "(map build --rebuild)")
            if bad:
                problems.append(f"exemplars with a vector of the wrong size, a band of "
                                f"the wrong dims or an id not below next_id {next_id}: "
                                f"{listing([r[0] for r in bad])}")
            wrong: list[str] = []
            cur = conn.cursor(name="ocnn_verify")
            cur.execute("select name, vector, band::real[] from ocnn_exemplars where "
                        "map_id = %s and length(vector) = %s order by id",
                        [self._map_id, 4 * self.dim])
            while chunk := cur.fetchmany(500):
                x = np.stack([np.frombuffer(r[1], np.float32) for r in chunk])
                stored = np.array([r[2] for r in chunk], np.float32)
                again = roll_band(x.reshape(len(x), self._w, -1), self._frequencies)
                off = np.abs(again - stored).max(axis=1) > 1e-5
                wrong += [r[0] for r, o in zip(chunk, off) if o]
            cur.close()
            if wrong:
                problems.append(f"bands that do not match their vectors: {listing(wrong)}")
            if self._band_dims <= MAX_DIMS and _index_state(conn, self._map_id) is False:
                problems.append(f"the band index {_index_name(self._map_id)} is invalid (a "
                                "build was interrupted); open the map for writing once (e.g. "
                                "`map build`) to build it again")
            lost = conn.execute(
                "select name, source from ocnn_exemplars e where map_id = %s and source like "
                "%s and not exists (select 1 from ocnn_images i where i.map_id = e.map_id and "
                "i.sha256 = e.sha256) order by id", [self._map_id, f"{KEPT_IMAGES}/%"])
            problems += [f"{name!r}: its kept image {source} is missing, so a rebuild cannot "
                         "keep it" for name, source in lost]
            orphans = conn.execute(
                "select sha256 from ocnn_images i where map_id = %s and not exists (select 1 "
                "from ocnn_exemplars e where e.map_id = i.map_id and e.sha256 = i.sha256)",
                [self._map_id])
            problems += [f"{KEPT_IMAGES}/{sha}: a kept image no exemplar uses; remove it"
                         for (sha,) in orphans]
        return problems


def _index_name(map_id: int) -> str:
    return f"ocnn_band_{map_id}"


def _create_band_index(conn: psycopg.Connection, map_id: int, dims: int,
                       concurrently: bool = False) -> None:
    """The map's IVFFlat index on its rows' bands (a partial index: one a map; sqrt(N)
    lists, from the rows there are); ``concurrently`` lets other maps' writers go on
    meanwhile (outside a transaction only)."""
    if dims > MAX_DIMS:
        return
    rows = conn.execute("select count(*) from ocnn_exemplars where map_id = %s",
                        [map_id]).fetchone()[0]
    conn.execute(sql.SQL("set maintenance_work_mem = {}").format(sql.Literal(INDEX_MEMORY)))
    try:
        conn.execute(sql.SQL(
            "create index {how} {name} on ocnn_exemplars using ivfflat ((band::vector({dims})) "
            "vector_l2_ops) with (lists = {lists}) where map_id = {map}"
        ).format(how=sql.SQL("concurrently" if concurrently else ""),
                 name=sql.Identifier(_index_name(map_id)), dims=sql.Literal(dims),
                 lists=sql.Literal(max(1, round(math.sqrt(rows)))), map=sql.Literal(map_id)))
    finally:
        conn.execute("reset maintenance_work_mem")


def _index_state(conn: psycopg.Connection, map_id: int) -> bool | None:
    """Whether the map's band index is valid (None: there is none)."""
    row = conn.execute("select i.indisvalid from pg_index i join pg_class c on c.oid = "
                       "i.indexrelid where c.relname = %s", [_index_name(map_id)]).fetchone()
    return None if row is None else bool(row[0])


def _ensure_band_index(conn: psycopg.Connection, map_id: int, dims: int,
                       concurrently: bool = True) -> None:
    """Build the map's band index if it has rows and no valid index (a build that was
    killed leaves an invalid one, dropped first); not ``concurrently`` inside a
    transaction."""
    if dims > MAX_DIMS or _index_state(conn, map_id):
        return
    if not conn.execute("select exists (select 1 from ocnn_exemplars where map_id = %s)",
                        [map_id]).fetchone()[0]:
        return
    conn.execute(sql.SQL("drop index {} if exists {}").format(
        sql.SQL("concurrently" if concurrently else ""), sql.Identifier(_index_name(map_id))))
    _create_band_index(conn, map_id, dims, concurrently)


def _key_to_band(conn: psycopg.Connection) -> None:
    """Schema 1 -> 2: each exemplar's roll key gives way to its roll band (computed here from
    its vector), under a new index a map. A new column, not the key's rewritten: an index
    built in the transaction also reads the rows' old versions."""
    conn.execute("alter table ocnn_exemplars add column band vector")
    maps = [(map_id, int(meta.get("w", 1)), int(meta["dim"]) // int(meta.get("w", 1)))
            for map_id, meta in conn.execute("select id, meta from ocnn_maps").fetchall()]
    for map_id, w, d in maps:
        conn.execute(sql.SQL("drop index if exists {}").format(
            sql.Identifier(f"ocnn_key_{map_id}")))
        frequencies = band_frequencies(w, d)
        ids = [r[0] for r in conn.execute("select id from ocnn_exemplars where map_id = %s",
                                          [map_id])]
        for start in range(0, len(ids), 1000):
            rows = conn.execute("select id, vector from ocnn_exemplars where map_id = %s and "
                                "id = any(%s)", [map_id, ids[start:start + 1000]]).fetchall()
            x = np.stack([np.frombuffer(r[1], np.float32) for r in rows])
            bands = roll_band(x.reshape(len(x), w, d), frequencies)
            with conn.cursor() as cur:
                cur.executemany("update ocnn_exemplars set band = %b::vector where map_id = %s "
                                "and id = %s", [[_Vector(b), map_id, r[0]]
                                                for r, b in zip(rows, bands, strict=True)])
    conn.execute("alter table ocnn_exemplars drop column key")
    conn.execute("alter table ocnn_exemplars alter column band set not null")
    for map_id, w, d in maps:  # (an empty map gets its index when a writer fills it)
        _ensure_band_index(conn, map_id, band_dims(w, d), concurrently=False)


def _map_row(conn: psycopg.Connection, target: Target) -> tuple:
    row = conn.execute("select id, meta, epoch from ocnn_maps where name = %s",
                       [target.map_name]).fetchone()
    if row is None:
        raise MapError(f"{target.shown}: no map here (the database has no map "
                       f"{target.map_name!r})")
    return row


def _drop_map(conn: psycopg.Connection, map_id: int) -> None:
    conn.execute(sql.SQL("drop index if exists {}").format(sql.Identifier(_index_name(map_id))))
    conn.execute("delete from ocnn_maps where id = %s", [map_id])


@contextmanager
def staging(uri: str) -> Iterator[str]:
    """A new map beside ``uri``'s, named ``NAME.rebuild-HASH-XXXX``, for a rebuild (the caller
    holds the map's writer lock); dropped at the end, as are the ones a killed rebuild left."""
    target = parse(uri)
    own = hashlib.sha256(target.map_name.encode()).hexdigest()[:8]  # this map's, not another's
    prefix = f"{target.map_name[:32]}.rebuild-{own}-"
    with _connect(target) as conn, conn.transaction():
        for (map_id,) in conn.execute("select id from ocnn_maps where name like %s",
                                      [prefix.replace("_", r"\_") + "%"]).fetchall():
            _drop_map(conn, map_id)
    name = prefix + secrets.token_hex(4)
    try:
        yield target.with_map(name)
    finally:
        with _connect(target) as conn, conn.transaction():
            row = conn.execute("select id from ocnn_maps where name = %s", [name]).fetchone()
            if row is not None:
                _drop_map(conn, row[0])


def replace_map(new: str, uri: str) -> None:
    """Make the finished map ``new`` the map at ``uri`` in one transaction: the old map's
    rows go, its kept images that the new rows use move over, and the new map takes its name
    and a generation above the old one's."""
    target, staged = parse(uri), parse(new)
    with _connect(target) as conn, conn.transaction():
        old = conn.execute("select id, generation, epoch from ocnn_maps where name = %s "
                           "for update", [target.map_name]).fetchone()
        if old is not None:  # the kept images the new map's rows still use come along
            conn.execute(
                "insert into ocnn_images (map_id, sha256, data) select n.id, i.sha256, i.data "
                "from ocnn_images i, ocnn_maps n where i.map_id = %s and n.name = %s and "
                "exists (select 1 from ocnn_exemplars e where e.map_id = n.id and "
                "e.sha256 = i.sha256) on conflict do nothing", [old[0], staged.map_name])
            _drop_map(conn, old[0])
        generation, epoch = (int(old[1]) + 1, int(old[2]) + 1) if old else (1, 1)
        done = conn.execute("update ocnn_maps set name = %s, generation = greatest(generation, "
                            "%s), epoch = %s where name = %s",
                            [target.map_name, generation, epoch, staged.map_name])
        if done.rowcount != 1:
            raise MapError(f"{staged.shown}: the rebuilt map is gone; the map is as it was")
