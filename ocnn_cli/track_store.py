"""The service's open tracks, in one SQLite file every worker process shares.

A track is a row: its id, when it was created and last used (wall-clock seconds, the same in
every process), and its filter state (`TrackState.to_bytes`). A frame's filter step reads
and writes its row inside one ``BEGIN IMMEDIATE`` transaction, so two workers never step the
same track at once and a frame out of order is refused whichever worker sees it. Tracks
idle for longer than ``idle_s`` are dropped; no more than ``max_tracks`` are open at once,
so that a client cannot exhaust memory or disk (each state holds a few hundred numbers).
"""

from __future__ import annotations

import secrets
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ocnn_cli.defaults import DEFAULT_MAX_TRACKS, DEFAULT_TRACK_IDLE_S
from ocnn_cli.models.tracking import TrackState

TRACKS_DB = "tracks.db"


class UnknownTrack(KeyError):
    """A track id that is not open (never was, deleted, or expired when idle)."""

    def __str__(self) -> str:
        return str(self.args[0])


class TooManyTracks(RuntimeError):
    """The cap on open tracks is reached."""


class TrackStore:
    """Open tracks in ``path`` (a file, or ``":memory:"`` for one process)."""

    def __init__(self, path: str | Path = ":memory:", max_tracks: int = DEFAULT_MAX_TRACKS,
                 idle_s: float = DEFAULT_TRACK_IDLE_S) -> None:
        self.max_tracks, self.idle_s = max_tracks, idle_s
        self._lock = threading.Lock()  # one connection per process, shared by its threads
        self._db = sqlite3.connect(str(path), timeout=30, isolation_level=None,
                                   check_same_thread=False)
        if str(path) != ":memory:":
            self._use_wal()
        self._db.execute("create table if not exists tracks (id text primary key, "
                         "created real not null, touched real not null, state blob not null)")

    def _use_wal(self) -> None:
        """Switch the file to WAL. SQLite answers a journal-mode change that meets another
        connection's (the `--workers` of one server start together) with "database is
        locked" at once, without waiting the busy timeout: retried for up to 10 s."""
        for attempt in range(100):
            try:
                self._db.execute("pragma journal_mode=wal")
                return
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) or attempt == 99:
                    raise
                time.sleep(0.1)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("begin immediate")
            try:
                yield self._db
            except BaseException:
                self._db.execute("rollback")
                raise
            self._db.execute("commit")

    def _expire(self, db: sqlite3.Connection, now: float) -> None:
        db.execute("delete from tracks where touched < ?", (now - self.idle_s,))

    def create(self) -> str:
        """A new empty track's id; TooManyTracks at the cap."""
        now = time.time()
        with self._transaction() as db:
            self._expire(db, now)
            (count,) = db.execute("select count(*) from tracks").fetchone()
            if count >= self.max_tracks:
                raise TooManyTracks(f"{count} tracks are open, the most this service keeps; "
                                    "delete one (DELETE /v1/tracks/ID) or wait for one to be "
                                    f"idle {self.idle_s:g} s")
            track = secrets.token_hex(8)
            db.execute("insert into tracks values (?, ?, ?, ?)",
                       (track, now, now, TrackState().to_bytes()))
        return track

    @contextmanager
    def update(self, track: str) -> Iterator[TrackState]:
        """The track's state, stored back when the block ends without an error (and left as
        it was when it raises); UnknownTrack if it is not open."""
        now = time.time()
        with self._transaction() as db:
            self._expire(db, now)
            row = db.execute("select state from tracks where id = ?", (track,)).fetchone()
            if row is None:
                raise UnknownTrack(self._unknown(track))
            state = TrackState.from_bytes(row[0])
            yield state
            db.execute("update tracks set state = ?, touched = ? where id = ?",
                       (state.to_bytes(), now, track))

    def touch(self, track: str) -> None:
        """Mark a track used now (a frame is arriving); UnknownTrack if it is not open."""
        now = time.time()
        with self._transaction() as db:
            self._expire(db, now)
            if not db.execute("update tracks set touched = ? where id = ?",
                              (now, track)).rowcount:
                raise UnknownTrack(self._unknown(track))

    def delete(self, track: str) -> int:
        """Close a track; the number of frames it took. UnknownTrack if it is not open."""
        with self._transaction() as db:
            self._expire(db, time.time())
            row = db.execute("select state from tracks where id = ?", (track,)).fetchone()
            if row is None:
                raise UnknownTrack(self._unknown(track))
            db.execute("delete from tracks where id = ?", (track,))
        return TrackState.from_bytes(row[0]).frames

    def count(self) -> int:
        with self._transaction() as db:
            self._expire(db, time.time())
            return int(db.execute("select count(*) from tracks").fetchone()[0])

    def _unknown(self, track: str) -> str:
        return (f"track {track!r} is not open (never created, deleted, or idle over "
                f"{self.idle_s:g} s)")
