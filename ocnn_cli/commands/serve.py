"""`ocnn serve`: the resident localization service (HTTP, FastAPI on uvicorn)."""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path

import typer

from ocnn_cli.commands.common import MapOption, fail, map_path_or_default, stderr, user_errors
from ocnn_cli.defaults import DEFAULT_HOST, DEFAULT_MAX_BODY_MB, DEFAULT_PORT


def is_loopback(host: str) -> bool:
    """Whether ``host`` binds to this machine only (127.0.0.0/8, ::1 or localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def serve(
    map_path: Path | None = MapOption,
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
) -> None:
    """Serve queries and map changes over HTTP (API: /docs, docs/API.md)."""
    from ocnn_cli.localize import Localizer
    from ocnn_cli.service import ServeSettings, read_token

    map_path = map_path_or_default(map_path)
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
    from ocnn_cli.models.runtime import default_threads  # the root callback's --threads

    settings = ServeSettings(map_path.resolve(), token_file.resolve() if token_file else None,
                             int(max_body_mb * 1024 * 1024), default_threads())
    os.environ.update(settings.to_env())
    stderr.print(f"serving {map_path} ({count} exemplars) on http://{host}:{port} "
                 f"with {workers} worker(s); API at /docs", markup=False)
    import uvicorn

    uvicorn.run("ocnn_cli.service:app_from_env", factory=True, host=host, port=port,
                workers=workers, log_level="warning", access_log=False)
