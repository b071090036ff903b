"""Errors of the map store; each message is one line naming the map path and the problem."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def listing(items: Sequence[Any], limit: int = 5) -> str:
    """The first few of ``items`` for a message: 'a', 'b' and 3 more."""
    shown = ", ".join(repr(i) for i in items[:limit])
    return shown + (f" and {len(items) - limit} more" if len(items) > limit else "")


class MapError(Exception):
    """Any problem with a map directory: missing, corrupt, read-only, misuse."""


class MapLocked(MapError):
    """Another process holds the map's writer lock."""


class MapEmpty(MapError):
    """The map holds no exemplars, so it cannot be searched."""


class UnknownExemplar(MapError):
    """A name or id that the map does not hold."""


class NameTaken(MapError):
    """An exemplar name that the map already holds (for another image)."""


class MapUnavailable(MapError):
    """The map's database server cannot be reached now (down, restarting, network): retry."""
