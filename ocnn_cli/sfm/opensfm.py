"""OpenSfM's `reconstruction.json`: a list of reconstructions, each with ``cameras`` (by id,
with a ``projection_type``) and ``shots`` (by image name: ``camera``, ``rotation`` as an
axis-angle vector and ``translation``, world to camera; ``gps_position`` when the image had
GPS, in which case OpenSfM aligned the reconstruction to it in metres, z up).
"""

from __future__ import annotations

import json
from pathlib import Path

from ocnn_cli.sfm.geometry import (
    Model,
    ReconstructionError,
    View,
    finite_vector,
    rotation_from_axis_angle,
)

SPHERICAL = ("spherical", "equirectangular")  # OpenSfM's names of the 360 projection


def read_opensfm(path: str | Path, index: int | None = None) -> Model:
    """The shots of reconstruction ``index`` of ``path`` (default: the one with the most
    shots); every shot must use a spherical camera."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ReconstructionError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReconstructionError(f"{path}: not a JSON file ({exc})") from None
    if not isinstance(data, list) or not data or not all(isinstance(r, dict) for r in data):
        raise ReconstructionError(f"{path}: not an OpenSfM reconstruction.json (a list of "
                                  "reconstructions with cameras and shots)")
    for i, reconstruction in enumerate(data):
        for key in ("cameras", "shots"):
            if not isinstance(reconstruction.get(key), dict):
                raise ReconstructionError(f"{path}: reconstruction {i} has no {key!r} object")
    sizes = [len(r["shots"]) for r in data]
    if index is None:
        index = max(range(len(data)), key=lambda i: sizes[i])
    elif not 0 <= index < len(data):
        raise ReconstructionError(f"{path}: --reconstruction {index}: the file holds "
                                  f"{len(data)} (0 to {len(data) - 1})")
    chosen = data[index]
    views = [_view(path, chosen["cameras"], name, shot) for name, shot in chosen["shots"].items()]
    notes = []
    if len(data) > 1:
        others = sum(sizes) - sizes[index]
        notes.append(f"{path}: using reconstruction {index} ({sizes[index]} shots) of "
                     f"{len(data)}; skipped {len(data) - 1} others ({others} shots)")
    metric = any(isinstance(s, dict) and "gps_position" in s for s in chosen["shots"].values())
    return Model(path=path, views=views, metric=metric, notes=notes)


def _view(path: Path, cameras: dict, name: str, shot: object) -> View:
    where = f"shot {name!r}"
    if not isinstance(shot, dict):
        raise ReconstructionError(f"{path}: {where} is not an object")
    for key in ("camera", "rotation", "translation"):
        if key not in shot:
            raise ReconstructionError(f"{path}: {where} has no {key!r}")
    camera = cameras.get(shot["camera"]) if isinstance(shot["camera"], str) else None
    if not isinstance(camera, dict):
        raise ReconstructionError(f"{path}: {where}: camera {shot['camera']!r} is not in "
                                  "'cameras'")
    projection = camera.get("projection_type")
    if projection not in SPHERICAL:
        raise ReconstructionError(
            f"{path}: {where}: camera {shot['camera']!r} has projection_type {projection!r}; "
            "ocnn needs equirectangular panoramas (projection_type 'spherical')")
    rotation = finite_vector(path, where, "rotation", shot["rotation"], 3)
    translation = finite_vector(path, where, "translation", shot["translation"], 3)
    return View(name=name, rotation=rotation_from_axis_angle(rotation),
                translation=translation, spherical=True)
