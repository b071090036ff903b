"""The virtual world: scenes, renderer, datasets and the `ocnn world` commands."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections import deque
from pathlib import Path

import cv2
import numpy as np
import pytest
import world_golden
from ocnn_cli.models.poses import read_pose_rows
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.lab.bench.evalset import DATA_DIR, default_test_dir
from ocnn_cli.lab.nfov import pose_views
from ocnn_cli.lab.world import datasets
from ocnn_cli.lab.world.furniture import MOVABLE
from ocnn_cli.lab.world.protocol import TestSplit
from ocnn_cli.lab.world.rearrange import rearranged_scene
from ocnn_cli.lab.world.render import Appearance, render_nfov, render_panoramas
from ocnn_cli.lab.world.scenes import (
    BOX_KINDS,
    ROOM_COUNTS,
    SCENE_IDS,
    TEST_SCENES,
    TRAIN_SCENES,
    VALIDATION_SCENES,
    load_scene,
)

SIZE = (64, 128)


@pytest.fixture(scope="module")
def home():
    return load_scene("home-11")


def _free_poses(scene, n, seed=0):
    rng = np.random.default_rng(seed)
    return np.c_[scene.sample_free(rng, n), rng.uniform(0, 360, n)]


# ---------------------------------------------------------------- scenes


def test_ids_and_splits():
    assert len(SCENE_IDS) == 15
    assert TRAIN_SCENES == tuple(f"home-{i:02d}" for i in range(2, 11)) + ("office-02",)
    assert VALIDATION_SCENES == ("home-01", "office-01")
    assert TEST_SCENES == ("home-11", "home-12", "office-03")
    splits = (TRAIN_SCENES, VALIDATION_SCENES, TEST_SCENES)
    assert sorted(sum(splits, ())) == sorted(SCENE_IDS)  # each scene in exactly one split
    for name, scenes in zip(("train", "val", "test"), splits):
        assert {load_scene(s).split for s in scenes} == {name}


def test_unknown_scene_names_the_id():
    with pytest.raises(ValueError, match="home-99"):
        load_scene("home-99")


@pytest.mark.parametrize("scene_id", SCENE_IDS)
def test_floor_plan(scene_id):
    scene = load_scene(scene_id)
    lo, hi = ROOM_COUNTS[scene.kind]
    assert lo <= len(scene.rooms) <= hi
    for room in scene.rooms:
        x0, y0, x1, y1 = room.rect
        assert room.area >= 30.0 and min(x1 - x0, y1 - y0) >= 4.5
        assert room.lights and all(2.0 < light.position[2] < 3.0 for light in room.lights)
    for door in scene.doors:
        assert 0.9 <= door.span[1] - door.span[0] <= 1.2
    # every room reachable through doors
    seen, todo = {0}, deque([0])
    while todo:
        r = todo.popleft()
        for door in scene.doors:
            if r in door.rooms:
                other = door.rooms[1] if door.rooms[0] == r else door.rooms[0]
                if other not in seen:
                    seen.add(other)
                    todo.append(other)
    assert seen == set(range(len(scene.rooms)))
    furniture = scene.boxes[scene.box_kind == BOX_KINDS.index("furniture")]
    assert furniture[:, 5].max() <= 2.2 and furniture[:, 2].min() >= 0.0
    assert (scene.box_kind == BOX_KINDS.index("picture")).sum() >= 2 * len(scene.rooms)


def test_office_and_home_kinds():
    assert {load_scene(s).kind for s in SCENE_IDS if s.startswith("home")} == {"home"}
    offices = [load_scene(s) for s in SCENE_IDS if s.startswith("office")]
    assert {s.kind for s in offices} == {"office"}
    assert any(r.kind == "open-plan" for s in offices for r in s.rooms)


@pytest.fixture(scope="module")
def golden():
    return json.loads(world_golden.GOLDEN.read_text())


@pytest.mark.parametrize("scene_id", SCENE_IDS)
def test_scene_geometry_and_render_match_the_golden_values(golden, scene_id):
    """A change here moves the world the shipped weights and docs/RESULTS.md were made in."""
    scene = load_scene(scene_id)
    want = golden["scenes"][scene_id]
    assert world_golden.geometry(scene) == want["geometry"]
    got = world_golden.render(scene)
    assert got["pose"] == want["render"]["pose"]
    if got["sha256"] != want["render"]["sha256"]:  # float rounding of another machine
        np.testing.assert_allclose(got["mean_rgb"], want["render"]["mean_rgb"], atol=0.5)
        np.testing.assert_allclose(got["block_means"], want["render"]["block_means"], atol=3.0)


def test_training_and_sparse_test_poses_match_the_golden_values(golden):
    assert world_golden.splits_fingerprint() == golden["splits"]
    # the flags of the sparse split give it back, image for image
    sparse = TestSplit(spacing=0.5, queries_per_scene=400, nfov_size=0)
    for scene_id, folder, samples in datasets.split_plans(sparse):
        digest = world_golden.samples_digest(samples)
        assert digest == golden["splits"][f"{scene_id}/sparse-{folder}"]


def test_scenes_are_deterministic_across_processes_and_differ(golden):
    """Two fresh interpreters (different hash seeds) build the same scenes, pixel for pixel."""
    script = Path(world_golden.__file__)
    runs = []
    for hash_seed in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed, "PYTHONPATH": str(script.parents[1])}
        out = subprocess.run([sys.executable, str(script), "--print"], env=env, check=True,
                             capture_output=True, text=True, timeout=120).stdout
        runs.append(json.loads(out))
    assert runs[0] == runs[1]
    assert {s: f["geometry"] for s, f in runs[0].items()} == {
        s: f["geometry"] for s, f in golden["scenes"].items()}
    assert len({f["geometry"]["sha256"] for f in runs[0].values()}) == len(SCENE_IDS)
    assert len({f["render"]["sha256"] for f in runs[0].values()}) == len(SCENE_IDS)


def test_free_space_queries(home):
    rng = np.random.default_rng(1)
    pts = home.sample_free(rng, 300)
    assert pts.shape == (300, 2) and home.is_free(pts).all()
    assert (home.room_at(pts) >= 0).all()
    inside = home.sample_free(rng, 50, room=2)
    assert (home.room_at(inside) == 2).all()
    x0, y0, x1, y1 = home.bounds
    assert home.room_at([[x0 - 5, y0 - 5]])[0] == -1
    assert not home.is_free([[x0 - 5, y0 - 5]])[0]
    wall = home.rooms[0].rect
    assert not home.is_free([[wall[0] + 0.1, (wall[1] + wall[3]) / 2]])[0]  # next to a wall
    fur = home.boxes[home.box_kind == BOX_KINDS.index("furniture")][0]
    centre = [[(fur[0] + fur[3]) / 2, (fur[1] + fur[4]) / 2]]
    assert not home.is_free(centre, margin=0.0)[0]


# ---------------------------------------------------------------- rendering


def test_yaw_is_a_column_roll(home):
    h, w = SIZE
    xy = _free_poses(home, 1)[0, :2]
    base = render_panoramas(home, [[*xy, 0.0]], SIZE)[0]
    for k in (1, 37, w // 2, w - 3):
        turned = render_panoramas(home, [[*xy, k * 360.0 / w]], SIZE)[0]
        np.testing.assert_array_equal(turned, np.roll(base, -k, axis=1))
    half = render_panoramas(home, [[*xy, 10.5 * 360.0 / w]], SIZE)[0].astype(float)
    lo, hi = np.roll(base, -10, axis=1).astype(float), np.roll(base, -11, axis=1).astype(float)
    between = np.abs(half - (lo + hi) / 2).mean()
    assert between < np.abs(lo - hi).mean()  # half a column between the two neighbours


def test_shapes_and_batches(home):
    poses = _free_poses(home, 5)
    batch = render_panoramas(home, poses, SIZE)
    assert batch.shape == (5, *SIZE, 3) and batch.dtype == np.uint8
    np.testing.assert_array_equal(batch[3], render_panoramas(home, poses[3:4], SIZE)[0])
    views = render_nfov(home, poses[:2], 32)
    assert views.shape == (2, 4, 32, 32, 3) and views.dtype == np.uint8
    with pytest.raises(ValueError, match="H x 2H"):
        render_panoramas(home, poses, (64, 64))
    with pytest.raises(ValueError, match="poses"):
        render_panoramas(home, np.zeros((2, 2)), SIZE)


def test_rendering_is_deterministic_and_scenes_differ(home):
    poses = _free_poses(home, 2)
    look = Appearance.random(np.random.default_rng(3))
    a = render_panoramas(home, poses, SIZE, look)
    assert a.tobytes() == render_panoramas(home, poses, SIZE, look).tobytes()
    other = load_scene("office-03")
    b = render_panoramas(other, _free_poses(other, 2), SIZE, look)
    assert a.tobytes() != b.tobytes()


def test_appearance_change(home):
    poses = _free_poses(home, 3)
    canonical = render_panoramas(home, poses, SIZE)
    np.testing.assert_array_equal(canonical, render_panoramas(home, poses, SIZE, Appearance()))
    looks = [Appearance.random(np.random.default_rng(i)) for i in range(3)]
    changed = render_panoramas(home, poses, SIZE, looks)
    for c, d, look in zip(canonical, changed, looks, strict=True):
        assert np.abs(c.astype(int) - d.astype(int)).mean() > 1.0
        assert 0.6 <= look.gain <= 1.4 and abs(look.height) <= 0.05
        assert 2.0 <= look.noise <= 6.0 and all(0.85 <= t <= 1.15 for t in look.tint)
    brighter = render_panoramas(home, poses[:1], SIZE, Appearance(gain=1.3))[0]
    assert brighter.mean() > canonical[0].mean()


def test_nfov_views_match_the_panorama(home):
    """render_nfov and cutting views out of a panorama (ocnn_cli.panorama) agree."""
    from ocnn_cli.panorama import nfov_views

    def coarse(views):  # compare layouts, not texels resampled twice
        return np.stack([cv2.resize(v, (16, 16), interpolation=cv2.INTER_AREA)
                         for v in views]).astype(float)

    pose = _free_poses(home, 1, seed=4)
    views = render_nfov(home, pose, 64)[0]
    direct = coarse(views)
    cut = coarse(nfov_views(render_panoramas(home, pose, (256, 512))[0], 64))
    same = np.abs(direct - cut).mean(axis=(1, 2, 3))
    shifted = np.abs(direct - np.roll(cut, 1, axis=0)).mean(axis=(1, 2, 3))
    assert (same < 8).all() and (4 * same < shifted).all()
    turned = render_nfov(home, pose + [0, 0, 90], 64)[0]
    assert np.abs(turned[0].astype(int) - views[1]).mean() < 1.0


def test_sift_finds_keypoints():
    sift = cv2.SIFT_create()
    counts = []
    for scene_id in TEST_SCENES:
        scene = load_scene(scene_id)
        views = render_nfov(scene, _free_poses(scene, 3, seed=2), 256)
        counts += [len(sift.detect(cv2.cvtColor(v, cv2.COLOR_RGB2GRAY), None))
                   for v in views.reshape(-1, 256, 256, 3)]
    assert np.median(counts) >= 100


# ---------------------------------------------------------------- datasets


def _check_labels(scene, samples):
    xy = np.array([(s.x, s.y) for s in samples])
    assert scene.is_free(xy).all()
    np.testing.assert_array_equal(scene.room_at(xy), [s.room for s in samples])


def test_training_samples(home):
    samples = datasets.training_samples(home, seed=0, places_per_room=2)
    assert len(samples) == len(home.rooms) * 2 * 14
    _check_labels(home, samples)
    by_place: dict[int, list] = {}
    for s in samples:
        by_place.setdefault(dict(s.extra)["place"], []).append(s)
    for group in by_place.values():
        centre = next(s for s in group if dict(s.extra)["role"] == "centre")
        for s in group:
            d = np.hypot(s.x - centre.x, s.y - centre.y)
            role = dict(s.extra)["role"]
            assert (role != "near" or d <= 0.5 + 1e-3) and (role != "far" or d > 1.0)
            assert s.room == centre.room and s.appearance is not None
        assert sorted(dict(s.extra)["role"] for s in group).count("near") == 9
    assert samples == datasets.training_samples(home, seed=0, places_per_room=2)
    mixed = datasets.training_samples(home, seed=0, places_per_room=2, near_radius=(0.1, 0.5))
    spread: dict[int, float] = {}
    for s in mixed:
        if dict(s.extra)["role"] == "near":
            centre = next(c for c in mixed if dict(c.extra)["place"] == dict(s.extra)["place"])
            spread[dict(s.extra)["place"]] = max(spread.get(dict(s.extra)["place"], 0.0),
                                                 float(np.hypot(s.x - centre.x, s.y - centre.y)))
    radii = [spread[p] for p in sorted(spread)]
    assert all(r <= 0.1 + 1e-3 for r in radii[::2]) and max(radii[1::2]) > 0.2


def test_mapping_and_localization_samples(home):
    mapping = datasets.mapping_samples(home)
    _check_labels(home, mapping)
    assert {s.room for s in mapping} == set(range(len(home.rooms)))
    assert all(s.appearance is None for s in mapping)
    steps = np.array([(s.x, s.y) for s in mapping])
    gaps = np.linalg.norm(np.diff(steps, axis=0), axis=1)
    assert np.isclose(np.median(gaps), 0.5)
    queries = datasets.localization_samples(home, mapping, 60, seed=1)
    assert len(queries) == 60
    _check_labels(home, queries)
    d = np.array([float(dict(q.extra)["dist_to_map"]) for q in queries])
    assert d.max() <= 3.0 and all(q.appearance is not None for q in queries)
    fixed = datasets.localization_samples(home, mapping, 5, seed=1, appearance_change=False)
    assert all(q.appearance is None for q in fixed)


def test_render_processes_write_the_same_bytes(tmp_path, home):
    samples = datasets.mapping_samples(home)[:datasets.BATCH + 5]
    for workers in (1, 2):
        datasets.write_dataset(tmp_path / str(workers), samples, (16, 32), nfov_size=8,
                               workers=workers)
    files = sorted(p.relative_to(tmp_path / "1") for p in (tmp_path / "1").rglob("*.*"))
    assert len(files) == 1 + 5 * len(samples)
    for f in files:
        assert (tmp_path / "1" / f).read_bytes() == (tmp_path / "2" / f).read_bytes()


def test_write_dataset(tmp_path, home):
    samples = datasets.mapping_samples(home)[:5]
    csv_path = datasets.write_dataset(tmp_path / "m", samples, (32, 64), nfov_size=16)
    rows = read_pose_rows(csv_path)
    assert [r["name"] for r in rows] == [s.name for s in samples]
    assert list(rows[0])[:7] == ["name", "scene", "room", "x", "y", "yaw_deg", "stage"]
    image = cv2.imread(str(tmp_path / "m" / rows[0]["name"]))
    assert image.shape == (32, 64, 3)
    assert cv2.imread(str(tmp_path / "m" / "nfov" / "00000_v3.jpg")).shape == (16, 16, 3)
    assert sorted(p.name for p in (tmp_path / "m").iterdir() if p.is_file()) == [
        *sorted(s.name for s in samples), "poses.csv"]  # views only in nfov/
    pose = np.array([[float(rows[0][k]) for k in ("x", "y", "yaw_deg")]])
    np.testing.assert_array_equal(image[..., ::-1], render_panoramas(home, pose, (32, 64))[0])


# ---------------------------------------------------------------- the CLI

runner = CliRunner()


def test_cli_list():
    result = runner.invoke(app, ["world", "list"])
    assert result.exit_code == 0, result.output
    assert "home-01" in result.output and "office-03" in result.output


def test_cli_render_writes_a_2_to_1_png(tmp_path):
    out = tmp_path / "pano.png"
    result = runner.invoke(app, ["world", "render", "home-11", "--x", "3", "--y", "3", "--yaw",
                                 "45", "--size", "32x64", str(out)])
    assert result.exit_code == 0, result.output
    assert cv2.imread(str(out)).shape == (32, 64, 3)
    result = runner.invoke(app, ["world", "render", "home-11", "--nfov", "--size", "16",
                                 str(tmp_path / "nfov.png")])
    assert result.exit_code == 0, result.output
    assert cv2.imread(str(tmp_path / "nfov.png")).shape == (16, 64, 3)


@pytest.mark.parametrize("args, message", [
    (["render", "home-99", "x.png"], "home-99"),
    (["render", "home-11", "--size", "12x5", "x.png"], "H x 2H"),
    (["render", "home-11", "--size", "big", "x.png"], "HxW"),
    (["render", "home-11", "--x", "-50", "--y", "0", "x.png"], "not inside any room"),
    (["preview", "nowhere", "x.png"], "nowhere"),
    (["generate", "out", "--split", "validation"], "use train, val or test"),
    (["generate", "out", "--split", "test", "--scene", "home-01"], "not a test scene"),
    # a validation scene never enters a training set
    (["generate", "out", "--split", "train", "--scene", "office-01"], "not a train scene"),
])
def test_cli_bad_input_is_one_line(tmp_path, args, message):
    result = runner.invoke(app, ["world", *args])
    assert result.exit_code != 0
    assert result.exception is None or isinstance(result.exception, SystemExit)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("error:")


def test_cli_generate_small(tmp_path):
    result = runner.invoke(app, ["world", "generate", str(tmp_path / "test"), "--split", "test",
                                 "--scene", "office-03", "--queries", "4", "--size", "16x32",
                                 "--spacing", "0.5", "--nfov-size", "0", "--quiet"])
    assert result.exit_code == 0, result.output
    loc = read_pose_rows(tmp_path / "test" / "office-03" / "localization")
    assert len(loc) == 4 and {"nearest", "dist_to_map"} <= set(loc[0])
    mapping = read_pose_rows(tmp_path / "test" / "office-03" / "mapping")
    assert len(mapping) > 20 and all(r["stage"] == "mapping" for r in mapping)
    result = runner.invoke(app, ["world", "generate", str(tmp_path / "train"), "--split",
                                 "train", "--scene", "home-02", "--places", "1", "--size",
                                 "16x32", "--near-radius", "0.1", "--quiet"])
    assert result.exit_code == 0, result.output
    rows = read_pose_rows(tmp_path / "train")
    assert len(rows) == 14 * len(load_scene("home-02").rooms)
    assert {r["role"] for r in rows} == {"centre", "near", "far"}
    centres = {r["place"]: r for r in rows if r["role"] == "centre"}
    gaps = {role: [np.hypot(float(r["x"]) - float(centres[r["place"]]["x"]),
                            float(r["y"]) - float(centres[r["place"]]["y"]))
                   for r in rows if r["role"] == role] for role in ("near", "far")}
    assert max(gaps["near"]) <= 0.1 + 1e-3 < 0.2 < min(gaps["far"])
    result = runner.invoke(app, ["world", "generate", str(tmp_path / "bad"), "--split", "train",
                                 "--near-radius", "0"])
    assert result.exit_code != 0 and "--near-radius" in result.output
    assert not (tmp_path / "bad").exists()


def test_cli_generate_val_is_the_test_layout_of_the_held_out_scenes(tmp_path):
    result = runner.invoke(app, ["world", "generate", str(tmp_path / "val"), "--split", "val",
                                 "--queries-per-room", "1", "--size", "16x32", "--spacing",
                                 "0.5", "--rearranged", "--quiet"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "val").iterdir()) == ["home-01", "office-01"]
    for scene in VALIDATION_SCENES:
        rooms = len(load_scene(scene).rooms)
        for folder in ("localization", "localization-rearranged"):
            assert len(read_pose_rows(tmp_path / "val" / scene / folder)) == rooms
        assert read_pose_rows(tmp_path / "val" / scene / "mapping")


def test_cli_preview(tmp_path):
    out = tmp_path / "preview.png"
    result = runner.invoke(app, ["world", "preview", "office-03", str(out), "--panoramas", "1"])
    assert result.exit_code == 0, result.output
    assert cv2.imread(str(out)).shape[1] > 1000


# ---------------------------------------------------------------- the evaluation protocol


@pytest.fixture(scope="module")
def dense_plans():
    return {(scene, folder): samples for scene, folder, samples in
            datasets.split_plans(TestSplit(rearranged=True), ["home-11"])}


def test_default_split_is_dense_with_500_queries_a_room(home, dense_plans):
    mapping = dense_plans["home-11", "mapping"]
    _check_labels(home, mapping)
    xy = np.array([(s.x, s.y) for s in mapping])
    rooms = np.array([s.room for s in mapping])
    gaps = np.linalg.norm(np.diff(xy, axis=0), axis=1)[rooms[1:] == rooms[:-1]]
    along = gaps[gaps < 1.0]  # steps along a lane (not the turn to the next lane)
    assert np.isclose(np.median(along), 0.1) and (along <= 0.1 + 1e-6).mean() > 0.9
    # where furniture leaves a hole in a lane the next exemplar is a whole step further
    assert np.allclose(np.round(along / 0.1), along / 0.1, atol=0.02)
    assert len(mapping) > 4 * len(datasets.mapping_samples(home))
    queries = dense_plans["home-11", "localization"]
    _check_labels(home, queries)
    assert np.bincount([q.room for q in queries]).tolist() == [500] * len(home.rooms)
    d = np.array([float(dict(q.extra)["dist_to_map"]) for q in queries])
    assert d.max() <= 3.0 and d.min() >= 0.0
    qxy = np.array([(q.x, q.y) for q in queries])
    nearest = np.linalg.norm(qxy[:, None] - xy[None], axis=2).min(axis=1)
    np.testing.assert_allclose(nearest, d, atol=1e-3)
    assert all(q.appearance is not None for q in queries)


def test_rearranged_queries_are_the_same_poses_free_in_both_scenes(dense_plans):
    queries = dense_plans["home-11", "localization"]
    assert dense_plans["home-11", datasets.REARRANGED] == queries  # same poses and looks
    moved = rearranged_scene("home-11")
    assert moved.is_free(np.array([(q.x, q.y) for q in queries])).all()


def test_rearranged_scenes_differ_only_in_movable_furniture():
    for scene_id in TEST_SCENES:
        mapped, moved = load_scene(scene_id), rearranged_scene(scene_id)
        assert moved.rooms == mapped.rooms and moved.doors == mapped.doors
        furniture = BOX_KINDS.index("furniture")
        for scene in (mapped, moved):  # every furniture box belongs to one placed item
            assert ((scene.box_item >= 0) == (scene.box_kind == furniture)).all()
        fixed = mapped.box_kind != furniture  # walls, lintels, pictures, lamps: unchanged
        keep = moved.box_kind != furniture
        np.testing.assert_array_equal(moved.boxes[keep], mapped.boxes[fixed])
        np.testing.assert_array_equal(moved.face_tex[keep], mapped.face_tex[fixed])
        before = {(p.name, p.footprint) for p in mapped.furniture}
        after = {(p.name, p.footprint) for p in moved.furniture}
        changed = before ^ after
        assert len(changed) >= 5 and all(name in MOVABLE for name, _ in changed)
        for i, placed in enumerate(moved.furniture):  # new pieces stand on free floor
            box = moved.boxes[moved.box_item == i]
            assert (box[:, 2] >= 0).all() and (box[:, 5] <= 2.2).all()
            room = mapped.rooms[placed.room].rect
            x0, y0, x1, y1 = placed.footprint
            assert room[0] - 1e-6 <= x0 and x1 <= room[2] + 1e-6
            assert room[1] - 1e-6 <= y0 and y1 <= room[3] + 1e-6
        if scene_id == "home-11":  # seeded: a fresh build is the same; another seed is not
            rearranged_scene.cache_clear()
            np.testing.assert_array_equal(rearranged_scene(scene_id).boxes, moved.boxes)
            assert not np.array_equal(rearranged_scene(scene_id, seed=1).boxes, moved.boxes)


def test_every_split_setting_names_its_own_folder():
    base = TestSplit()
    variants = [TestSplit(spacing=0.5), TestSplit(lane_spacing=3.0),
                TestSplit(queries_per_room=50), TestSplit(queries_per_scene=400),
                TestSplit(max_distance=2.0), TestSplit(seed=1),
                TestSplit(appearance_change=False), TestSplit(nfov_size=0),
                TestSplit(rearranged=True), TestSplit(size=(64, 128))]
    names = {split.name for split in [base, *variants]}
    assert len(names) == 1 + len(variants)
    assert {default_test_dir(s) for s in [base, *variants]} == {
        DATA_DIR / n for n in names}
    with pytest.raises(ValueError, match="per room"):
        TestSplit(queries_per_scene=10, rearranged=True)


def test_cli_generate_writes_both_conditions_with_rendered_views(tmp_path):
    out = tmp_path / "test"
    result = runner.invoke(app, ["world", "generate", str(out), "--split", "test", "--scene",
                                 "home-11", "--queries-per-room", "4", "--spacing", "0.5",
                                 "--size", "16x32", "--nfov-size", "24", "--rearranged",
                                 "--quiet"])
    assert result.exit_code == 0, result.output
    scene = out / "home-11"
    rooms = len(load_scene("home-11").rooms)
    for folder in ("mapping", "localization", datasets.REARRANGED):
        rows = read_pose_rows(scene / folder)
        assert len(list((scene / folder / "nfov").iterdir())) == 4 * len(rows)
    loc = read_pose_rows(scene / "localization")
    assert len(loc) == 4 * rooms and loc == read_pose_rows(scene / datasets.REARRANGED)
    differ = [not np.array_equal(cv2.imread(str(scene / "localization" / r["name"])),
                                 cv2.imread(str(scene / datasets.REARRANGED / r["name"])))
              for r in loc]
    assert 0 < sum(differ) < len(loc)  # a moved piece is in view of some queries, not all
    # the baselines' views: the rendered ones where the folder has them, else cut
    views = pose_views(scene / "localization", loc[0]["name"], cut_size=16)
    assert views.shape == (4, 24, 24, 3)
    assert pose_views(scene / "localization", loc[0]["name"], 16, size=12).shape == (4, 12, 12,
                                                                                     3)
    shutil.rmtree(scene / "mapping" / "nfov")
    assert pose_views(scene / "mapping", "00000.png", cut_size=16).shape == (4, 16, 16, 3)
    result = runner.invoke(app, ["world", "generate", str(out), "--split", "test", "--queries",
                                 "5", "--rearranged"])
    assert result.exit_code != 0 and "--queries-per-room" in result.stderr
