"""The Localizer: the one path for queries and changes to a map (CLI, HTTP service, bench).

A query is decoded, embedded, and its descriptor ranked against the map (ocnn_cli/ranking.py:
its w rolls in one batch); the best roll, refined below one bin from the exact per-roll
distances, is the relative rotation.

The map is a directory or a database URI (`ocnn_cli.db.maps`); the Localizer uses only the
store interface (`ocnn_cli.db.interface.Store`). It keeps the model and an open store: before
each query it asks the store whether it still answers as the map now is (a directory map:
its committed generation and map.db's inode against its snapshot's; a database map: whether
it was rebuilt, its rows being read as committed at each query) and reopens it when not, so
a change made by another process is seen by the next query and a half-written change never
is. A map rebuilt with another model is searched only with that model's descriptors
(`query_many`). Changes take the map's writer lock for their duration (`MapLocked` while
another process holds it); an add keeps its image where every reader of the map can read it
(`Store.keep_image`), a failed one keeps nothing, and a removal deletes what was kept.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np

from ocnn_cli.db.errors import MapError, MapUnavailable, UnknownExemplar
from ocnn_cli.db.interface import Store
from ocnn_cli.db.maps import (
    Location,
    as_location,
    create_store,
    map_exists,
    open_store,
    verify_lock,
)
from ocnn_cli.defaults import DEFAULT_EVERY, DEFAULT_MODEL, DEFAULT_RERANK, DEFAULT_TOP_K
from ocnn_cli.exemplars import (
    BuildReport,
    Source,
    add_batch,
    add_sources,
    check_model,
    check_name,
    fine_dim,
    map_meta,
    prepare,
    sha256_of,
)
from ocnn_cli.models.images import (
    PanoramaError,
    check_equirectangular,
    decode_image,
    load_panorama,
)
from ocnn_cli.models.openset import TOP_K, decide, metres_limit
from ocnn_cli.models.poses import Pose
from ocnn_cli.models.rolls import rotation_from_roll_distances
from ocnn_cli.panorama import folder_images
from ocnn_cli.ranking import Ranked, rank, rerank_depth, search_depth
from ocnn_cli.spelling import CLI, PYTHON, Spelling
from ocnn_cli.timing import stage
from ocnn_cli.video import is_video, read_frames

if TYPE_CHECKING:  # descriptors loads a runtime: imported when a model is, not with this module
    from ocnn_cli.descriptors import Embedder
    from ocnn_cli.tracking import Tracker

NO_RULE = "the model has no 'not in the map' rule (judge by the metres with max_metres)"
MODEL_RETRIES = 3  # a query embedded again when the map is rebuilt with another model meanwhile

# A panorama: a JPEG/PNG file path, encoded JPEG/PNG bytes, or RGB uint8 pixels (H, W, 3).
ImageInput = str | os.PathLike | bytes | np.ndarray
# The second stage: "auto" (the model's default), "none" (the search alone) or a depth.
Rerank = str | int


class ModelChanged(MapError):
    """The map kept being rebuilt with other models while a query was embedded; retry."""


def _rounded(value: float | None, digits: int) -> float | None:
    return None if value is None else round(value, digits)


@dataclass
class Match:
    """One ranked exemplar of an answer."""

    name: str
    feature_distance: float
    rotation_deg: float | None
    scene: str | None = None
    room: str | None = None
    x: float | None = None
    y: float | None = None
    yaw_deg: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """Its JSON (docs/API.md): the best match's fields at the answer's top level, and
        each entry of ``top``, named and rounded alike."""
        return {
            "exemplar": self.name,
            "scene": self.scene,
            "room": self.room,
            "position": None if self.x is None else [self.x, self.y],
            "yaw_deg": self.yaw_deg,
            "feature_distance": round(self.feature_distance, 6),
            # 359.996 rounds to 0, not 360
            "rotation_deg": None if self.rotation_deg is None
            else round(self.rotation_deg, 2) % 360.0,
        }


@dataclass
class Answer:
    """Where a query was taken: its best match first in ``top``. `to_dict` is the JSON schema
    of `ocnn query --json` and `POST /v1/query` (docs/API.md; the service's `AnswerModel`)."""

    query: str
    best: Match
    metres: float | None
    top: list[Match] = field(default_factory=list)
    time_s: float | None = None  # a video frame's time
    # Whether the query's place is in the map, and the estimated probability that `best`
    # lies within 1 m of it (models/openset.py); None where the model has no rule.
    in_map: bool | None = None
    confidence: float | None = None
    in_map_null_reason: str | None = None  # why in_map is None, when it is
    decided_by: str = "search"  # which stage ordered the answer: "search" or "rerank"
    rerank_note: str | None = None  # why a re-rank that was asked for did not run
    # A tracked frame's filtered answer (ocnn_cli/tracking.py); only in tracked answers.
    filtered: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        tracked = {} if self.filtered is None else {"filtered": self.filtered}
        return {
            "query": self.query,
            **self.best.to_dict(),
            "metres": _rounded(self.metres, 3),
            "time_s": _rounded(self.time_s, 3),
            "in_map": self.in_map,
            "confidence": _rounded(self.confidence, 4),
            "in_map_null_reason": self.in_map_null_reason,
            "decided_by": self.decided_by,
            "rerank_note": self.rerank_note,
            "top": [m.to_dict() for m in self.top],
            **tracked,
        }


def answer(embedder: Embedder, ranked: Ranked, name: str, top_k: int | None = None,
           max_metres: float | None = None) -> Answer:
    """The answer to one query from its ranked rows, best first: the first ``top_k`` listed,
    the "not in the map" rule reading its inputs, or ``max_metres`` deciding instead. A
    re-ranked exemplar's rotation is read from its fine roll distances, the finer map."""
    matches = []
    for hit, row in zip(ranked.hits[:top_k], ranked.rows):
        rotation = None
        if embedder.roll:
            rolls = ranked.fine_rolls.get(hit.id, hit.roll_distances)
            rotation = float(rotation_from_roll_distances(rolls))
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
    in_map, confidence = decide(embedder.openset, embedder.calibration,
                                *ranked.decision_inputs(), max_metres)
    why = None
    if in_map is None:
        rows = ranked.rows[:TOP_K]
        why = (NO_RULE if embedder.openset is None else
               f"{sum(r.get('x') is None for r in rows)} of the {len(rows)} closest "
               "exemplars have no position, which the model's rule needs")
    return Answer(query=name, best=best, metres=embedder.metres(best.feature_distance),
                  top=matches, in_map=in_map, confidence=confidence, in_map_null_reason=why,
                  decided_by=ranked.decided_by, rerank_note=ranked.note)


class Localizer:
    """A map and the model that built it, open for queries and changes.

    >>> with Localizer.open("ocnn-map") as loc:
    ...     loc.query("now.jpg").to_dict()

    Safe to share between threads: searches are serialised (they take about a millisecond),
    embedding is not. The model loads on the first query or add (or `embedder`).
    """

    def __init__(self, location: Location, store: Store, model: str | Embedder | None,
                 spelling: Spelling = PYTHON) -> None:
        self.path = store.path  # how messages name the map (a URI without its password)
        self.spelling = spelling  # how error messages name parameters: the caller's face
        self._location = location
        self._store = store
        self._model = model  # None: whichever model built the map, followed across rebuilds
        self._embedder: Embedder | None = None if _is_model_name(model) else model
        self._lock = threading.Lock()  # the snapshot and its SQLite connection
        self._model_lock = threading.Lock()
        self._write_lock = threading.Lock()  # this process's changes, one at a time

    # ------------------------------------------------------------------ opening, closing

    @classmethod
    def open(
        cls,
        map_dir: Location,
        model: str | Embedder | None = None,
        *,
        create: bool = False,
        index_type: str = "flat",
        spelling: Spelling = PYTHON,
    ) -> Localizer:
        """Open the map at ``map_dir`` (a directory, or a ``postgresql://...?map=NAME`` URI:
        README "A shared map"); ``model`` (a name, a checkpoint path or an `Embedder`)
        defaults to the one that built the map and must match it (`BuildError` otherwise).

        With ``create``, a missing map is created empty for ``model`` (default ocnn-clcr)
        with a ``flat`` (exact) or ``ivf`` (approximate) index. ``spelling``: how errors name
        parameters (``force=True`` in Python; the CLI and HTTP faces pass their own).
        """
        from ocnn_cli.descriptors import load_embedder

        location = as_location(map_dir)
        if create and not map_exists(location):
            embedder = load_embedder(model or DEFAULT_MODEL) if _is_model_name(model) else model
            create_store(location, map_meta(embedder), dim=embedder.dim,
                         index_type=index_type, exist_ok=True,
                         fine_dim=fine_dim(embedder)).close()
            model = embedder
        localizer = cls(location, open_store(location), model, spelling)
        if localizer._embedder is not None:
            check_model(localizer._store, localizer._embedder)
        return localizer

    def close(self) -> None:
        with self._lock:
            self._store.close()

    def __enter__(self) -> Localizer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def embedder(self) -> Embedder:
        """The model of the map as it is now (loaded on first use, and again after the map
        was rebuilt with another model), checked against the one that built the map."""
        with self._lock:
            store = self._fresh_store()
        return self._embedder_for(store)

    def _embedder_for(self, store: Store) -> Embedder:
        """The model for ``store``'s descriptors: the map's own unless one was given at open
        (then `BuildError` if the map was built with another)."""
        from ocnn_cli.descriptors import load_embedder

        with self._model_lock:
            meta = store.meta
            stale = self._embedder is not None and self._embedder.sha256 != meta.get(
                "model_sha256")
            if self._embedder is None or (stale and self._model is None):
                self._embedder = None  # the old model's memory goes before the new one loads
                self._embedder = load_embedder(self._model or _model_of(meta))
            check_model(store, self._embedder)
            return self._embedder

    # ---------------------------------------------------------------------------- queries

    def query(
        self, image: ImageInput, top_k: int = DEFAULT_TOP_K, *, name: str | None = None,
        force: bool = False, max_metres: float | None = None,
        timings: dict[str, float] | None = None, rerank: Rerank = DEFAULT_RERANK,
    ) -> Answer:
        """Where was this panorama taken? ``name`` labels the answer (default: the path as
        given); ``max_metres`` judges `in_map` by the metres estimate instead of the model's
        rule; ``timings`` gets the seconds of each stage (`ocnn_cli.timing.STAGES`);
        ``rerank``: the second stage (``"auto"``: the model's default, ``"none"``: the
        search alone, or a shortlist depth; ocnn_cli/rerank.py)."""
        return self.query_many([image], top_k, names=None if name is None else [name],
                               force=force, max_metres=max_metres, timings=timings,
                               rerank=rerank)[0]

    def query_many(
        self,
        images: Sequence[ImageInput],
        top_k: int = DEFAULT_TOP_K,
        *,
        names: Sequence[str] | None = None,
        force: bool = False,
        max_metres: float | None = None,
        timings: dict[str, float] | None = None,
        rerank: Rerank = DEFAULT_RERANK,
    ) -> list[Answer]:
        """`query` for several panoramas in one forward pass (none: no answers); any bad
        image raises."""
        answers = self.query_each(images, top_k, names=names, force=force,
                                  max_metres=max_metres, timings=timings, rerank=rerank)
        for result in answers:
            if isinstance(result, PanoramaError):
                raise result
        return answers

    def query_each(
        self,
        images: Sequence[ImageInput],
        top_k: int = DEFAULT_TOP_K,
        *,
        names: Sequence[str] | None = None,
        force: bool = False,
        max_metres: float | None = None,
        timings: dict[str, float] | None = None,
        rerank: Rerank = DEFAULT_RERANK,
    ) -> list[Answer | PanoramaError]:
        """`query_many`, where a bad image gives its `PanoramaError` in its place and the
        others are answered (in one forward pass).

        The map's snapshot is taken again after embedding: a map rebuilt with another model
        meanwhile is never searched with the old model's descriptors (they are embedded
        again with the new one)."""
        if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)) or top_k < 1:
            raise ValueError(f"{self.spelling.top_k} must be a whole number of at least 1, "
                             f"not {top_k!r}")
        images = list(images)
        labels = list(names) if names is not None else [_label(im, i) for i, im in
                                                        enumerate(images)]
        if len(labels) != len(images):
            raise ValueError(f"names: {len(labels)} for {len(images)} images")
        for _ in range(MODEL_RETRIES):
            embedder = self.embedder
            if max_metres is not None:
                metres_limit(embedder.calibration, max_metres, self.spelling.max_metres)
            depth = rerank_depth(embedder, rerank, self.spelling.rerank)
            results: list[Answer | PanoramaError] = []
            with stage(timings, "decode"):
                for im, label in zip(images, labels):
                    try:
                        results.append(self._pixels(im, label, force, embedder.input_size))
                    except PanoramaError as exc:
                        results.append(exc)
            good = [i for i, r in enumerate(results) if not isinstance(r, PanoramaError)]
            if not good:
                return results
            z, fine = embedder.embed_with_fine([results[i] for i in good], timings)
            with self._lock:
                store = self._fresh_store()
                if store.meta.get("model_sha256") != embedder.sha256:
                    continue  # rebuilt with another model while embedding
                rankings = rank(store, embedder, z, search_depth(embedder, top_k, depth),
                                fine=fine, depth=depth, timings=timings)
            with stage(timings, "answer"):
                for i, ranked in zip(good, rankings):
                    results[i] = answer(embedder, ranked, labels[i], top_k, max_metres)
            return results
        raise ModelChanged(f"{self.path}: the map was rebuilt with another model "
                           f"{MODEL_RETRIES} times during this query; retry")

    def query_video(
        self, path: str | os.PathLike, every: float = DEFAULT_EVERY, top_k: int = DEFAULT_TOP_K,
        force: bool = False, max_metres: float | None = None, rerank: Rerank = DEFAULT_RERANK,
    ) -> Iterator[Answer]:
        """One answer for each frame sampled every ``every`` seconds, with its ``time_s``,
        labelled ``PATH@TIME`` (the path as given)."""
        for frame in read_frames(path, every, force, self.spelling):
            result = self.query(frame.image, top_k, name=f"{path}@{frame.time_s:.2f}",
                                max_metres=max_metres, rerank=rerank)
            result.time_s = frame.time_s
            yield result

    def track(self, top_k: int = 5, *, force: bool = False) -> Tracker:
        """A tracker for one stream of frames: ``.update(image, time_s, odometry=None)``
        answers each frame with its filtered answer too (ocnn_cli/tracking.py)."""
        from ocnn_cli.tracking import Tracker, Tracking

        return Tracker(Tracking(self), top_k, force)

    def snapshot(self) -> tuple[object, int]:
        """Which snapshot of the map the last query or listing read (`Store.snapshot`),
        without reading the database: it changes when the map does."""
        with self._lock:
            return self._store.snapshot()

    def info(self) -> dict[str, Any]:
        """What `ocnn map info --json` says: meta, path, exemplar count, index."""
        with self._lock:
            return self._fresh_store().info()

    def list(self) -> list[dict[str, Any]]:
        """Every exemplar row, by id."""
        with self._lock:
            return self._fresh_store().list()

    # ---------------------------------------------------------------------------- changes

    def add(
        self, image: ImageInput, name: str, pose: Pose | None = None, *, force: bool = False
    ) -> bool:
        """Add one panorama as exemplar ``name``; False if the map already holds this image.

        The image is kept with the map (``images/<sha256>.jpg|png`` in a directory map, a
        row of the database's), so the map can be rebuilt with another model. A name the map
        holds for another image raises `NameTaken`; a bad image `PanoramaError`; another
        writer `MapLocked`.
        """
        check_name(name)
        data = _encoded(image, name)
        with self._write_lock, open_store(self._location, writable=True) as store:
            embedder = self._embedder_for(store)  # the map's model now, rebuilt or not
            taken = {name} if _holds_name(store, name) else set()
            entry = prepare(Source(name=name, source=name, pose=pose, data=data), store,
                            embedder, taken, force, self.spelling)
            if entry is None:
                return False
            with store.keep_image(data, entry[0]["sha256"]) as kept:
                entry[0]["source"] = kept  # the row names the kept copy; errors named the input
                add_batch(store, embedder, [entry])
        return True

    def held_as(self, image: ImageInput) -> str | None:
        """The name under which the map holds this very image (by sha256), or None."""
        sha = sha256_of(_encoded(image, _label(image, 0)))
        with self._lock:
            return self._fresh_store().name_with_sha256(sha)

    def add_many(
        self,
        sources: Iterable[Source],
        total: int = 0,
        force: bool = False,
        progress: Callable[[int, int], None] | None = None,
    ) -> BuildReport:
        """Add every source the map does not hold yet (by sha256), in atomic batches; bad
        images and names taken by other images are skipped and reported, not raised."""
        with self._write_lock, open_store(self._location, writable=True) as store:
            return add_sources(store, self._embedder_for(store), sources, total, force,
                               progress, self.spelling)

    def remove(self, names: str | Iterable[str]) -> int:
        """Remove exemplars by name, and the images kept for them (`UnknownExemplar` if one
        is not there; then none goes)."""
        names = [names] if isinstance(names, str) else list(names)
        with self._write_lock, open_store(self._location, writable=True) as store:
            return store.remove(names)

    def kept_image(self, row: dict[str, Any]) -> Callable[[], bytes] | None:
        """How to read the kept image of an exemplar added through the API; None for others."""
        with self._lock:
            return self._fresh_store().kept_image(row)

    def verify(self) -> list[str]:
        """The store's problems, kept images included. A directory map is checked under its
        writer lock where it is writable, so that an add in progress (its image written, its
        row not yet committed) is not a problem; a database map in one snapshot."""
        with verify_lock(self._location), self._lock:
            return self._fresh_store().verify()

    # --------------------------------------------------------------------------- internals

    def _pixels(self, image: ImageInput, label: str, force: bool,
                at_least: tuple[int, int]) -> np.ndarray:
        if isinstance(image, (str, os.PathLike)):
            return load_panorama(image, force, at_least, self.spelling.force)
        if isinstance(image, bytes):
            pixels = decode_image(image, label, at_least=at_least)
        else:
            pixels = _checked_array(image, label)
        check_equirectangular(pixels, label, force, self.spelling.force)
        return pixels

    def _fresh_store(self) -> Store:
        """The store as the map now is (call with ``_lock`` held); see the module docstring."""
        if self._store.is_current():
            return self._store
        try:
            store = open_store(self._location)
        except MapUnavailable:
            raise
        except MapError:  # caught between a rename and the next: retry at the next query
            return self._store
        old, self._store = self._store, store
        old.close()
        return store


def map_model(map_dir: Location) -> str | None:
    """The model (a shipped name or a checkpoint path) that built the map at ``map_dir``, or
    None where there is no map yet: what a rerun of `map build` embeds with."""
    location = as_location(map_dir)
    if not map_exists(location):
        return None
    with open_store(location) as store:
        return _model_of(store.meta)


def _model_of(meta: dict[str, Any]) -> str:
    return meta.get("model_source") or meta["model"]


def _holds_name(store: Store, name: str) -> bool:
    try:
        store.get([name])
    except UnknownExemplar:
        return False
    return True


def _is_model_name(model: str | os.PathLike | Embedder | None) -> bool:
    return model is None or isinstance(model, (str, os.PathLike))


def _label(image: ImageInput, index: int) -> str:
    if isinstance(image, (str, os.PathLike)):
        return str(image)
    return f"image-{index}"


def _encoded(image: ImageInput, name: str) -> bytes:
    """JPEG/PNG bytes of an image given as a path, bytes or pixels (pixels become PNG)."""
    if isinstance(image, bytes):
        return image
    if isinstance(image, np.ndarray):
        import cv2

        ok, png = cv2.imencode(".png", cv2.cvtColor(_checked_array(image, name),
                                                    cv2.COLOR_RGB2BGR))
        return png.tobytes()
    try:
        return Path(image).read_bytes()
    except OSError as exc:
        raise PanoramaError(f"{image}: cannot read ({exc.strerror or exc})") from None


def _checked_array(image: np.ndarray, name: str) -> np.ndarray:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise PanoramaError(f"{name}: pixels must be RGB uint8 (H, W, 3), not "
                            f"{image.dtype} {image.shape}")
    return image


def expand_queries(paths: list[Path]) -> list[Path | PanoramaError]:
    """Files as given; a directory stands for the JPEG/PNG files directly in it (its
    unusable entries as their errors). Raises, before any query, for a path that is not there
    and a folder without images."""
    out: list[Path | PanoramaError] = []
    for path in paths:
        if path.is_dir():
            found = folder_images(path)
            out.extend(found.files)
            out.extend(PanoramaError(f"{entry}: {why}") for entry, why in found.unusable)
        elif not path.exists() and not path.is_symlink():
            raise PanoramaError(f"{path}: no such file or folder")
        else:
            out.append(path)
    return out


def localize_files(
    paths: list[Path],
    map_path: Location,
    top_k: int = DEFAULT_TOP_K,
    force: bool = False,
    every: float = DEFAULT_EVERY,
    max_metres: float | None = None,
    rerank: Rerank = DEFAULT_RERANK,
) -> Iterator[Answer | PanoramaError]:
    """`ocnn query`: answer each query image (and each sampled frame of a video) in turn,
    labelled by its path as given (``DIR/NAME`` for a folder's image); a bad image or video
    yields its error and the rest go on. ``max_metres``: judge `in_map` by the metres
    estimate (within the model's calibration; OpenSetError otherwise), not the model's rule."""
    queries = expand_queries(paths)
    with Localizer.open(map_path, spelling=CLI) as localizer:
        if max_metres is not None:
            metres_limit(localizer.embedder.calibration, max_metres, CLI.max_metres)
        rerank_depth(localizer.embedder, rerank, CLI.rerank)  # a bad value fails first
        for path in queries:
            if isinstance(path, PanoramaError):
                yield path
                continue
            try:
                if is_video(path):
                    yield from localizer.query_video(path, every, top_k, force, max_metres,
                                                     rerank)
                else:
                    yield localizer.query(path, top_k, force=force, max_metres=max_metres,
                                          rerank=rerank)
            except PanoramaError as exc:
                yield exc
