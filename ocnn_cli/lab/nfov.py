"""The four NFoV views of a dataset image, for the baselines that need a normal camera.

The world renders them (`ocnn world generate`, `nfov/<stem>_v0..v3.jpg` beside the
panoramas: yaw + 0, 90, 180, 270, as a normal-field-of-view camera on the robot would take
them); a folder without them (a user's own panoramas) gets views cut from the panorama
(`panorama.nfov_views`, the cube map's side faces at the same yaws).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ocnn_cli.lab.world.protocol import NFOV_DIR, nfov_paths
from ocnn_cli.models.images import load_panorama, read_image, resize
from ocnn_cli.panorama import nfov_views


def rendered_views(folder: Path) -> bool:
    """Whether a mapping or localization folder carries rendered NFoV views."""
    return (Path(folder) / NFOV_DIR).is_dir()


def pose_views(folder: Path, name: str, cut_size: int, size: int | None = None) -> np.ndarray:
    """(4, S, S, 3) uint8 views of image ``name`` in ``folder``.

    Rendered views as they are (or resized to ``size``) when the folder has them, else
    views of side ``size or cut_size`` cut from the panorama.
    """
    folder = Path(folder)
    if not rendered_views(folder):
        return nfov_views(load_panorama(folder / name), size or cut_size)
    views = [read_image(path) for path in nfov_paths(folder, name)]
    if size is not None:
        views = [resize(v, (size, size)) for v in views]
    return np.stack(views)
