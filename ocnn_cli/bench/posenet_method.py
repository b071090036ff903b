"""The PoseNet baseline on the bench: one PoseNet trained per map, cached, four views a query.

Training data: each mapping panorama's four NFoV views (cube side faces, `nfov_views`, at
yaw offsets 0/90/180/270), each labelled with the panorama's position and the compass
heading of its optical axis, ``yaw + offset`` (docs/CONVENTIONS.md: column c of a panorama
with yaw Y looks at heading Y + c * 360 / W, and `nfov_maps` centres the view at column
offset / 360 * W). A panorama without a yaw is taken to have yaw 0.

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
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from models.posenet import PoseNet, PoseNetCard, PoseNetConfig, code_version, locate, train_posenet
from models.zoo import CheckpointError, load_model, save_checkpoint
from ocnn_cli.bench.methods import Method, Predictions
from ocnn_cli.command_line import command_line
from ocnn_cli.panorama import NFOV_YAWS, load_panorama, nfov_views
from ocnn_cli.poses import read_poses

CACHE_DIR = Path("ocnn-data") / "posenet-cache"
# The settings `ocnn train posenet` exposes; the others keep their PoseNetConfig defaults.
CLI_SETTINGS = ("iterations", "batch", "lr", "nfov_size", "seed")


@dataclass
class MapViews:
    """A map's training views with their labels, and its nodes."""

    views: np.ndarray  # (4N, S, S, 3) uint8, panorama i's views at 4i .. 4i + 3
    positions: np.ndarray  # (4N, 2) metres
    headings: np.ndarray  # (4N,) degrees, each view's optical axis
    names: list[str]  # (N,) exemplar names, in poses.csv order
    nodes: np.ndarray  # (N, 2) exemplar positions
    fingerprint: str  # sha256 of the mapping poses.csv


def view_headings(yaw_deg: float, offsets: tuple[float, ...] = NFOV_YAWS) -> np.ndarray:
    """The compass headings of `nfov_views`'s views of a panorama taken at ``yaw_deg``."""
    return (float(yaw_deg) + np.asarray(offsets, np.float64)) % 360.0


def map_fingerprint(mapping_dir: Path) -> str:
    return hashlib.sha256((Path(mapping_dir) / "poses.csv").read_bytes()).hexdigest()


def exemplar_views(mapping_dir: Path, nfov_size: int) -> MapViews:
    """Read a mapping folder (panoramas + poses.csv) and cut every panorama's four views."""
    mapping_dir = Path(mapping_dir)
    poses = read_poses(mapping_dir / "poses.csv")
    if not poses:
        raise FileNotFoundError(f"{mapping_dir / 'poses.csv'}: no exemplars")
    names = list(poses)
    views, positions, headings = [], [], []
    for name in names:
        pose = poses[name]
        views.append(nfov_views(load_panorama(mapping_dir / name), nfov_size))
        positions.extend([(pose.x, pose.y)] * len(NFOV_YAWS))
        headings.extend(view_headings(pose.yaw_deg or 0.0))
    return MapViews(
        views=np.concatenate(views),
        positions=np.asarray(positions, np.float32),
        headings=np.asarray(headings, np.float32),
        names=names,
        nodes=np.asarray([(poses[n].x, poses[n].y) for n in names], np.float64),
        fingerprint=map_fingerprint(mapping_dir),
    )


def posenet_command(map_data: Path, out: Path, config: PoseNetConfig) -> str:
    """The `ocnn train posenet` command line that trains ``config`` on ``map_data``.

    Settings the command has no option for are recorded in the card's config; when they
    differ from the defaults the line says so, so a card never claims a command it was not.
    """
    line = command_line(["train", "posenet"], {"map_data": map_data, "out": out,
                        **{name: getattr(config, name) for name in CLI_SETTINGS}})
    default = PoseNetConfig()
    others = {f.name: getattr(config, f.name) for f in fields(config)
              if f.name not in CLI_SETTINGS and getattr(config, f.name) != getattr(default, f.name)}
    return line + (f"  # with {json.dumps(others, sort_keys=True)}" if others else "")


def train_map_posenet(
    mapping_dir: Path,
    out: Path,
    config: PoseNetConfig,
    command: str,
    on_step: Callable[[int, float], None] | None = None,
    data: MapViews | None = None,
) -> tuple[PoseNet, PoseNetCard]:
    """Train a PoseNet on a mapping folder's views, save it at ``out``; return it and its card."""
    data = data or exemplar_views(mapping_dir, config.nfov_size)
    out = Path(out).with_suffix(".safetensors")
    model, summary = train_posenet(
        data.views, data.positions, data.headings, config, on_step=on_step,
        state_path=out.with_suffix(".state.pt"), log_path=out.with_suffix(".log.jsonl"),
    )
    card = save_checkpoint(model, out, command=command, data_fingerprint=data.fingerprint,
                           summary=summary)
    out.with_suffix(".state.pt").unlink(missing_ok=True)
    return model, card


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
            views = nfov_views(load_panorama(queries_dir / name), self.config.nfov_size)
            predicted.append(names[locate(model, views, nodes)])
            seconds.append(time.perf_counter() - start)
        return Predictions(exemplar=predicted, rotation_deg=None, feature_distance=None,
                           metres=None, seconds_per_query=seconds)
