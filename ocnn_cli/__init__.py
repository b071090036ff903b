"""ocnn: omnidirectional CNN place recognition and navigation for 360-degree cameras.

``from ocnn_cli import Localizer`` is the Python API (docs/API.md); it is imported on first
use, so importing ``ocnn_cli`` stays light (no torch, FAISS or OpenCV).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"
__all__ = ["Answer", "Localizer", "Match", "__version__"]

if TYPE_CHECKING:
    from ocnn_cli.localize import Answer, Localizer, Match


def __getattr__(name: str) -> Any:
    if name in ("Answer", "Localizer", "Match"):
        from ocnn_cli import localize

        return getattr(localize, name)
    raise AttributeError(f"module 'ocnn_cli' has no attribute {name!r}")
