"""The PoseNet baseline on the bench: one PoseNet trained per map, cached, four views a query.

Training (`ocnn_cli.lab.posenet_maps`): each mapping panorama's four NFoV views, labelled with
the panorama's position and each view's heading.

A query's four views each predict a position; each prediction is assigned the nearest map
node and the mode of the four nodes is the answer (`models.posenet.mode_of_nodes`).
Per-query time counts reading the panorama, cutting the views, the network and the
assignment; training (or loading the cached model) is not counted, as building a map is not.

Cache: one checkpoint per (map, settings, code version) under ``./ocnn-data/posenet-cache/``,
keyed by the sha256 of the mapping poses.csv, the PoseNet settings and the code version;
its card records the equivalent ``ocnn train posenet`` command.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ocnn_cli.lab.bench.method import Method, Predictions
from ocnn_cli.lab.nfov import pose_views
from ocnn_cli.lab.posenet_maps import (
    exemplar_views,
    map_fingerprint,
    posenet_command,
    train_map_posenet,
)
from ocnn_cli.models.posenet import PoseNet, PoseNetCard, PoseNetConfig, code_version, locate
from ocnn_cli.models.poses import read_poses
from ocnn_cli.models.zoo import CheckpointError, load_model

CACHE_DIR = Path("ocnn-data") / "posenet-cache"


class PoseNetMethod(Method):
    """PoseNet trained on the map's exemplar views; the mode of the four views' nodes."""

    name = "posenet"
    has_rotation = False
    has_distance = False

    def __init__(
        self,
        config: PoseNetConfig = PoseNetConfig(),
        cache_dir: str | Path = CACHE_DIR,
        progress: Callable[[int, int], None] | None = None,
    ) -> None:
        config.validate()
        self.config = config
        self.cache_dir = Path(cache_dir)
        self.progress = progress
        self.trainings = 0  # models trained (not loaded from the cache) by this instance
        self.training_seconds: dict[str, float] = {}  # per mapping folder, from the card

    def cache_path(self, mapping_dir: Path) -> Path:
        key = hashlib.sha256(
            json.dumps(
                {"map": map_fingerprint(mapping_dir), "config": self.config.as_dict(),
                 "code": code_version()},
                sort_keys=True,
            ).encode()
        ).hexdigest()[:24]
        return self.cache_dir / f"posenet-{key}.safetensors"

    def model_for(self, mapping_dir: Path) -> tuple[PoseNet, PoseNetCard]:
        """The map's PoseNet from the cache, or trained now and cached."""
        path = self.cache_path(mapping_dir)
        fingerprint = map_fingerprint(mapping_dir)
        if path.exists() and path.with_suffix(".json").exists():
            try:
                model, card = load_model(path, data_fingerprint=fingerprint)
                if isinstance(card, PoseNetCard):
                    return model, card
            except CheckpointError:
                pass  # a damaged or foreign entry: retrain over it
        data = exemplar_views(mapping_dir, self.config.nfov_size)
        total = self.config.iterations
        on_step = None if self.progress is None else (lambda step, _: self.progress(step, total))
        model, card = train_map_posenet(
            mapping_dir, path, self.config, posenet_command(mapping_dir, path, self.config),
            on_step=on_step, data=data,
        )
        self.trainings += 1
        return model, card

    def localize(self, mapping_dir: Path, queries_dir: Path) -> Predictions:
        mapping_dir, queries_dir = Path(mapping_dir), Path(queries_dir)
        model, card = self.model_for(mapping_dir)
        self.training_seconds[str(mapping_dir)] = float(card.summary.get("seconds", 0))
        map_poses = read_poses(mapping_dir / "poses.csv")
        names = list(map_poses)
        nodes = np.asarray([(map_poses[n].x, map_poses[n].y) for n in names], np.float64)
        predicted, seconds = [], []
        for name in read_poses(queries_dir / "poses.csv"):
            start = time.perf_counter()
            views = pose_views(queries_dir, name, self.config.nfov_size, self.config.nfov_size)
            predicted.append(names[locate(model, views, nodes)])
            seconds.append(time.perf_counter() - start)
        return Predictions(exemplar=predicted, rotation_deg=None, feature_distance=None,
                           metres=None, seconds_per_query=seconds)
