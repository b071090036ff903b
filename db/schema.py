"""The SQLite side of a map: tables, the meta key/value store, and record validation.

`exemplars` has one row a stored vector (`id` = the FAISS id); `meta` maps a key to a JSON
value, holding the caller's keys (model, variant, w, d, ...) and the store's own (dim,
index_type, index_generation, index_sha256, ...). `fine` holds one blob an exemplar (`id` as
in `exemplars`), its fine descriptor as `fine_dim` int8 codes (the caller's quantisation), in a map
created with a `fine_dim` (older maps have no such table). `sqlite3 map.db` shows them all. The
record and meta rules (`check_records`, `check_user_meta`, `now`) are both stores'.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from ocnn_cli.db.errors import MapError
from sqlite_utils import Database

FORMAT_VERSION = 1
FINE = "fine"  # the table of the exemplars' fine descriptors
FINE_DTYPE = "i1"  # how a fine descriptor is stored: int8 codes, a quarter of float32
_TEXT = ("name", "source", "sha256", "scene", "room")
_REAL = ("x", "y", "z", "yaw_deg")
_INT = ("width", "height")
RECORD_FIELDS = _TEXT + _REAL + _INT
COLUMNS: dict[str, type] = {
    "id": int,
    **{c: str for c in _TEXT},
    **{c: float for c in _REAL},
    **{c: int for c in _INT},
    "added": str,
}
# Meta keys the store owns; a caller's meta may not set them.
RESERVED_META = frozenset(
    {
        "format_version",
        "dim",
        "fine_dim",
        "index_type",
        "ocnn_version",
        "created",
        "next_id",
        "index_generation",
        "index_sha256",
        "index_bytes",
        "nlist",
        "nprobe",
        "trained_n",
    }
)
_IN_CHUNK = 500  # values per `IN (...)` query, well under SQLite's variable limit


def now() -> str:
    """The time a map or a row is made, as both stores record it."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def ocnn_version() -> str:
    """The installed ocnn's version, recorded in a new map's meta."""
    try:
        return version("ocnn")
    except PackageNotFoundError:
        return "unknown"


def create_schema(db: Database) -> None:
    """Create the `exemplars` and `meta` tables and their indexes."""
    exemplars = db.table("exemplars")
    exemplars.create(COLUMNS, pk="id", not_null={"name", "added"})
    exemplars.create_index(["name"], unique=True)
    exemplars.create_index(["sha256"])
    db.table("meta").create({"key": str, "value": str}, pk="key")
    db.table(FINE).create({"id": int, "data": bytes}, pk="id")


def is_map_db(db: Database) -> bool:
    """Whether `db` has the tables of a map."""
    return {"exemplars", "meta"} <= set(db.table_names())


def read_meta(db: Database) -> dict[str, Any]:
    """The whole `meta` table as a dict of decoded JSON values."""
    return {row["key"]: json.loads(row["value"]) for row in db.table("meta").rows}


def write_meta(db: Database, values: Mapping[str, Any]) -> None:
    """Insert or replace `meta` keys (call inside a transaction)."""
    db.table("meta").upsert_all(
        ({"key": k, "value": json.dumps(v)} for k, v in values.items()), pk="key"
    )


def check_user_meta(path: Path, meta: Mapping[str, Any]) -> dict[str, Any]:
    """A caller's meta, checked: string keys, no reserved key, JSON-serialisable values."""
    bad = sorted(k for k in meta if not isinstance(k, str) or k in RESERVED_META)
    if bad:
        raise MapError(f"{path}: meta keys {bad} are reserved for the store or not strings")
    try:
        return json.loads(json.dumps(dict(meta), allow_nan=False))
    except (TypeError, ValueError) as e:
        raise MapError(f"{path}: meta is not JSON-serialisable ({e})") from e


def check_records(path: Path, records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Validate and normalise exemplar records (known fields only, `name` required)."""
    rows = []
    for i, record in enumerate(records):
        unknown = sorted(set(record) - set(RECORD_FIELDS))
        if unknown:
            raise MapError(
                f"{path}: record {i} has unknown fields {unknown} (known: {list(RECORD_FIELDS)})"
            )
        name = record.get("name")
        if not isinstance(name, str) or not name:
            raise MapError(f"{path}: record {i} needs a non-empty string 'name'")
        row: dict[str, Any] = {}
        try:
            for key in RECORD_FIELDS:
                value = record.get(key)
                if value is None:
                    row[key] = None
                elif key in _TEXT:
                    row[key] = str(value)
                elif key in _REAL:
                    row[key] = float(value)
                    if not math.isfinite(row[key]):
                        raise ValueError(f"{key} is not finite")
                else:
                    row[key] = int(value)
        except (TypeError, ValueError) as e:
            raise MapError(f"{path}: record {i} ({name!r}) has a bad value: {e}") from e
        rows.append(row)
    return rows


def rows_in(db: Database, column: str, values: Iterable[Any]) -> list[dict[str, Any]]:
    """Rows of `exemplars` whose `column` is in `values` (any order, chunked queries)."""
    values = list(values)
    rows: list[dict[str, Any]] = []
    for start in range(0, len(values), _IN_CHUNK):
        part = values[start : start + _IN_CHUNK]
        marks = ", ".join("?" * len(part))
        # (not sqlite-utils' rows_where: it looks the table up first, two statements more)
        cursor = db.execute(f"select * from exemplars where [{column}] in ({marks})", part)
        names = [c[0] for c in cursor.description]
        rows.extend(dict(zip(names, row)) for row in cursor)
    return rows
