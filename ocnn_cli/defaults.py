"""The product's defaults, one place for each: the CLI's options, the service and the Python
API read them here.

Standard library only: every command module imports it for its help texts, and a command's
``--help`` must not pay for torch, FAISS or OpenCV.
"""

from __future__ import annotations

import os

MAP_ENV = "OCNN_MAP"  # the environment variable naming the map (a directory or a URI)
DEFAULT_MAP = "ocnn-map"  # the map directory when neither --map nor $OCNN_MAP says
DEFAULT_MAP_HELP = f"${MAP_ENV} or ./{DEFAULT_MAP}"  # the same, as the help texts show it
DEFAULT_MODEL = "ocnn-clcr"  # the shipped model a new map is built with
DEFAULT_TOP_K = 5  # exemplars listed in an answer
DEFAULT_RERANK = "auto"  # the second stage: the model's default (ocnn_cli/rerank.py RERANK)
DEFAULT_EVERY = 0.5  # seconds between the frames sampled from a video
DEFAULT_HOST = "127.0.0.1"  # `ocnn serve` binds to loopback
DEFAULT_PORT = 8765
DEFAULT_MAX_BODY_MB = 32.0  # the largest request body the service reads, in MiB
DEFAULT_MAX_BODY = int(DEFAULT_MAX_BODY_MB * 1024 * 1024)  # the same in bytes
# A COLMAP perspective view cut from a panorama: the panorama's column 0 lies this many degrees
# clockwise from the view's optical axis (180: the view looks at the centre column).
DEFAULT_VIEW_HEADING = 180.0
DEFAULT_PAIRS_TOP_K = 10  # `ocnn export pairs`: exemplars a query (hloc's pairs files)
DEFAULT_MAX_TRACKS = 64  # tracks the service keeps open at once (each a few hundred numbers)
DEFAULT_TRACK_IDLE_S = 300.0  # a track without a frame this long is closed


def default_map_path() -> str:
    """``$OCNN_MAP`` or ``./ocnn-map``: so `map build` then `query` needs no flag."""
    return os.environ.get(MAP_ENV) or DEFAULT_MAP
