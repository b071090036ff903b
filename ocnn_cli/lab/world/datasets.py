"""Datasets rendered from the virtual world (paper Sec. IV).

A dataset is a directory of PNG panoramas plus one `poses.csv` with the columns
`name,scene,room,x,y,yaw_deg,stage` and a few stage-specific ones:

- training (`stage=train`): `place` (a global place id), `role` (centre, near or far):
  for every training scene and room, picked places, 9 samples within `near_radius` of each
  and 4 farther ones in the same room, random yaw, random query-time appearance;
- mapping (`stage=mapping`): `step` (order along the path): a serpentine path through
  every room with an exemplar every `spacing` metres, yaw along the path, canonical look;
- localization (`stage=localization`): `nearest` (name of the nearest mapping exemplar)
  and `dist_to_map` (metres): random free positions up to `max_distance` from the path,
  random yaw, with an appearance change unless turned off.

A test split (`TestSplit`, paper Sec. IV) is, per scene, `mapping/` and `localization/`, and
for the rearranged condition `localization-rearranged/`: the same query poses and looks
rendered in `rearrange.rearranged_scene` (queries are drawn free in both scenes). With
`nfov_size > 0` every image also gets its four NFoV views (yaw + 0, 90, 180, 270), rendered,
in `nfov/<name stem>_v0..v3.jpg` beside it, a folder `ocnn map build` never looks into.
Positions are rounded to millimetres and yaws to 0.01 degree before rendering, so the CSV is
exact. Everything is seeded; the same arguments give the same bytes.
"""

from __future__ import annotations

import csv
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ocnn_cli.lab.world.processes import in_processes
from ocnn_cli.lab.world.protocol import (
    NFOV_DIR,
    NFOV_QUALITY,
    PANORAMA_SIZE,
    QUERIES_PER_ROOM,
    REARRANGED,
    SPARSE_SPACING,
    TestSplit,
    nfov_paths,
)
from ocnn_cli.lab.world.rearrange import rearranged_scene
from ocnn_cli.lab.world.render import Appearance, render_nfov, render_panoramas
from ocnn_cli.lab.world.scenes import TEST_SCENES, TRAIN_SCENES, Scene, load_scene

Progress = Callable[[int, int], None]  # (done, total) images
BATCH = 48  # poses rendered at once
COLUMNS = ("name", "scene", "room", "x", "y", "yaw_deg", "stage")


@dataclass(frozen=True)
class Sample:
    """One image to render: where, what it shows, and how it looks."""

    name: str
    scene: str
    room: int
    x: float
    y: float
    yaw_deg: float
    stage: str
    extra: tuple[tuple[str, object], ...] = ()
    appearance: Appearance | None = None

    def row(self) -> dict[str, object]:
        return {"name": self.name, "scene": self.scene, "room": self.room, "x": f"{self.x:.3f}",
                "y": f"{self.y:.3f}", "yaw_deg": f"{self.yaw_deg:.2f}", "stage": self.stage,
                **dict(self.extra)}


def _rng(seed: int, scene_id: str, stage: str) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(scene_id.encode()), zlib.crc32(stage.encode())])


def _pose(x: float, y: float, yaw: float) -> tuple[float, float, float]:
    return round(float(x), 3), round(float(y), 3), round(float(yaw) % 360.0, 2) % 360.0


def _free_points(scene: Scene, rng: np.random.Generator, n: int,
                 room: int | None = None) -> np.ndarray:
    """n free points, already rounded to millimetres (so still free as written)."""
    out = np.zeros((0, 2))
    while len(out) < n:
        pts = np.round(scene.sample_free(rng, n - len(out), room=room), 3)
        out = np.concatenate([out, pts[scene.is_free(pts)]])
    return out


def _around(scene: Scene, rng: np.random.Generator, centre: np.ndarray, room: int, n: int,
            radius: float, near: bool) -> np.ndarray:
    """n free points of `room` within `radius` of centre (near) or farther than it (far)."""
    out: list[np.ndarray] = []
    count = 0
    for _ in range(200):
        if near:
            r = radius * np.sqrt(rng.random(4 * n))
            a = rng.uniform(0, 2 * np.pi, 4 * n)
            pts = np.round(centre + np.c_[r * np.cos(a), r * np.sin(a)], 3)
            pts = pts[scene.is_free(pts) & (scene.room_at(pts) == room)]
        else:
            pts = _free_points(scene, rng, 4 * n, room)
            pts = pts[np.linalg.norm(pts - centre, axis=1) > radius]
        out.append(pts[: n - count])
        count += len(out[-1])
        if count >= n:
            return np.concatenate(out)
    raise RuntimeError(f"{scene.id}: no free space around {centre} in room {room}")


def training_samples(scene: Scene, seed: int = 0, places_per_room: int = 14, near: int = 9,
                     far: int = 4, near_radius: float | Sequence[float] = 0.5,
                     first_place: int = 0, appearance_change: bool = True) -> list[Sample]:
    """Paper Sec. IV training samples for one scene: places, 9 near, 4 far, per room.

    Several near radii are taken in turn, place by place (so that a room holds places of
    each scale); the far samples of a place lie beyond twice its radius.
    """
    radii = (near_radius,) if isinstance(near_radius, (int, float)) else tuple(near_radius)
    rng = _rng(seed, scene.id, "train")
    samples: list[Sample] = []
    place = first_place
    for room in scene.rooms:
        centres = _free_points(scene, rng, places_per_room, room.index)
        for k, centre in enumerate(centres):
            radius = radii[k % len(radii)]
            groups = [("centre", centre[None]),
                      ("near", _around(scene, rng, centre, room.index, near, radius, True)),
                      ("far", _around(scene, rng, centre, room.index, far, 2 * radius,
                                      False))]
            for role, pts in groups:
                for x, y in pts:
                    pose = _pose(x, y, rng.uniform(0, 360))
                    look = Appearance.random(rng) if appearance_change else None
                    samples.append(Sample(f"{scene.id}-{len(samples):05d}.png", scene.id,
                                          room.index, *pose, "train",
                                          (("place", place), ("role", role)), look))
            place += 1
    return samples


def mapping_samples(scene: Scene, spacing: float = SPARSE_SPACING, lane_spacing: float = 4.0,
                    margin: float = 0.3) -> list[Sample]:
    """A serpentine path through every room: lanes along the room's longer side, evenly
    spread about `lane_spacing` apart (shifted up to 1 m to pass furniture), an exemplar
    every `spacing` metres, yaw along the path. The default gives one or two lanes a room,
    so that queries lie 0 to 3 m from the path, as in the paper's evaluation."""
    samples: list[Sample] = []
    for room in scene.rooms:
        x0, y0, x1, y1 = room.rect
        along_x = (x1 - x0) >= (y1 - y0)
        a0, a1, b0, b1 = (x0, x1, y0, y1) if along_x else (y0, y1, x0, x1)
        n_lanes = max(1, round((b1 - b0) / lane_spacing))
        lanes = b0 + (np.arange(n_lanes) + 0.5) * (b1 - b0) / n_lanes
        steps = np.arange(a0 + margin + 0.2, a1 - margin - 0.2 + 1e-9, spacing)
        for i, nominal in enumerate(lanes):
            forward = i % 2 == 0
            ts = steps if forward else steps[::-1]
            best = None
            for shift in sorted(np.arange(-1.0, 1.01, 0.25), key=abs):  # dodge furniture
                other = np.full_like(ts, nominal + shift)
                pts = np.round(np.c_[ts, other] if along_x else np.c_[other, ts], 3)
                pts = pts[scene.is_free(pts, margin)]
                if best is None or len(pts) > len(best):
                    best = pts
            yaw = (90.0 if forward else 270.0) if along_x else (0.0 if forward else 180.0)
            for x, y in best:
                step = len(samples)
                samples.append(Sample(f"{step:05d}.png", scene.id, room.index, *_pose(x, y, yaw),
                                      "mapping", (("step", step),)))
    return samples


def localization_samples(scene: Scene, mapping: Sequence[Sample], count: int = 400,
                         seed: int = 0, max_distance: float = 3.0,
                         appearance_change: bool = True) -> list[Sample]:
    """Random free positions (area-uniform over all rooms) within max_distance of the map."""
    rng = _rng(seed, scene.id, "localization")
    exemplars = np.array([(s.x, s.y) for s in mapping])
    samples: list[Sample] = []
    while len(samples) < count:
        for p in _free_points(scene, rng, count - len(samples)):
            sample = _query_near_map(scene, mapping, exemplars, p, rng, len(samples),
                                     max_distance, appearance_change)
            if sample is not None:
                samples.append(sample)
    return samples


def _query_near_map(scene: Scene, mapping: Sequence[Sample], exemplars: np.ndarray,
                    point: np.ndarray, rng: np.random.Generator, index: int,
                    max_distance: float, appearance_change: bool,
                    room: int | None = None) -> Sample | None:
    """The query at ``point`` with a random heading and look, or None when it lies farther
    than ``max_distance`` from every exemplar (the heading is drawn either way, the look only
    for a kept query: the splits' random streams depend on that order)."""
    pose = _pose(point[0], point[1], rng.uniform(0, 360))
    gaps = np.hypot(exemplars[:, 0] - pose[0], exemplars[:, 1] - pose[1])
    j = int(gaps.argmin())
    if gaps[j] > max_distance:
        return None
    look = Appearance.random(rng) if appearance_change else None
    if room is None:
        room = int(scene.room_at([pose[:2]])[0])
    return Sample(f"{index:05d}.png", scene.id, room, *pose, "localization",
                  (("nearest", mapping[j].name), ("dist_to_map", f"{gaps[j]:.3f}")), look)


def room_queries(scene: Scene, mapping: Sequence[Sample], per_room: int = QUERIES_PER_ROOM,
                 seed: int = 0, max_distance: float = 3.0, appearance_change: bool = True,
                 also_free_in: Scene | None = None) -> list[Sample]:
    """`per_room` random free positions in every room within max_distance of the map (and
    free in `also_free_in` too, so that one set of queries serves both conditions)."""
    rng = _rng(seed, scene.id, "room-queries")
    exemplars = np.array([(s.x, s.y) for s in mapping])
    samples: list[Sample] = []
    for room in scene.rooms:
        got, tries = 0, 0
        while got < per_room:
            tries += 1
            if tries > 1000:
                raise RuntimeError(f"{scene.id}: too few free places in room {room.index} "
                                   f"within {max_distance} m of the map")
            points = _free_points(scene, rng, per_room - got, room.index)
            if also_free_in is not None:
                points = points[also_free_in.is_free(points)]
            for p in points:
                sample = _query_near_map(scene, mapping, exemplars, p, rng, len(samples),
                                         max_distance, appearance_change, room.index)
                if sample is not None:
                    samples.append(sample)
                    got += 1
    return samples


def write_dataset(out_dir: Path, samples: Sequence[Sample], size: tuple[int, int] = PANORAMA_SIZE,
                  nfov_size: int = 0, progress: Progress | None = None, done: int = 0,
                  total: int | None = None, rearranged_seed: int | None = None,
                  workers: int = 1) -> Path:
    """Render samples (any scenes) into out_dir with their poses.csv; returns the CSV path.

    rearranged_seed: render in `rearranged_scene(scene, seed)` instead of the mapped scene.
    workers > 1 renders batches in that many processes of one thread each (two threads of
    one process spin on each other on a busy machine; processes do not), with the same
    bytes. done/total offset the progress reports when one call is part of a bigger job.
    """
    out_dir = Path(out_dir)
    (out_dir / NFOV_DIR if nfov_size else out_dir).mkdir(parents=True, exist_ok=True)
    total = len(samples) if total is None else total
    extra = [k for k, _ in samples[0].extra] if samples else []
    jobs = [(out_dir, tuple(samples[i:i + BATCH]), size, nfov_size, rearranged_seed)
            for i in range(0, len(samples), BATCH)]
    if workers > 1 and len(jobs) > 1:
        for _, count in in_processes(_render_batch, [(job,) for job in jobs],
                                     min(workers, len(jobs)), _one_thread):
            done += count
            if progress:
                progress(done, total)
    else:
        for job in jobs:
            done += _render_batch(job)
            if progress:
                progress(done, total)
    path = out_dir / "poses.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*COLUMNS, *extra])
        writer.writeheader()
        writer.writerows(s.row() for s in samples)
    return path


def _one_thread() -> None:
    torch.set_num_threads(1)


def _render_batch(job: tuple) -> int:
    """Render and write one batch of samples; returns how many."""
    out_dir, batch, size, nfov_size, rearranged_seed = job
    by_scene: dict[str, list[int]] = {}
    for i, s in enumerate(batch):
        by_scene.setdefault(s.scene, []).append(i)
    for scene_id, idx in by_scene.items():
        scene = (load_scene(scene_id) if rearranged_seed is None
                 else rearranged_scene(scene_id, rearranged_seed))
        poses = np.array([(batch[i].x, batch[i].y, batch[i].yaw_deg) for i in idx])
        looks = [batch[i].appearance for i in idx]
        panos = render_panoramas(scene, poses, size, looks)
        views = render_nfov(scene, poses, nfov_size, looks) if nfov_size else None
        for j, i in enumerate(idx):
            _write_png(out_dir / batch[i].name, panos[j])
            if views is not None:
                for v, path in enumerate(nfov_paths(out_dir, batch[i].name)):
                    _write_jpeg(path, views[j, v])
    return len(batch)


def _write_jpeg(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                       [cv2.IMWRITE_JPEG_QUALITY, NFOV_QUALITY]):
        raise OSError(f"cannot write {path}")


def _write_png(path: Path, rgb: np.ndarray) -> None:
    # level 1: noisy renders barely compress better at higher levels, and cost 2x the time
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                       [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"cannot write {path}")


def generate_training_set(out_dir: Path, scenes: Sequence[str] = TRAIN_SCENES,
                          size: tuple[int, int] = PANORAMA_SIZE, seed: int = 0,
                          places_per_room: int = 14, nfov_size: int = 0,
                          appearance_change: bool = True,
                          progress: Progress | None = None,
                          near_radius: float | Sequence[float] = 0.5) -> Path:
    """The training set of all `scenes` in one directory; returns its poses.csv."""
    samples: list[Sample] = []
    for scene_id in scenes:
        first = 1 + max((dict(s.extra)["place"] for s in samples), default=-1)
        samples += training_samples(load_scene(scene_id), seed, places_per_room,
                                    near_radius=near_radius, first_place=first,
                                    appearance_change=appearance_change)
    return write_dataset(Path(out_dir), samples, size, nfov_size, progress)


def split_plans(split: TestSplit, scenes: Sequence[str] = TEST_SCENES
               ) -> list[tuple[str, str, list[Sample]]]:
    """(scene, folder, samples) of every folder of the split, before rendering."""
    plans = []
    for scene_id in scenes:
        scene = load_scene(scene_id)
        mapping = mapping_samples(scene, split.spacing, split.lane_spacing)
        if split.queries_per_scene:
            queries = localization_samples(scene, mapping, split.queries_per_scene, split.seed,
                                           split.max_distance, split.appearance_change)
        else:
            queries = room_queries(scene, mapping, split.queries_per_room, split.seed,
                                   split.max_distance, split.appearance_change,
                                   rearranged_scene(scene_id, split.seed))
        plans += [(scene_id, "mapping", mapping), (scene_id, "localization", queries)]
        if split.rearranged:
            plans.append((scene_id, REARRANGED, queries))
    return plans


def generate_test_set(out_dir: Path, split: TestSplit = TestSplit(),
                      scenes: Sequence[str] = TEST_SCENES,
                      progress: Progress | None = None, workers: int = 1) -> list[Path]:
    """Per scene: `out_dir/<scene>/mapping/`, `.../localization/` and, for the rearranged
    condition, `.../localization-rearranged/`; returns their poses.csv paths. workers: render
    processes (see `write_dataset`)."""
    plans = split_plans(split, scenes)
    total = sum(len(s) for _, _, s in plans)
    paths, done = [], 0
    for scene_id, folder, samples in plans:
        moved = split.seed if folder == REARRANGED else None
        paths.append(write_dataset(Path(out_dir) / scene_id / folder, samples, split.size,
                                   split.nfov_size, progress, done, total, moved, workers))
        done += len(samples)
    return paths
