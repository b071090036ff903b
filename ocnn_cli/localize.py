"""The query path: image -> descriptor -> map search -> answer.

A query descriptor is searched as its w rolls in one batch (docs/CONVENTIONS.md); the best
roll, refined below one bin from the exact per-roll distances, is the relative rotation.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from db.errors import MapError
from db.store import MapStore
from models.ocnn import roll_branches, rotation_from_roll_distances
from models.openset import TOP_K, decide, metres_limit
from ocnn_cli.descriptors import Embedder, load_embedder
from ocnn_cli.panorama import PanoramaError, list_images, load_panorama

DEFAULT_MAP = "ocnn-map"


def default_map_path() -> Path:
    """``$OCNN_MAP`` or ``./ocnn-map``: so `map build` then `query` needs no flag."""
    return Path(os.environ.get("OCNN_MAP") or DEFAULT_MAP)


@dataclass
class Match:
    name: str
    feature_distance: float
    rotation_deg: float | None
    scene: str | None = None
    room: str | None = None
    x: float | None = None
    y: float | None = None
    yaw_deg: float | None = None


@dataclass
class Answer:
    query: str
    best: Match
    metres: float | None
    top: list[Match] = field(default_factory=list)
    # Whether the query's place is in the map, and the estimated probability that `best`
    # lies within 1 m of it (models/openset.py); None where the model has no rule.
    in_map: bool | None = None
    confidence: float | None = None

    def to_dict(self) -> dict:
        return {
            "query": self.query,
            "exemplar": self.best.name,
            "scene": self.best.scene,
            "room": self.best.room,
            "position": None if self.best.x is None else [self.best.x, self.best.y],
            "feature_distance": round(self.best.feature_distance, 6),
            "metres": None if self.metres is None else round(self.metres, 3),
            "rotation_deg": None
            if self.best.rotation_deg is None
            else round(self.best.rotation_deg, 2),
            "in_map": self.in_map,
            "confidence": None if self.confidence is None else round(self.confidence, 4),
            "top": [asdict(m) for m in self.top],
        }


def query_rolls(z: np.ndarray, roll: bool) -> np.ndarray:
    """The (w, w*d) rolls z_0 .. z_{w-1} of one descriptor (CONVENTIONS.md), or just z_0."""
    rolls = roll_branches(torch.from_numpy(z[None]))[0].numpy()
    return rolls if roll else rolls[:1]


def search(store: MapStore, embedder: Embedder, z: np.ndarray, name: str, top_k: int,
           max_metres: float | None = None) -> Answer:
    """Answer one query descriptor ``z`` (w, d) against ``store``; ``max_metres`` (checked
    with `metres_limit`) decides `in_map` by the metres estimate instead of the rule."""
    k = max(top_k, TOP_K) if embedder.openset is not None else top_k
    hits = store.search(query_rolls(z, embedder.roll), k=k)
    rows = {row["id"]: row for row in store.get([h.id for h in hits])}
    matches = []
    for hit in hits[:top_k]:
        row = rows[hit.id]
        rotation = None
        if embedder.roll:
            rotation = float(rotation_from_roll_distances(hit.roll_distances))
        matches.append(
            Match(
                name=row["name"],
                feature_distance=float(hit.distance),
                rotation_deg=rotation,
                scene=row.get("scene"),
                room=row.get("room"),
                x=row.get("x"),
                y=row.get("y"),
                yaw_deg=row.get("yaw_deg"),
            )
        )
    best = matches[0]
    ranked = [rows[h.id] for h in hits]
    positions = None if any(r.get("x") is None for r in ranked) else np.array(
        [[r["x"], r["y"]] for r in ranked], np.float64)
    in_map, confidence = decide(embedder.openset, embedder.calibration,
                                np.array([h.distance for h in hits]), positions, max_metres)
    return Answer(query=name, best=best, metres=embedder.metres(best.feature_distance),
                  top=matches, in_map=in_map, confidence=confidence)


def embedder_for(store: MapStore, map_path: Path, model: str | None = None) -> Embedder:
    """The embedder that built the map (or ``model``), refused if its weights differ."""
    embedder = load_embedder(model or store.meta.get("model_source") or store.meta["model"])
    if embedder.sha256 != store.meta.get("model_sha256"):
        raise MapError(
            f"{map_path}: built with model {store.meta.get('model')!r}, which differs from "
            f"{embedder.name!r} ({embedder.sha256[:12]}); rebuild the map with this model"
        )
    return embedder


def expand_queries(paths: list[Path]) -> list[Path]:
    """Files as given; a directory stands for the JPEG/PNG files directly in it."""
    out: list[Path] = []
    for path in paths:
        out.extend(list_images(path) if path.is_dir() else [path])
    return out


def localize_files(
    paths: list[Path], map_path: Path, top_k: int = 5, force: bool = False,
    max_metres: float | None = None,
) -> Iterator[Answer | PanoramaError]:
    """Answer each query image in turn; a bad image yields its error and the rest go on.

    ``max_metres``: judge `in_map` by the metres estimate (within the model's calibration;
    OpenSetError otherwise) instead of the model's rule."""
    with MapStore.open(map_path) as store:
        embedder = embedder_for(store, map_path)
        if max_metres is not None:
            metres_limit(embedder.calibration, max_metres)
        for path in expand_queries(paths):
            try:
                image = load_panorama(path, force)
            except PanoramaError as exc:
                yield exc
                continue
            z = embedder.embed([image])[0]
            yield search(store, embedder, z, path.name, top_k, max_metres)
