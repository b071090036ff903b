"""The policy's distance field over an `Embedder`: render the views, compare descriptors.

The feature distance is the method's own: min over rolls for roll methods, roll 0 otherwise.
"""

from __future__ import annotations

import numpy as np

from ocnn_cli.descriptors import Embedder
from ocnn_cli.lab.navigation.policy import Episode
from ocnn_cli.lab.world.protocol import PANORAMA_SIZE
from ocnn_cli.lab.world.render import render_panoramas
from ocnn_cli.models.rolls import feature_distance, roll_distances, rotation_from_roll_distances


class EmbedderField:
    """Renders the views (one batch a search) and compares descriptors with the exemplar's."""

    def __init__(self, embedder: Embedder, size: tuple[int, int] = PANORAMA_SIZE) -> None:
        self.embedder = embedder
        self.size = size
        self._goal: tuple[tuple, np.ndarray] | None = None  # the last exemplar's descriptor

    def _target(self, episode: Episode) -> np.ndarray:
        key = (episode.scene.id, *np.asarray(episode.target, float).tolist())
        if self._goal is None or self._goal[0] != key:
            image = render_panoramas(episode.scene, episode.target[None], self.size)
            self._goal = (key, self.embedder.embed(image))
        return self._goal[1]

    def _embed(self, episode: Episode, poses: np.ndarray) -> np.ndarray:
        return self.embedder.embed(render_panoramas(episode.scene, poses, self.size,
                                                    episode.look))

    def distances(self, episode: Episode, positions: np.ndarray, yaw: float) -> np.ndarray:
        poses = np.c_[positions, np.full(len(positions), yaw)]
        z = self._embed(episode, poses)
        return feature_distance(z, self._target(episode), roll=self.embedder.roll)[:, 0]

    def rotation(self, episode: Episode, pose: np.ndarray) -> float | None:
        if not self.embedder.roll:
            return None
        z = self._embed(episode, np.asarray(pose, float)[None])
        return float(rotation_from_roll_distances(roll_distances(z, self._target(episode)))[0, 0])
