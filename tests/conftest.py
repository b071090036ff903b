"""Shared fixtures: small panoramas with poses, and a small untrained O-CNN checkpoint."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

# Two OpenMP threads that spin-wait on each other can run 100x slower on a busy 2-core
# machine (measured here); one thread keeps the suite's time predictable.
torch.set_num_threads(1)

ASSETS = Path(__file__).resolve().parents[1] / "ocnn_cli" / "lab" / "world" / "assets"


def write_rgb(path: Path, image: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return path


def write_video(path: Path, frames: np.ndarray, fps: float) -> Path:
    """An MP4 of RGB ``frames`` (N, H, W, 3), written with OpenCV as a camera's app would."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                             (frames.shape[2], frames.shape[1]))
    assert writer.isOpened()
    for frame in frames:
        writer.write(np.ascontiguousarray(frame[..., ::-1]))
    writer.release()
    return path


def small_split(tmp_path_factory, name: str, **settings) -> Path:
    """home-11 as an evaluation split, small: 64x128, sparse lanes, no NFoV views, and
    ``settings`` (a `TestSplit` field each) for the queries."""
    from ocnn_cli.lab.world.datasets import generate_test_set
    from ocnn_cli.lab.world.protocol import SPARSE_SPACING, TestSplit

    folder = tmp_path_factory.mktemp(name)
    split = TestSplit(**{"spacing": SPARSE_SPACING, "nfov_size": 0, "size": (64, 128),
                         **settings})
    generate_test_set(folder, split, ["home-11"])
    return folder


def photo_panorama(index: int, size: tuple[int, int] = (64, 128)) -> np.ndarray:
    """A real-looking 2:1 panorama: shipped photographs side by side, shifted per index."""
    photos = sorted(ASSETS.glob("*.jpg"))
    height, width = size
    tiles = []
    for k in range(4):
        photo = cv2.imread(str(photos[(index + k) % len(photos)]))[..., ::-1]
        tiles.append(cv2.resize(photo, (width // 4, height), interpolation=cv2.INTER_AREA))
    return np.roll(np.concatenate(tiles, axis=1), index * 7, axis=1)


@pytest.fixture
def pano_dir(tmp_path: Path) -> Path:
    """Eight distinct photo panoramas with a poses.csv (x = index, y = 0, yaw = 0)."""
    folder = tmp_path / "panos"
    folder.mkdir()
    with (folder / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "scene", "room", "x", "y", "yaw_deg"])
        for i in range(8):
            write_rgb(folder / f"p{i}.png", photo_panorama(i))
            writer.writerow([f"p{i}.png", "test", str(i // 4), str(float(i)), "0", "0"])
    return folder


@pytest.fixture
def rendered_dir(tmp_path: Path) -> Path:
    """Eight rendered panoramas of an evaluation scene with their true poses."""
    from ocnn_cli.lab.world.render import render_panoramas
    from ocnn_cli.lab.world.scenes import load_scene

    scene = load_scene("home-11")
    xy = scene.sample_free(np.random.default_rng(3), 8)
    poses = np.c_[xy, np.zeros(8)]
    folder = tmp_path / "rendered"
    folder.mkdir()
    with (folder / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "scene", "room", "x", "y", "yaw_deg"])
        for i, image in enumerate(render_panoramas(scene, poses, (64, 128))):
            write_rgb(folder / f"p{i}.png", image)
            writer.writerow([f"p{i}.png", "home-11", "", *poses[i]])
    return folder


def _tiny(tmp_path_factory, name: str, seed: int | None = None) -> Path:
    """An untrained circular-padded O-CNN (no pretrained weights) saved with a card."""
    from ocnn_cli.models.ocnn import build_model
    from ocnn_cli.models.zoo import save_checkpoint

    with torch.random.fork_rng(enabled=seed is not None):  # the suite's random state stays
        if seed is not None:
            torch.manual_seed(seed)
        model = build_model("clcr", input_size=(80, 160), d=16, last_stage=3, output_stride=8,
                            pretrained=False).eval()
    path = tmp_path_factory.mktemp("ckpt") / f"{name}.safetensors"
    save_checkpoint(model, path, command="test fixture", data_fingerprint="none", iterations=0,
                    final_loss=None, calibration={"feature": [0.0, 1.0], "metres": [0.0, 3.0]})
    return path


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return _tiny(tmp_path_factory, "tiny")


@pytest.fixture(scope="session")
def other_tiny_checkpoint(tmp_path_factory) -> Path:
    """The same network as `tiny_checkpoint` with other weights: same descriptor size."""
    return _tiny(tmp_path_factory, "other-tiny", seed=7)
