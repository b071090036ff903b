"""Poses from structure from motion: OpenSfM's reconstruction.json and COLMAP's text and
binary models, written here from the formats' specifications (conftest.py), read back as
ocnn's poses, through the library and `ocnn map build --poses`."""

from __future__ import annotations

import json
import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    camera_looking,
    heading_vector,
    panorama_camera,
    photo_panorama,
    write_colmap,
    write_opensfm,
    write_rgb,
)
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.sfm.geometry import ReconstructionError, rotation_from_axis_angle
from ocnn_cli.sfm.poses import SfmOptions, read_reconstruction

runner = CliRunner()
RNG = np.random.default_rng(27)
# Arbitrary places and headings (not multiples of 90 degrees), camera about 1.2 m up.
TRUE = {f"p{i}.png": (float(x), float(y), float(z), float(yaw)) for i, (x, y, z, yaw) in
        enumerate(zip(RNG.uniform(-5, 5, 6), RNG.uniform(-5, 5, 6), RNG.uniform(1.1, 1.3, 6),
                      [0.0, 37.5, 90.0, 181.25, 270.0, 359.0]))}


def _panorama_views(poses=TRUE) -> dict:
    return {name: panorama_camera(*pose) for name, pose in poses.items()}


def _angle(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _assert_poses(found: dict, expected=TRUE, scale: float = 1.0) -> None:
    assert sorted(found) == sorted(expected)
    for name, (x, y, z, yaw) in expected.items():
        pose = found[name]
        assert abs(pose.x - x * scale) < 1e-6 and abs(pose.y - y * scale) < 1e-6, name
        assert abs(pose.z - z * scale) < 1e-6, name
        assert _angle(pose.yaw_deg, yaw) < 1e-6 and 0 <= pose.yaw_deg < 360, name


def test_opensfm_shots_become_camera_centres_and_column_zero_headings(tmp_path):
    path = write_opensfm(tmp_path / "reconstruction.json", [_panorama_views()])
    poses = read_reconstruction(path)
    _assert_poses(poses.poses)
    assert poses.warnings and "scale is not known" in poses.warnings[0]


def test_yaw_agrees_with_the_spherical_projection_of_opensfm_and_colmap(tmp_path):
    """A world point that OpenSfM's and COLMAP's equirectangular models put at column u
    (azimuth atan2(x, z) from the image centre, growing to the right) is, by ocnn's
    convention, at heading yaw + u * 360 / W. Cameras here are turned by random rotations
    about the vertical, not built from a heading."""
    width = 1024
    base = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # upright, optical axis +y
    shots = {}
    for i in range(8):
        turn = rotation_from_axis_angle(np.array([0.0, 0.0, RNG.uniform(-math.pi, math.pi)]))
        rotation = base @ turn
        shots[f"s{i}.png"] = (rotation, -rotation @ RNG.uniform(-3, 3, 3))
    poses = read_reconstruction(write_opensfm(tmp_path / "r.json", [shots])).poses
    for name, (rotation, t) in shots.items():
        centre = -rotation.T @ t
        for heading in RNG.uniform(0, 360, 5):
            point = centre + 4.0 * heading_vector(heading)
            bearing = rotation @ point + t
            u = (math.atan2(bearing[0], bearing[2]) / (2 * math.pi) + 0.5) * width
            ocnn_heading = poses[name].yaw_deg + u * 360.0 / width
            assert _angle(ocnn_heading, heading) < 1e-6


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_equirectangular_model_text_and_binary(tmp_path, binary):
    images = write_colmap(tmp_path / "sparse" / "0", _panorama_views(), binary=binary)
    for path in (images, images.parent, tmp_path / "sparse"):  # the file, the model, the models
        poses = read_reconstruction(path)
        _assert_poses(poses.poses)
        assert poses.warnings  # COLMAP has no metric scale


def test_colmap_perspective_views_named_by_prefix_with_the_view_heading(tmp_path):
    """panorama_sfm.py's reference view `pano_camera0/NAME` looks at the panorama's centre
    column (column 0 is 180 degrees from its axis); another view looks at column 0 itself."""
    views = {}
    for name, (x, y, z, yaw) in TRUE.items():
        views[f"pano_camera0/{name}"] = camera_looking(yaw + 180.0, x, y, z)
        views[f"pano_camera1/{name}"] = camera_looking(yaw + 90.0, x, y, z)
        views[f"front/{name}"] = camera_looking(yaw, x, y, z)
    write_colmap(tmp_path / "m", views, camera="PINHOLE")
    _assert_poses(read_reconstruction(tmp_path / "m",
                                      SfmOptions(view_prefix="pano_camera0/")).poses)
    _assert_poses(read_reconstruction(tmp_path / "m", SfmOptions(
        view_prefix="front/", view_heading=0.0)).poses)
    with pytest.raises(ReconstructionError, match="--view-prefix"):
        read_reconstruction(tmp_path / "m", SfmOptions(view_prefix="nothing/"))


def test_scale_by_factor_or_by_a_known_distance(tmp_path):
    path = write_opensfm(tmp_path / "r.json", [_panorama_views()])
    found = read_reconstruction(path, SfmOptions(scale="2.5"))
    _assert_poses(found.poses, scale=2.5)
    assert not found.warnings
    a, b = np.array(TRUE["p0.png"][:3]), np.array(TRUE["p3.png"][:3])
    metres = 7.0
    scale = metres / np.linalg.norm(a - b)
    _assert_poses(read_reconstruction(path, SfmOptions(scale=f"p0.png,p3.png,{metres}")).poses,
                  scale=scale)
    for bad, message in [("0", "positive"), ("x", "not a number"), ("p0.png,nope,3", "nope"),
                         ("p0.png,p3.png", "NAME_A,NAME_B,METRES"), ("nan", "positive")]:
        with pytest.raises(ReconstructionError, match=message):
            read_reconstruction(path, SfmOptions(scale=bad))


def test_gps_means_metres_without_a_warning(tmp_path):
    path = write_opensfm(tmp_path / "r.json", [_panorama_views()])
    data = json.loads(path.read_text())
    for shot in data[0]["shots"].values():
        shot["gps_position"], shot["gps_dop"] = [0.0, 0.0, 0.0], 5.0
    path.write_text(json.dumps(data))
    assert read_reconstruction(path).warnings == []


def test_a_reconstruction_that_is_not_gravity_aligned_is_refused_or_levelled(tmp_path):
    """COLMAP's frame is arbitrary: the same cameras seen in a frame rotated 70 degrees off
    vertical, shifted and scaled. Refused as it is; with --level, the distances between
    cameras, their heights and the turns between their headings come back."""
    tilt = rotation_from_axis_angle(np.array([0.6, -0.9, 0.4]) / np.linalg.norm(
        [0.6, -0.9, 0.4]) * math.radians(70))
    shift, scale = np.array([3.0, -7.0, 2.0]), 0.4
    views = {}
    for name, (rotation, t) in _panorama_views().items():
        centre = -rotation.T @ t
        new_rotation = rotation @ tilt.T  # world' = tilt world: x_cam = R tilt^T world'
        new_centre = scale * (tilt @ centre) + shift
        views[name] = (new_rotation, -new_rotation @ new_centre)
    write_colmap(tmp_path / "m", views, binary=True)
    with pytest.raises(ReconstructionError, match="not gravity-aligned.*--level"):
        read_reconstruction(tmp_path / "m")
    found = read_reconstruction(tmp_path / "m", SfmOptions(level=True, scale=str(1 / scale))).poses
    names = sorted(TRUE)
    for a in names:
        for b in names:
            true = np.subtract(TRUE[a][:3], TRUE[b][:3])
            got = np.subtract([found[a].x, found[a].y, found[a].z],
                              [found[b].x, found[b].y, found[b].z])
            assert abs(np.linalg.norm(got) - np.linalg.norm(true)) < 1e-6
            assert abs(got[2] - true[2]) < 1e-6  # heights: up is up again
            turn = _angle(found[a].yaw_deg - found[b].yaw_deg, TRUE[a][3] - TRUE[b][3])
            assert turn < 1e-6


def test_the_largest_reconstruction_by_default_another_by_index(tmp_path):
    small = dict(list(_panorama_views().items())[:2])
    other = {f"o{i}.png": panorama_camera(i, 0, 1, 0) for i in range(3)}
    path = write_opensfm(tmp_path / "r.json", [small, _panorama_views(), other])
    chosen = read_reconstruction(path)
    assert sorted(chosen.poses) == sorted(TRUE)
    assert chosen.notes and "reconstruction 1 (6 shots) of 3; skipped 2 others (5 shots)" in \
        chosen.notes[0]
    assert sorted(read_reconstruction(path, SfmOptions(reconstruction=2)).poses) == sorted(other)
    with pytest.raises(ReconstructionError, match="holds 3"):
        read_reconstruction(path, SfmOptions(reconstruction=3))
    write_colmap(tmp_path / "sparse" / "0", small)
    write_colmap(tmp_path / "sparse" / "1", _panorama_views(), binary=True)
    chosen = read_reconstruction(tmp_path / "sparse")
    assert sorted(chosen.poses) == sorted(TRUE) and "model 1 (6 images) of 2" in chosen.notes[0]
    assert len(read_reconstruction(tmp_path / "sparse", SfmOptions(reconstruction=0)).poses) == 2


# ----------------------------------------------------------------- map build --poses, the CLI


@pytest.fixture
def photos(tmp_path) -> Path:
    """The six panoramas TRUE names, and no poses.csv."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for i, name in enumerate(TRUE):
        write_rgb(folder / name, photo_panorama(i))
    return folder


def _build(photos: Path, map_path: Path, *args: str):
    return runner.invoke(app, ["map", "build", str(photos), "--map", str(map_path),
                               "--model", "pixels", "--quiet", *map(str, args)])


def _listed(map_path: Path) -> dict:
    done = runner.invoke(app, ["map", "list", "--map", str(map_path), "--json"])
    assert done.exit_code == 0, done.output
    return {row["name"]: row for row in map(json.loads, done.stdout.splitlines())}


def test_map_build_from_a_reconstruction_reports_unmatched_names(tmp_path, photos):
    views = _panorama_views()
    views["not-here.png"] = panorama_camera(0, 0, 1.2, 0)
    write_rgb(photos / "no-camera.png", photo_panorama(9))
    path = write_opensfm(tmp_path / "reconstruction.json", [views])
    done = _build(photos, tmp_path / "map", "--poses", path)
    assert done.exit_code == 3, done.output
    assert f"skipped: {photos / 'no-camera.png'}: no camera for it in reconstruction.json" in \
        done.stderr
    assert "skipped: not-here.png: in reconstruction.json but not an image in" in done.stderr
    assert "warning:" in done.stderr and "scale is not known" in done.stderr
    rows = _listed(tmp_path / "map")
    assert sorted(rows) == sorted(TRUE)
    for name, (x, y, z, yaw) in TRUE.items():
        assert abs(rows[name]["x"] - x) < 1e-6 and abs(rows[name]["y"] - y) < 1e-6
        assert abs(rows[name]["z"] - z) < 1e-6
        assert _angle(rows[name]["yaw_deg"], yaw) < 1e-6


def test_sfm_options_without_a_reconstruction_are_refused(tmp_path, photos):
    done = _build(photos, tmp_path / "map", "--scale", "2")
    assert done.exit_code == 2 and "apply to a reconstruction" in done.stderr
    assert not (tmp_path / "map").exists()


def _shot_edit(edit):
    def write(tmp_path: Path) -> Path:
        path = write_opensfm(tmp_path / "reconstruction.json", [_panorama_views()])
        data = json.loads(path.read_text())
        edit(data)
        path.write_text(json.dumps(data))
        return path
    return write


def _first_shot(data) -> dict:
    return data[0]["shots"]["p0.png"]


def _images_txt_edit(old: str, new: str):
    def write(tmp_path: Path) -> Path:
        images = write_colmap(tmp_path / "m", _panorama_views())
        lines = images.read_text().splitlines()
        data = [i for i, line in enumerate(lines) if line and not line.startswith("#")][0]
        fields = lines[data].split()
        fields[fields.index(old) if old in fields else 1] = new
        lines[data] = " ".join(fields)
        images.write_text("\n".join(lines) + "\n")
        return images
    return write


def _zero_quaternion(tmp_path: Path) -> Path:
    images = write_colmap(tmp_path / "m", _panorama_views())
    lines = images.read_text().splitlines()
    first = [i for i, line in enumerate(lines) if line and not line.startswith("#")][0]
    fields = lines[first].split()
    lines[first] = " ".join([fields[0], "0", "0", "0", "0", *fields[5:]])
    images.write_text("\n".join(lines) + "\n")
    return images


def _truncated_bin(tmp_path: Path) -> Path:
    images = write_colmap(tmp_path / "m", _panorama_views(), binary=True)
    images.write_bytes(images.read_bytes()[:-30])
    return images


def _huge_point_count(tmp_path: Path) -> Path:
    images = write_colmap(tmp_path / "m", _panorama_views(), binary=True)
    data = bytearray(images.read_bytes())
    at = 8 + 4 + 7 * 8 + 4 + len(b"p0.png\x00")  # the first image's number of points
    data[at:at + 8] = struct.pack("<Q", 2 ** 60)
    images.write_bytes(bytes(data))
    return images


def _unknown_camera_model(tmp_path: Path) -> Path:
    images = write_colmap(tmp_path / "m", _panorama_views(), binary=True)
    cameras = images.with_name("cameras.bin")
    data = bytearray(cameras.read_bytes())
    data[12:16] = struct.pack("<i", 99)
    cameras.write_bytes(bytes(data))
    return images


def _no_cameras_file(tmp_path: Path) -> Path:
    images = write_colmap(tmp_path / "m", _panorama_views())
    images.with_name("cameras.txt").unlink()
    return images


MALFORMED = {
    "no rotation": (_shot_edit(lambda d: _first_shot(d).pop("rotation")), "has no 'rotation'"),
    "no translation": (_shot_edit(lambda d: _first_shot(d).pop("translation")),
                       "has no 'translation'"),
    "no camera": (_shot_edit(lambda d: _first_shot(d).pop("camera")), "has no 'camera'"),
    "unknown camera": (_shot_edit(lambda d: _first_shot(d).update(camera="nope")),
                       "camera 'nope' is not in 'cameras'"),
    "perspective": (_shot_edit(lambda d: next(iter(d[0]["cameras"].values())).update(
        projection_type="perspective")), "projection_type 'perspective'"),
    "NaN rotation": (_shot_edit(lambda d: _first_shot(d).update(rotation=[float("nan"), 0, 0])),
                     "rotation .* is not finite"),
    "short translation": (_shot_edit(lambda d: _first_shot(d).update(translation=[1, 2])),
                          "translation must be a list of 3 numbers"),
    "text rotation": (_shot_edit(lambda d: _first_shot(d).update(rotation=["a", 0, 0])),
                      "is not numbers"),
    "no shots": (_shot_edit(lambda d: d[0].pop("shots")), "has no 'shots' object"),
    "not a list": (_shot_edit(lambda d: d.clear()), "not an OpenSfM reconstruction.json"),
    "not JSON": (lambda p: (p / "bad.json").write_text("{") and p / "bad.json", "not a JSON"),
    "COLMAP NaN": (_images_txt_edit("", "nan"), "is not finite"),
    "COLMAP zero quaternion": (_zero_quaternion, "quaternion is zero"),
    "COLMAP truncated binary": (_truncated_bin, "truncated|ends inside"),
    "COLMAP huge point count": (_huge_point_count, "ends inside image 1"),
    "COLMAP unknown camera model": (_unknown_camera_model, "unknown camera model id 99"),
    "COLMAP no cameras file": (_no_cameras_file, "no cameras.txt beside it"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_every_malformed_reconstruction_is_one_line_and_exit_2(tmp_path, photos, case):
    write, message = MALFORMED[case]
    path = write(tmp_path)
    done = _build(photos, tmp_path / "map", "--poses", path)
    assert done.exit_code == 2, done.output
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    assert "Traceback" not in done.output
    assert re.search(message, lines[0]), lines[0]
    assert not (tmp_path / "map").exists()


# ------------------------------------------------- from the world: a scene's mapping path


def test_a_world_mapping_path_as_opensfm_and_colmap_models_maps_like_its_poses_csv(tmp_path):
    """home-11's mapping path rendered with its true poses, written as poses.csv, as an
    OpenSfM reconstruction and as a COLMAP binary model: each imports to the same positions
    (within 1 mm) and yaws (within 0.01 degree), and queries against the three maps get the
    same answers."""
    import csv
    from dataclasses import replace

    from ocnn_cli.models.poses import read_poses

    from ocnn_cli.lab.world.datasets import mapping_samples
    from ocnn_cli.lab.world.render import render_panoramas
    from ocnn_cli.lab.world.scenes import load_scene
    from ocnn_cli.localize import localize_files

    scene = load_scene("home-11")
    # The path's first 16 places, each camera turned by its own heading (the path's own
    # yaws are all 0 in this scene), rendered so.
    samples = [replace(s, yaw_deg=(s.yaw_deg + 37.25 * i) % 360.0)
               for i, s in enumerate(mapping_samples(scene, spacing=0.5)[:16])]
    height = 1.2
    folder = tmp_path / "mapping"
    folder.mkdir()
    images = render_panoramas(scene, np.array([(s.x, s.y, s.yaw_deg) for s in samples]),
                              (64, 128))
    with (folder / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "x", "y", "z", "yaw_deg"])
        for sample, image in zip(samples, images):
            write_rgb(folder / sample.name, image)
            writer.writerow([sample.name, sample.x, sample.y, height, sample.yaw_deg])
    truth = read_poses(folder / "poses.csv")
    views = {s.name: panorama_camera(s.x, s.y, height, s.yaw_deg) for s in samples}
    models = {"opensfm": write_opensfm(tmp_path / "reconstruction.json", [views]),
              "colmap": write_colmap(tmp_path / "sparse" / "0", views, binary=True).parent}
    for path in models.values():
        imported = read_reconstruction(path).poses
        assert sorted(imported) == sorted(truth)
        for name, pose in truth.items():
            got = imported[name]
            assert math.dist((got.x, got.y, got.z), (pose.x, pose.y, pose.z)) < 1e-3, name
            assert _angle(got.yaw_deg, pose.yaw_deg) < 0.01, name

    rng = np.random.default_rng(5)
    points = scene.sample_free(rng, 4)
    query_poses = np.c_[points, rng.uniform(0, 360, 4)]
    queries = tmp_path / "queries"
    queries.mkdir()
    for i, image in enumerate(render_panoramas(scene, query_poses, (64, 128))):
        write_rgb(queries / f"q{i}.png", image)
    answers = {}
    for kind, poses in [("csv", None), *models.items()]:
        map_path = tmp_path / f"map-{kind}"
        args = [] if poses is None else ["--poses", poses]
        done = _build(folder, map_path, *args)
        assert done.exit_code == 0, done.output
        answers[kind] = [a.to_dict() for a in localize_files([queries], map_path, top_k=3)]
    for kind in models:
        for mine, theirs in zip(answers[kind], answers["csv"]):
            assert [m["exemplar"] for m in mine["top"]] == [m["exemplar"] for m in theirs["top"]]
            assert mine["feature_distance"] == theirs["feature_distance"]
            assert mine["rotation_deg"] == theirs["rotation_deg"]
            assert math.dist(mine["position"], theirs["position"]) < 1e-3


def test_a_reconstruction_for_a_video_or_a_missing_model_file_is_one_line_and_exit_2(tmp_path):
    from conftest import write_video

    video = write_video(tmp_path / "walk.mp4", np.stack([photo_panorama(i) for i in range(3)]),
                        fps=2)
    path = write_opensfm(tmp_path / "reconstruction.json", [_panorama_views()])
    for source, poses, message in [
            (video, path, "poses a folder of panoramas"),
            (tmp_path, tmp_path / "sparse" / "images.bin", "images.bin: cannot read")]:
        done = _build(source, tmp_path / "map", "--poses", poses)
        assert done.exit_code == 2, done.output
        assert done.stderr.count("\n") == 1 and message in done.stderr, done.stderr
        assert not (tmp_path / "map").exists()


def test_no_image_with_a_camera_builds_nothing_exit_2(tmp_path, photos):
    others = {f"other-{name}": view for name, view in _panorama_views().items()}
    path = write_opensfm(tmp_path / "reconstruction.json", [others])
    done = _build(photos, tmp_path / "map", "--poses", path)
    assert done.exit_code == 2 and "no image has a camera in" in done.stderr, done.output
    assert done.stderr.count("\n") == 1 and not (tmp_path / "map").exists()
