"""SIGTERM as an exception, so that a long change or run stops through its cleanups.

Killed where it stands, a process leaves what its ``finally`` blocks would have removed: a
rebuild's staging folder, the bench's worker processes and their semaphores. Within
`sigterm_raises` SIGTERM raises SystemExit (exit status 143) instead, once; a second SIGTERM
during the cleanups is ignored.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def sigterm_raises() -> Iterator[None]:
    """SIGTERM raises SystemExit(143) in the block, once. Only in the main thread (Python's
    rule: elsewhere the block runs as it is)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    fired = False

    def stop(signum: int, frame: object) -> None:
        nonlocal fired
        if not fired:
            fired = True
            raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
