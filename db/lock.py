"""The single-writer lock of a map directory: an `fcntl.flock` on `map.lock`."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from ocnn_cli.db.errors import MapError, MapLocked

LOCK_NAME = "map.lock"


class WriterLock:
    """An exclusive, non-blocking lock held for the lifetime of a writable store.

    The holder writes its pid into the file so that a refused writer can say who holds it.
    The kernel drops the lock when the holder's file descriptor closes or the process dies,
    so a crashed writer never leaves the map locked.
    """

    def __init__(self, directory: Path) -> None:
        self.path = directory / LOCK_NAME
        try:
            self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise MapError(f"{directory}: cannot open the map for writing ({e.strerror})") from e
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._read_holder()
            os.close(self._fd)
            self._fd = None
            raise MapLocked(
                f"{directory}: map is being written by another process ({holder}); "
                "wait for it to finish or open the map read-only"
            ) from None
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def _read_holder(self) -> str:
        assert self._fd is not None
        text = os.pread(self._fd, 64, 0).decode(errors="replace").strip()
        return f"pid {text}" if text.isdigit() else "unknown pid"

    def release(self) -> None:
        """Drop the lock (idempotent)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
