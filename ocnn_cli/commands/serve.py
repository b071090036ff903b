"""`ocnn serve`: the resident localization service (HTTP, FastAPI on uvicorn)."""

from __future__ import annotations

import ipaddress
import os
import socket
import tempfile
from pathlib import Path

import typer

from ocnn_cli.commands.common import MapOption, fail, map_path_or_default, stderr, user_errors
from ocnn_cli.defaults import (
    DEFAULT_HOST,
    DEFAULT_MAX_BODY_MB,
    DEFAULT_MAX_TRACKS,
    DEFAULT_PORT,
    DEFAULT_TRACK_IDLE_S,
)


def is_loopback(host: str) -> bool:
    """Whether ``host`` binds to this machine only (127.0.0.0/8, ::1 or localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def serve(
    map_path: str | None = MapOption,
    host: str = typer.Option(DEFAULT_HOST, help="Address to bind; loopback unless a token."),
    port: int = typer.Option(DEFAULT_PORT, min=0, max=65535, help="TCP port (0: any free port)."),
    workers: int = typer.Option(1, min=1, help="Processes, each with the model and the map."),
    token_file: Path | None = typer.Option(
        None, "--token-file", help="File holding a token every request must send as "
        "'Authorization: Bearer TOKEN'; required to bind a non-loopback address.",
        show_default="none: no token, loopback only",
    ),
    max_body_mb: float = typer.Option(DEFAULT_MAX_BODY_MB, "--max-body-mb", min=0.001,
                                      help="Largest request body in MiB (413 above it)."),
    quiet: bool = typer.Option(False, "--quiet", "-q",
                               help="No request log (one line on stderr a request)."),
    max_tracks: int = typer.Option(DEFAULT_MAX_TRACKS, "--max-tracks", min=1,
                                   help="Most tracks open at once (429 above it)."),
    track_idle_s: float = typer.Option(DEFAULT_TRACK_IDLE_S, "--track-idle-s", min=1.0,
                                       help="A track without a frame this long is closed."),
) -> None:
    """Serve queries and map changes over HTTP (API: /docs, docs/API.md).

    Prints the address it listens on (the port bound, with --port 0), then one line a
    request unless --quiet."""
    from ocnn_cli.localize import Localizer
    from ocnn_cli.service import ServeSettings, read_token
    from ocnn_cli.track_store import TRACKS_DB

    map_path = map_path_or_default(map_path)
    host = host.strip("[]")
    if not is_loopback(host) and token_file is None:
        fail(f"--host {host} is not a loopback address: refusing to serve the map to the "
             "network without --token-file")
    if token_file is not None:
        try:
            read_token(token_file)
        except ValueError as exc:
            fail(str(exc))
    with user_errors(), Localizer.open(map_path) as localizer:
        count = localizer.info()["exemplars"]
        shown = localizer.path  # a URI without its password
    from ocnn_cli.models.runtime import default_threads  # the root callback's --threads

    with tempfile.TemporaryDirectory(prefix="ocnn-tracks-") as tracks_dir:
        settings = ServeSettings(map_path.resolve() if isinstance(map_path, Path) else map_path,
                                 token_file.resolve() if token_file else None,
                                 int(max_body_mb * 1024 * 1024), default_threads(),
                                 log_requests=not quiet,
                                 tracks_path=Path(tracks_dir) / TRACKS_DB,
                                 max_tracks=max_tracks, track_idle_s=track_idle_s)
        os.environ.update(settings.to_env())
        listener = listen(host, port)
        bound = listener.getsockname()[1]
        stderr.print(f"serving {shown} ({count} exemplars) on {url(host, bound)} "
                     f"with {workers} worker(s); API at /docs", markup=False)
        import uvicorn

        # uvicorn serves the socket bound here (its --fd), so the port printed is the one bound
        uvicorn.run("ocnn_cli.service:app_from_env", factory=True, fd=listener.fileno(),
                    workers=workers, log_level="warning", access_log=False)


def listen(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host``:``port`` (0: any free port) and listening; a one-line
    error and exit 2 when it cannot be (the port is in use, the address is not this
    machine's)."""
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
        listener = socket.socket(family, kind, proto)
    except (OSError, UnicodeError) as exc:
        fail(f"--host {host}: cannot listen there ({getattr(exc, 'strerror', None) or exc})")
    try:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # Accepted connections inherit it (Linux). uvicorn wraps a passed socket as AF_UNIX,
        # so asyncio never sets TCP_NODELAY itself, and Nagle's algorithm against the
        # client's delayed ACK held every answer about 40 ms.
        listener.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        listener.bind(address)
        listener.listen(2048)
    except OSError as exc:
        listener.close()
        fail(f"cannot listen on {url(host, port)}: {exc.strerror or exc}")
    listener.set_inheritable(True)  # uvicorn's worker processes serve it too
    return listener


def url(host: str, port: int) -> str:
    """``http://host:port``, an IPv6 address in brackets (RFC 3986)."""
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"
