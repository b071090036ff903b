"""Shared fixtures: small panoramas with poses, and a small untrained O-CNN checkpoint."""

from __future__ import annotations

import csv
import json
import struct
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


def photo_map(root: Path, model: str) -> Path:
    """A map of eight photo panoramas (80x160) at x = 0..7 m, y = 0, rooms 0 and 1, built by
    ``model`` under ``root``; returns the map's path (the panoramas are in ``root/panos``)."""
    from ocnn_cli.descriptors import load_embedder
    from ocnn_cli.mapping import build_map

    panos = root / "panos"
    panos.mkdir()
    rows = ["name,scene,room,x,y,yaw_deg"]
    for i in range(8):
        write_rgb(panos / f"p{i}.png", photo_panorama(i, (80, 160)))
        rows.append(f"p{i}.png,test,{i // 4},{float(i)},0,0")
    (panos / "poses.csv").write_text("\n".join(rows) + "\n")
    map_path = root / "map"
    build_map(panos, map_path, load_embedder(model))
    return map_path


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


def _tiny(tmp_path_factory, name: str, seed: int | None = None,
          openset: dict | None = None) -> Path:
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
                    final_loss=None, calibration={"feature": [0.0, 1.0], "metres": [0.0, 3.0]},
                    openset=openset)
    return path


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    return _tiny(tmp_path_factory, "tiny")


@pytest.fixture(scope="session")
def other_tiny_checkpoint(tmp_path_factory) -> Path:
    """The same network as `tiny_checkpoint` with other weights: same descriptor size."""
    return _tiny(tmp_path_factory, "other-tiny", seed=7)


@pytest.fixture(scope="session")
def ruled_checkpoint(tmp_path_factory) -> Path:
    """The tiny O-CNN with a "not in the map" rule in its card (what calibrates a track's
    filter, ocnn_cli/tracking.py)."""
    rule = {"format": "ocnn-open-set-rule/1", "features": ["distance"], "mean": [0.3],
            "scale": [0.1], "weights": [-2.0], "bias": 0.0, "threshold": 0.5, "fitted": {}}
    return _tiny(tmp_path_factory, "ruled", openset=rule)


# --- reconstructions written from the formats' published specifications ---------------------
# OpenSfM (docs "Reconstruction file format"): shots with `rotation` (axis-angle) and
# `translation`, world to camera, x_cam = R x_world + t. COLMAP ("Output Format"): images.txt
# `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` then a POINTS2D line; images.bin / cameras.bin
# the same fields little-endian. Both camera frames are x right, y down, z forward, and an
# equirectangular camera's centre column looks along +z.


def heading_vector(heading_deg: float) -> np.ndarray:
    """The unit ground direction of a compass heading (docs/CONVENTIONS.md)."""
    h = np.radians(heading_deg)
    return np.array([np.sin(h), np.cos(h), 0.0])


def camera_looking(heading_deg: float, x: float, y: float, z: float):
    """(R, t) world to camera of an upright camera at (x, y, z) whose optical axis (+z) looks
    along ``heading_deg``."""
    forward = heading_vector(heading_deg)
    right = heading_vector(heading_deg + 90.0)
    down = np.array([0.0, 0.0, -1.0])
    rotation = np.stack([right, down, forward])  # rows: the camera's axes in the world
    return rotation, -rotation @ np.array([x, y, z], float)


def panorama_camera(x: float, y: float, z: float, yaw_deg: float):
    """(R, t) of an equirectangular camera whose column 0 looks along ``yaw_deg``: its centre
    column (+z) looks the other way."""
    return camera_looking(yaw_deg + 180.0, x, y, z)


def axis_angle(rotation: np.ndarray) -> list[float]:
    return cv2.Rodrigues(np.asarray(rotation, np.float64))[0].ravel().tolist()


def quaternion(rotation: np.ndarray) -> list[float]:
    """(w, x, y, z) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(rotation, np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    return q


def write_opensfm(path: Path, reconstructions: list[dict]) -> Path:
    """reconstruction.json from [{name: (R, t)}, ...] (spherical cameras, no GPS) or from
    ready-made reconstruction objects."""
    data = []
    for shots in reconstructions:
        if "shots" in shots:
            data.append(shots)
            continue
        data.append({
            "cameras": {"v2 ricoh theta 1024 512 spherical": {
                "projection_type": "spherical", "width": 1024, "height": 512}},
            "shots": {name: {"camera": "v2 ricoh theta 1024 512 spherical",
                             "rotation": axis_angle(r), "translation": list(map(float, t)),
                             "capture_time": 0.0, "orientation": 1}
                      for name, (r, t) in shots.items()},
            "points": {},
        })
    path.write_text(json.dumps(data))
    return path


COLMAP_MODEL_IDS = {"SIMPLE_PINHOLE": (0, 3), "PINHOLE": (1, 4), "EQUIRECTANGULAR": (17, 2)}


def write_colmap(folder: Path, views: dict, camera: str = "EQUIRECTANGULAR",
                 binary: bool = False, size: tuple[int, int] = (128, 64)) -> Path:
    """A COLMAP sparse model in ``folder`` (cameras + images, text or binary) from
    {name: (R, t)}, every image on one camera of model ``camera``."""
    folder.mkdir(parents=True, exist_ok=True)
    model_id, n_params = COLMAP_MODEL_IDS[camera]
    width, height = size
    params = [float(width), float(height)] if camera == "EQUIRECTANGULAR" else (
        [width / 2.0, width / 2.0, height / 2.0] + [height / 2.0] * (n_params - 3))
    items = [(i, name, [float(v) for v in quaternion(r)], [float(v) for v in t])
             for i, (name, (r, t)) in enumerate(views.items(), start=1)]
    if binary:
        with (folder / "cameras.bin").open("wb") as handle:
            handle.write(struct.pack("<Q", 1))
            handle.write(struct.pack("<iiQQ", 1, model_id, width, height))
            handle.write(struct.pack(f"<{n_params}d", *params))
        with (folder / "images.bin").open("wb") as handle:
            handle.write(struct.pack("<Q", len(items)))
            for image_id, name, q, t in items:
                handle.write(struct.pack("<I7dI", image_id, *q, *t, 1))
                handle.write(name.encode() + b"\x00")
                points = [(10.5, 20.5, -1), (30.0, 40.0, 7)][: image_id % 3]
                handle.write(struct.pack("<Q", len(points)))
                for px, py, pid in points:
                    handle.write(struct.pack("<ddq", px, py, pid))
        return folder / "images.bin"
    (folder / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n"
        f"1 {camera} {width} {height} {' '.join(map(str, params))}\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(items)}"]
    for image_id, name, q, t in items:
        lines.append(" ".join(map(repr, [image_id, *q, *t, 1])) + f" {name}")
        lines.append("" if image_id % 2 else "10.5 20.5 -1 30.0 40.0 7")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    return folder / "images.txt"


# --- PostgreSQL with pgvector (tests/postgres.py): one throwaway server for the session -----


@pytest.fixture(scope="session")
def pg_cluster():
    """A real Postgres + pgvector on 127.0.0.1 at an ephemeral port, stopped at the end."""
    from ocnn_cli.lab.postgres import throwaway

    with throwaway() as cluster:
        yield cluster


@pytest.fixture(scope="session")
def pg_database(pg_cluster) -> str:
    """The URI (no map) of one database of `pg_cluster`: the session's maps live in it."""
    return pg_cluster.new_database("ocnn_test")


@pytest.fixture
def pg_map(pg_database, request) -> str:
    """A map URI of its own for each test: several maps in one database."""
    name = "".join(c if c.isalnum() else "_" for c in request.node.name)[-60:]
    return f"{pg_database}?map={name}"
