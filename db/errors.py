"""Errors of the map store; each message is one line naming the map path and the problem."""

from __future__ import annotations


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
