"""One PoseNet per map: a mapping folder's NFoV training views, training, the equivalent command.

Training data: each mapping panorama's four NFoV views (the world's rendered ones where the
folder has them, else cut from the panorama: `ocnn_cli.lab.nfov`; yaw offsets 0/90/180/270),
each labelled with the panorama's position and the compass heading of its optical axis,
``yaw + offset`` (docs/CONVENTIONS.md: column c of a panorama with yaw Y looks at heading
Y + c * 360 / W, and `nfov_maps` centres the view at column offset / 360 * W). A panorama
without a yaw is taken to have yaw 0.

Used by `ocnn train posenet` and by the bench's `posenet` method (which caches the models).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ocnn_cli.lab.command_line import command_line
from ocnn_cli.lab.nfov import pose_views, rendered_views
from ocnn_cli.models.posenet import PoseNet, PoseNetCard, PoseNetConfig, train_posenet
from ocnn_cli.models.poses import read_poses
from ocnn_cli.models.zoo import save_checkpoint
from ocnn_cli.panorama import NFOV_YAWS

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
    """sha256 of the mapping poses.csv (and of the view source, where views are rendered)."""
    data = (Path(mapping_dir) / "poses.csv").read_bytes()
    return hashlib.sha256(data + (b"\nrendered-nfov" if rendered_views(mapping_dir)
                                  else b"")).hexdigest()


def exemplar_views(mapping_dir: Path, nfov_size: int) -> MapViews:
    """Read a mapping folder (panoramas + poses.csv) and every panorama's four views
    (the rendered ones resized to ``nfov_size`` where the folder has them, else cut)."""
    mapping_dir = Path(mapping_dir)
    poses = read_poses(mapping_dir / "poses.csv")
    if not poses:
        raise FileNotFoundError(f"{mapping_dir / 'poses.csv'}: no exemplars")
    names = list(poses)
    views, positions, headings = [], [], []
    for name in names:
        pose = poses[name]
        views.append(pose_views(mapping_dir, name, nfov_size, nfov_size))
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
