"""360 video in: maps from a walk's video, queries from another walk's video, bad videos."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import write_video
from ocnn_cli.db.store import MapStore
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.localize import Localizer
from ocnn_cli.video import TimedPoses, VideoError, read_frames

runner = CliRunner()
FPS = 5.0
SIZE = (48, 96)


@pytest.fixture(scope="module")
def walks(tmp_path_factory):
    """Two walks along a lane of home-11 at 1 m/s, rendered by the world's renderer: the
    mapping walk, and a query walk 0.15 m to the side and 0.1 m ahead."""
    from ocnn_cli.lab.world.render import render_panoramas
    from ocnn_cli.lab.world.scenes import load_scene

    scene = load_scene("home-11")
    folder = tmp_path_factory.mktemp("walks")
    ys = np.arange(0.6, 5.6, 1.0 / FPS)
    along = np.c_[np.full_like(ys, 8.96), ys, np.zeros_like(ys)]
    beside = along + [0.15, 0.1, 0.0]
    mapping = write_video(folder / "walk.mp4", render_panoramas(scene, along, SIZE), FPS)
    query = write_video(folder / "now.mp4", render_panoramas(scene, beside[:-1], SIZE), FPS)
    poses = folder / "walk.csv"
    poses.write_text("time_s,x,y,yaw_deg,room\n" + "".join(
        f"{i / FPS:.3f},{x:.3f},{y:.3f},0,lane\n" for i, (x, y, _) in enumerate(along)))
    return mapping, query, poses, len(ys)


def test_map_from_video_then_query_video_finds_exemplars_in_order(tmp_path, walks):
    mapping, query, poses, n = walks
    map_path = tmp_path / "map"
    built = runner.invoke(app, ["map", "build", str(mapping), "--every", "0.2", "--poses",
                                str(poses), "--map", str(map_path), "--model", "pixels", "-q"])
    assert built.exit_code == 0, built.output
    with MapStore.open(map_path) as store:
        rows = store.list()
    assert [r["name"] for r in rows] == [f"walk.mp4@{i / FPS:.2f}" for i in range(n)]
    assert rows[7]["y"] == pytest.approx(0.6 + 7 / FPS, abs=1e-3) and rows[7]["room"] == "lane"
    again = runner.invoke(app, ["map", "build", str(mapping), "--every", "0.2", "--map",
                                str(map_path), "--model", "pixels", "-q"])
    assert again.exit_code == 0 and len(MapStore.open(map_path)) == n  # frames known by sha256

    result = runner.invoke(app, ["query", str(query), "--every", "0.4", "--map", str(map_path),
                                 "--json", "--top-k", "1"])
    assert result.exit_code == 0, result.output
    answers = [json.loads(line) for line in result.stdout.splitlines()]
    assert [a["time_s"] for a in answers] == pytest.approx([0.4 * k for k in range(len(answers))])
    assert all(a["query"] == f"{query}@{a['time_s']:.2f}" for a in answers)  # the path given
    times = [float(a["exemplar"].split("@")[1]) for a in answers]
    rising = np.mean(np.diff(times) > 0)
    assert len(answers) >= 10 and rising >= 0.9, times


def test_every_samples_the_nearest_frames(walks):
    mapping, _, _, n = walks
    frames = list(read_frames(mapping, every=0.5))
    # frames at 0, 0.2, 0.4, ...: the nearest to 0, 0.5, 1.0, ... are 0, 0.4 (or 0.6), 1.0
    assert [f.time_s for f in frames][:3] == pytest.approx([0.0, 0.4, 1.0])
    assert len(frames) == len(np.arange(0, n / FPS - 1e-9, 0.5))
    assert frames[0].image.shape == (*SIZE, 3) and frames[0].image.dtype == np.uint8


def test_python_api_answers_each_frame_with_its_time(tmp_path, walks):
    mapping, query, _, _ = walks
    runner.invoke(app, ["map", "build", str(mapping), "--map", str(tmp_path / "m"), "--model",
                        "pixels", "-q", "--every", "0.2"])
    with Localizer.open(tmp_path / "m") as localizer:
        answers = list(localizer.query_video(query, every=1.0, top_k=1))
    assert [a.time_s for a in answers] == pytest.approx([0.0, 1.0, 2.0, 3.0, 4.0])


def test_bad_videos_are_clear_errors_and_change_nothing(tmp_path, walks):
    square = write_video(tmp_path / "square.mp4", np.zeros((4, 64, 64, 3), np.uint8), FPS)
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(walks[0].read_bytes()[:300])
    (tmp_path / "text.mp4").write_text("not a video")
    for video, words in ((square, "2:1"), (broken, "cannot be decoded"),
                         (tmp_path / "text.mp4", "cannot be decoded"),
                         (tmp_path / "missing.mp4", "no such video")):
        result = runner.invoke(app, ["map", "build", str(video), "--map", str(tmp_path / "m"),
                                     "--model", "pixels"])
        assert result.exit_code == 2 and words in result.stderr, (video, result.output)
        assert str(video) in result.stderr and "Traceback" not in result.output
        assert not (tmp_path / "m").exists()
    with pytest.raises(VideoError, match="2:1"):
        next(read_frames(square))


def test_timed_poses_match_the_nearest_time_within_half_a_step(tmp_path):
    csv = tmp_path / "p.csv"
    csv.write_text("time_s,x,y\n0.0,0,0\n1.0,1,0\n2.0,2,5\n")
    poses = TimedPoses(csv)
    assert poses.at(1.2, 0.25).x == 1.0 and poses.at(1.8, 0.25).y == 5.0
    assert poses.at(1.5, 0.25) is None and poses.at(9.0, 0.25) is None
    csv.write_text("time_s,x,y\n0.0,0,0\nsoon,1,0\n")
    with pytest.raises(ValueError, match="not a number"):
        TimedPoses(csv)
