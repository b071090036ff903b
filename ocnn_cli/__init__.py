"""ocnn: omnidirectional CNN place recognition and navigation for 360-degree cameras.

``from ocnn_cli import Localizer, Pose`` is the Python API (docs/API.md); the names are
imported on first use, so importing ``ocnn_cli`` stays light (no torch, FAISS or OpenCV).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"
__all__ = ["Answer", "Localizer", "Match", "Odometry", "PanoramaError", "Pose", "__version__"]

# The public names and the module each is defined in.
_PUBLIC = {
    "Answer": "ocnn_cli.localize",
    "Localizer": "ocnn_cli.localize",
    "Match": "ocnn_cli.localize",
    "Odometry": "ocnn_cli.models.tracking",
    "PanoramaError": "ocnn_cli.models.images",
    "Pose": "ocnn_cli.models.poses",
}

if TYPE_CHECKING:
    from ocnn_cli.localize import Answer, Localizer, Match
    from ocnn_cli.models.images import PanoramaError
    from ocnn_cli.models.poses import Pose
    from ocnn_cli.models.tracking import Odometry


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'ocnn_cli' has no attribute {name!r}")
