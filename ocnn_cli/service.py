"""`ocnn serve`'s HTTP face of the Localizer: a FastAPI app factory (docs/API.md).

Every endpoint calls the same `Localizer` as the CLI and answers the same JSON. Errors are
one-line JSON objects ``{"error": "..."}`` with a 4xx status for the caller's mistakes.
The model and the map stay in memory; the Localizer sees changes made by other processes
at the next query. Request bodies are limited (413) before the endpoint reads them, and with
a token every request, docs included, must carry ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import hmac
import json
import os
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import Depends, FastAPI, File, HTTPException, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from swagger_ui_bundle import swagger_ui_path

from ocnn_cli import __version__
from ocnn_cli.db.errors import (
    MapEmpty,
    MapError,
    MapLocked,
    MapUnavailable,
    NameTaken,
    UnknownExemplar,
)
from ocnn_cli.db.maps import as_location
from ocnn_cli.defaults import (
    DEFAULT_MAX_BODY,
    DEFAULT_MAX_TRACKS,
    DEFAULT_RERANK,
    DEFAULT_TOP_K,
    DEFAULT_TRACK_IDLE_S,
)
from ocnn_cli.exemplars import BuildError, ExemplarNameError
from ocnn_cli.localize import Localizer, ModelChanged
from ocnn_cli.models.images import PanoramaError
from ocnn_cli.models.openset import OpenSetError
from ocnn_cli.models.poses import Pose, PosesError
from ocnn_cli.models.tracking import Odometry, TrackError
from ocnn_cli.rerank import RerankError
from ocnn_cli.spelling import HTTP
from ocnn_cli.threads import limit_threads
from ocnn_cli.track_store import TooManyTracks, TrackStore, UnknownTrack
from ocnn_cli.tracking import Tracking

RETRY_AFTER_S = 2  # a map build adds a batch in about that time
ENV_MAP = "OCNN_SERVE_MAP"
ENV_TOKEN_FILE = "OCNN_SERVE_TOKEN_FILE"
ENV_MAX_BODY = "OCNN_SERVE_MAX_BODY"
ENV_THREADS = "OCNN_SERVE_THREADS"
ENV_TRACKS = "OCNN_SERVE_TRACKS"  # the tracks' SQLite file, shared by the workers
ENV_MAX_TRACKS = "OCNN_SERVE_MAX_TRACKS"
ENV_TRACK_IDLE_S = "OCNN_SERVE_TRACK_IDLE_S"
ENV_LOG = "OCNN_SERVE_LOG"
DOCS_ASSETS = "/docs/assets"
SWAGGER_ASSETS = {  # what the /docs page loads, and its media type
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "favicon-32x32.png": "image/png",
}
IMAGE_BODY = {
    "requestBody": {
        "required": True,
        "content": {"image/*": {"schema": {"type": "string", "format": "binary"}}},
    }
}


# ---------------------------------------------------------------------- response schemas
# The answer's JSON is `Answer.to_dict()` (ocnn_cli/localize.py): the best match's fields
# (`Match.to_dict()`) at the top level, and the same for each entry of `top`. These models
# declare that schema for OpenAPI; tests/test_service.py checks their fields against
# to_dict()'s keys, so a field the Answer gains must be declared here too.


class MatchModel(BaseModel):
    """One ranked exemplar: `Match.to_dict()`."""

    exemplar: str
    scene: str | None
    room: str | None
    position: list[float] | None = Field(description="[x, y] in metres; null without poses")
    yaw_deg: float | None
    feature_distance: float = Field(description="min over the query's rolls, 0 to 2")
    rotation_deg: float | None = Field(
        description="yaw_exemplar - yaw_query in [0, 360); null without roll branching")


class AnswerModel(MatchModel):
    """One query's answer: `Answer.to_dict()`, as printed by `ocnn query --json`; its best
    match's fields (`MatchModel`) at the top level."""

    query: str
    metres: float | None = Field(description="estimated from feature_distance (calibration)")
    time_s: float | None = Field(description="a video frame's time")
    in_map: bool | None = Field(
        description="whether the query's place is in the map (the model's rule, or max_metres)")
    confidence: float | None = Field(
        description="estimated probability that `exemplar` lies within 1 m of the true place")
    in_map_null_reason: str | None = Field(description="why in_map is null, when it is")
    decided_by: str = Field(
        description="which stage ordered the answer: `search` (the descriptors alone) or "
        "`rerank` (the second stage, by the fine maps)")
    rerank_note: str | None = Field(description="why a re-rank that was asked for did not run")
    top: list[MatchModel]


class QueryErrorModel(BaseModel):
    """A batch entry whose image could not be used."""

    query: str
    error: str


class BatchModel(BaseModel):
    answers: list[AnswerModel | QueryErrorModel]


class AddedModel(BaseModel):
    name: str
    added: bool  # false: the map already held this image (by sha256)
    held_as: str | None = None  # when not added: the name the map holds this image under


class RemovedModel(BaseModel):
    name: str
    removed: int


class HealthModel(BaseModel):
    status: str
    exemplars: int
    index_generation: int


class TrackModel(BaseModel):
    track: str
    idle_s: float  # closed after this long without a frame
    note: str | None  # why the track's frames are answered per frame, if they are


class ClosedTrackModel(BaseModel):
    track: str
    deleted: bool
    frames: int


class ErrorModel(BaseModel):
    error: str


# ---------------------------------------------------------------------- errors and limits


def _error(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": " ".join(str(message).split())}, status, headers=headers)


# (error class, HTTP status), most specific first
ERROR_STATUS: tuple[tuple[type[Exception], int], ...] = (
    (PanoramaError, 422),
    (PosesError, 422),
    (ExemplarNameError, 400),
    (NameTaken, 409),
    (UnknownExemplar, 404),
    (MapEmpty, 409),
    (BuildError, 503),
    (MapError, 503),
    (OpenSetError, 422),  # max_metres outside the model's calibration: a bad parameter
    (RerankError, 422),
    (TrackError, 422),
    (UnknownTrack, 404),
    (TooManyTracks, 429),
)


def _library_error(request: Request, exc: Exception) -> JSONResponse:
    if isinstance(exc, MapLocked):
        return _error(409, exc, {"Retry-After": str(RETRY_AFTER_S)})
    if isinstance(exc, TooManyTracks):
        return _error(429, exc, {"Retry-After": str(RETRY_AFTER_S)})
    if isinstance(exc, (ModelChanged, MapUnavailable)):
        return _error(503, exc, {"Retry-After": str(RETRY_AFTER_S)})
    status = next(code for kind, code in ERROR_STATUS if isinstance(exc, kind))
    return _error(status, exc)


def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    first = exc.errors()[0]
    where = ".".join(str(p) for p in first.get("loc", ())[1:]) or "request"
    return _error(422, f"{where}: {first.get('msg', 'invalid')}")


def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    return _error(exc.status_code, exc.detail, getattr(exc, "headers", None))


class _BodyTooLarge(Exception):
    pass


class BodyLimit:
    """ASGI middleware: 413 for a body over ``limit`` bytes, by its Content-Length or, for
    a chunked body, as soon as the bytes received pass it (nothing more is read)."""

    def __init__(self, app: Callable[..., Awaitable[None]], limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope.get("headers", ())).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            await self._refuse(send)
            return
        received = 0

        async def limited() -> dict:
            nonlocal received
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.limit:
                raise _BodyTooLarge
            return message

        try:
            await self.app(scope, limited, send)
        except _BodyTooLarge:
            await self._refuse(send)

    async def _refuse(self, send: Callable) -> None:
        mb = self.limit / 1024 / 1024
        body = json.dumps({"error": f"request body is over the limit ({mb:g} MB)"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


class RequestLog:
    """ASGI middleware: one line on stderr a request, when it is answered:
    ``127.0.0.1:50412 "POST /v1/query?top_k=3" 200 41.2 ms``."""

    def __init__(self, app: Callable[..., Awaitable[None]]) -> None:
        self.app = app

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start, status = time.perf_counter(), 500  # 500 unless a response starts

        async def noted(message: dict) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, noted)
        finally:
            client = scope.get("client")
            who = f"{client[0]}:{client[1]}" if client else "-"
            query = scope.get("query_string", b"").decode("latin-1")
            path = scope.get("raw_path") or scope.get("path", "").encode()  # as sent
            target = path.decode("latin-1") + (f"?{query}" if query else "")
            elapsed = (time.perf_counter() - start) * 1000
            print(f'{who} "{scope.get("method", "")} {target}" {status} {elapsed:.1f} ms',
                  file=sys.stderr, flush=True)


def _bearer(token: str) -> Callable[[Request], Awaitable[None]]:
    expected = token.encode()

    async def require_token(request: Request) -> None:
        scheme, _, given = request.headers.get("authorization", "").strip().partition(" ")
        # the scheme is case-insensitive (RFC 7235, 2.1); the token is compared in constant time
        if not hmac.compare_digest(given.strip().encode() if scheme.lower() == "bearer"
                                   else b"", expected):
            raise HTTPException(401, "missing or wrong bearer token (Authorization: Bearer ...)",
                                headers={"WWW-Authenticate": "Bearer"})

    return require_token


async def _image_body(request: Request) -> bytes:
    kind = request.headers.get("content-type", "")
    if not kind.startswith("image/"):
        raise HTTPException(415, f"Content-Type is {kind or 'missing'!r}; send image/jpeg or "
                                 "image/png bytes")
    data = await request.body()
    if not data:
        raise HTTPException(422, "request body is empty; send the image bytes")
    return data


# ---------------------------------------------------------------------------- the app


def create_app(
    localizer: Localizer, token: str | None = None, max_body: int = DEFAULT_MAX_BODY,
    log_requests: bool = False, tracks: TrackStore | None = None,
) -> FastAPI:
    """The service over ``localizer``; with ``token`` every request needs it as a Bearer;
    ``log_requests``: one line on stderr a request (`RequestLog`); ``tracks`` holds the open
    tracks (default: in this process's memory)."""
    auth = [Depends(_bearer(token))] if token else []
    app = FastAPI(title="ocnn", version=__version__, docs_url=None, redoc_url=None,
                  openapi_url=None, dependencies=auth,
                  description="Place recognition for 360-degree cameras (O-CNN).")
    app.add_middleware(BodyLimit, limit=max_body)
    if log_requests:
        app.add_middleware(RequestLog)  # outermost: it logs the 413s too
    for kind, _ in ERROR_STATUS:
        app.add_exception_handler(kind, _library_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    errors = {code: {"model": ErrorModel}
              for code in (400, 401, 404, 409, 413, 415, 422, 429, 503)}

    @app.post("/v1/query", response_model=AnswerModel, responses=errors,
              openapi_extra=IMAGE_BODY)
    async def query(
        request: Request,
        top_k: int = Query(DEFAULT_TOP_K, ge=1, le=1000),
        name: str = Query("upload", description="The answer's `query` label."),
        force: bool = Query(False, description="Accept a panorama that is not 2:1."),
        max_metres: float | None = Query(
            None, gt=0, description="Judge `in_map` by the metres estimate instead of the rule."),
        rerank: str = Query(
            DEFAULT_RERANK, description="The second stage: `auto` (the model's default), "
            "`none` (the search alone) or a shortlist depth (1 to 32)."),
    ) -> JSONResponse:
        """Where was this panorama (JPEG/PNG bytes) taken?"""
        data = await _image_body(request)
        result = await run_in_threadpool(localizer.query, data, top_k, name=name, force=force,
                                          max_metres=max_metres, rerank=rerank)
        return JSONResponse(result.to_dict())  # as is: the schema documents it, not re-checked

    @app.post("/v1/query/batch", response_model=BatchModel, responses=errors)
    async def query_batch(
        images: list[UploadFile] = File(..., description="Panoramas (multipart files)."),
        top_k: int = Query(DEFAULT_TOP_K, ge=1, le=1000),
        force: bool = Query(False),
        max_metres: float | None = Query(
            None, gt=0, description="Judge `in_map` by the metres estimate instead of the rule."),
        rerank: str = Query(
            DEFAULT_RERANK, description="The second stage: `auto` (the model's default), "
            "`none` (the search alone) or a shortlist depth (1 to 32)."),
    ) -> JSONResponse:
        """Several panoramas in one forward pass; each answer is labelled by its file name.
        An image that cannot be used gets ``{"query", "error"}`` in its place."""
        datas = [await image.read() for image in images]
        names = [image.filename or f"image-{i}" for i, image in enumerate(images)]
        results = await run_in_threadpool(localizer.query_each, datas, top_k, names=names,
                                          force=force, max_metres=max_metres, rerank=rerank)
        return JSONResponse({"answers": [
            {"query": name, "error": " ".join(str(r).split())}
            if isinstance(r, PanoramaError) else r.to_dict()
            for name, r in zip(names, results)]})

    @app.post("/v1/exemplars", response_model=AddedModel, status_code=201, responses=errors,
              openapi_extra=IMAGE_BODY)
    async def add_exemplar(
        request: Request,
        name: str = Query(..., description="The exemplar's name, unique in the map."),
        x: float | None = Query(None),
        y: float | None = Query(None),
        yaw_deg: float | None = Query(None),
        room: str | None = Query(None),
        scene: str | None = Query(None),
        force: bool = Query(False),
    ) -> Any:
        """Add a panorama to the map (kept inside the map directory); 409 while another
        process writes the map (retry after `Retry-After` seconds)."""
        if (x is None) != (y is None):
            raise HTTPException(422, "give both x and y, or neither")
        pose = None if x is None else Pose(name=name, x=x, y=y, yaw_deg=yaw_deg, room=room,
                                             scene=scene)
        data = await _image_body(request)
        added = await run_in_threadpool(localizer.add, data, name, pose, force=force)
        if added:
            return {"name": name, "added": True}
        held_as = await run_in_threadpool(localizer.held_as, data)
        return JSONResponse({"name": name, "added": False, "held_as": held_as}, 200)

    @app.delete("/v1/exemplars/{name}", response_model=RemovedModel, responses=errors)
    async def remove_exemplar(name: str) -> dict[str, Any]:
        """Remove an exemplar by name."""
        removed = await run_in_threadpool(localizer.remove, [name])
        return {"name": name, "removed": removed}

    @app.get("/v1/map", responses=errors)
    async def map_info() -> JSONResponse:
        """What `ocnn map info --json` says."""
        info = await run_in_threadpool(localizer.info)
        return JSONResponse(json.loads(json.dumps(info, default=str)))

    # ------------------------------------------------------------ tracks (ocnn_cli/tracking.py)
    tracks = tracks or TrackStore()
    tracking = Tracking(localizer)

    @app.post("/v1/tracks", response_model=TrackModel, status_code=201, responses=errors)
    async def create_track() -> dict[str, Any]:
        """Open a track for one stream of frames (at most `--max-tracks` open at once)."""
        track = await run_in_threadpool(tracks.create)
        note = await run_in_threadpool(tracking.note)
        return {"track": track, "idle_s": tracks.idle_s, "note": note}

    @app.post("/v1/tracks/{track}/frames", response_model=AnswerModel, responses=errors,
              openapi_extra=IMAGE_BODY)
    async def track_frame(
        request: Request,
        track: str,
        time_s: float = Query(..., description="When the frame was taken, in seconds."),
        dx: float | None = Query(None, description="Odometry since the last frame: metres "
                                 "forward (give dx, dy and dyaw_deg, or none)."),
        dy: float | None = Query(None, description="Metres to the right."),
        dyaw_deg: float | None = Query(None, description="Degrees turned clockwise."),
        top_k: int = Query(5, ge=1, le=1000),
        name: str | None = Query(None, description="The answer's `query` label."),
        force: bool = Query(False, description="Accept a panorama that is not 2:1."),
    ) -> JSONResponse:
        """One frame of a track: its answer alone and, in `filtered`, the track's."""
        given = [v is not None for v in (dx, dy, dyaw_deg)]
        if any(given) and not all(given):
            raise HTTPException(422, "odometry: give dx, dy and dyaw_deg together, or none")
        odometry = Odometry(dx, dy, dyaw_deg) if all(given) else None
        data = await _image_body(request)
        await run_in_threadpool(tracks.touch, track)  # 404 before the query's cost
        frame = await run_in_threadpool(tracking.frame, data, time_s, name, force)

        def step() -> dict[str, Any]:
            with tracks.update(track) as state:
                return tracking.step(state, frame, odometry, top_k).to_dict()

        return JSONResponse(await run_in_threadpool(step))

    @app.delete("/v1/tracks/{track}", response_model=ClosedTrackModel, responses=errors)
    async def delete_track(track: str) -> dict[str, Any]:
        """Close a track."""
        frames = await run_in_threadpool(tracks.delete, track)
        return {"track": track, "deleted": True, "frames": frames}

    @app.get("/healthz", response_model=HealthModel)
    async def health() -> dict[str, Any]:
        info = await run_in_threadpool(localizer.info)
        return {"status": "ok", "exemplars": info["exemplars"],
                "index_generation": info["index_generation"]}

    @app.get("/openapi.json", include_in_schema=False)
    async def openapi() -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url="/openapi.json", title="ocnn API",
            swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_ASSETS}/favicon-32x32.png")

    @app.get(DOCS_ASSETS + "/{asset}", include_in_schema=False)
    async def docs_asset(asset: str) -> FileResponse:
        """Swagger UI's files, from the swagger-ui-bundle-v2 package: nothing from the net."""
        if asset not in SWAGGER_ASSETS:
            raise HTTPException(404, f"no such docs file: {asset!r}")
        return FileResponse(swagger_ui_path / asset, media_type=SWAGGER_ASSETS[asset])

    return app


# ------------------------------------------------------------- the process `ocnn serve` runs


@dataclass(frozen=True)
class ServeSettings:
    """What `ocnn serve` hands each uvicorn worker (through the environment)."""

    map_path: Path | str  # a directory, or a database map's URI
    token_file: Path | None = None
    max_body: int = DEFAULT_MAX_BODY
    threads: int = 1  # the runtime's, FAISS's and OpenCV's threads per worker (`ocnn --threads`)
    log_requests: bool = False  # one line a request on stderr (`ocnn serve` without --quiet)
    tracks_path: Path | None = None  # the tracks' file, shared by the workers
    max_tracks: int = DEFAULT_MAX_TRACKS
    track_idle_s: float = DEFAULT_TRACK_IDLE_S

    def to_env(self) -> dict[str, str]:
        return {ENV_MAP: str(self.map_path), ENV_TOKEN_FILE: str(self.token_file or ""),
                ENV_MAX_BODY: str(self.max_body), ENV_THREADS: str(self.threads),
                ENV_LOG: "1" if self.log_requests else "",
                ENV_TRACKS: str(self.tracks_path or ""), ENV_MAX_TRACKS: str(self.max_tracks),
                ENV_TRACK_IDLE_S: str(self.track_idle_s)}

    @classmethod
    def from_env(cls) -> ServeSettings:
        token_file = os.environ.get(ENV_TOKEN_FILE) or None
        tracks_path = os.environ.get(ENV_TRACKS) or None
        return cls(as_location(os.environ[ENV_MAP]), Path(token_file) if token_file else None,
                   int(os.environ.get(ENV_MAX_BODY, DEFAULT_MAX_BODY)),
                   int(os.environ.get(ENV_THREADS, 1)), bool(os.environ.get(ENV_LOG)),
                   Path(tracks_path) if tracks_path else None,
                   int(os.environ.get(ENV_MAX_TRACKS, DEFAULT_MAX_TRACKS)),
                   float(os.environ.get(ENV_TRACK_IDLE_S, DEFAULT_TRACK_IDLE_S)))


def read_token(path: Path) -> str:
    """The token in ``path`` (whitespace stripped); ValueError if unreadable or empty."""
    try:
        token = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the token file ({exc})") from None
    if not token or any(c.isspace() for c in token):
        raise ValueError(f"{path}: the token file must hold one token (no spaces)")
    return token


def app_from_env() -> FastAPI:
    """uvicorn's app factory: the map opened, the model loaded and warmed, per worker."""
    settings = ServeSettings.from_env()
    # A spawned worker does not run the CLI's root: its thread pools (the runtime's, FAISS's
    # OpenMP, OpenCV's; loaded with this module) come from the settings.
    limit_threads(settings.threads)
    localizer = Localizer.open(settings.map_path, spelling=HTTP)
    embedder = localizer.embedder
    embedder.embed([np.zeros((*embedder.input_size, 3), np.uint8)])  # first query at speed
    token = read_token(settings.token_file) if settings.token_file else None
    tracks = TrackStore(settings.tracks_path or ":memory:", settings.max_tracks,
                        settings.track_idle_s)
    return create_app(localizer, token, settings.max_body, settings.log_requests, tracks)
