"""The sequence benchmark's answered frames, kept on disk between runs.

Rendering and embedding the walks is nearly all of a run's time, and it does not depend on
the filter: with ``--cache DIR`` each split's frames (every method, every condition, every
scene) are written once under a key of what decides them (the run's settings, the split, the
methods and their cards' files), and a later run with the same key reads them back instead
(a new filter scored on the very same frames).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

FIELDS = ("walk", "in_map", "truth", "names", "distances", "rotations", "confidence")


def cache_key(**parts: object) -> str:
    """A short hash of ``parts`` (JSON-serialisable)."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_frames(path: Path, frames: list[dict[str, list]]) -> None:
    """``frames[method][condition][scene]`` (each a `Frames`) into one npz, written whole
    (a temporary file renamed), so that a killed run leaves no half cache."""
    arrays: dict[str, np.ndarray] = {}
    for m, by_condition in enumerate(frames):
        for condition, scenes in by_condition.items():
            for s, f in enumerate(scenes):
                for name in FIELDS:
                    arrays[f"{m}/{condition}/{s}/{name}"] = getattr(f, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial.npz")
    np.savez(partial, **arrays)
    partial.replace(path)


def load_frames(path: Path, frame_type: type, methods: int, conditions: tuple[str, ...],
                scenes: int) -> list[dict[str, list]]:
    """What `save_frames` wrote, as ``frame_type`` (the bench's `Frames`) instances."""
    with np.load(path, allow_pickle=False) as z:
        return [{c: [frame_type(**{name: z[f"{m}/{c}/{s}/{name}"] for name in FIELDS})
                     for s in range(scenes)] for c in conditions} for m in range(methods)]
