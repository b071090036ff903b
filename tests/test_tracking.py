"""Streams of frames through the product: `Localizer.track()`, `ocnn query --sequence`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import write_rgb, write_video
from ocnn_cli.models.tracking import Odometry, TrackError
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.descriptors import load_embedder
from ocnn_cli.localize import Localizer
from ocnn_cli.mapping import build_map
from ocnn_cli.odometry import OdometryLog
from ocnn_cli.tracking import NO_POSITIONS, NO_RULE

runner = CliRunner()
FPS = 5.0
SIZE = (48, 96)


@pytest.fixture(scope="module")
def walk(tmp_path_factory, ruled_checkpoint):
    """A lane of home-11 mapped every 0.2 m (a folder with poses), and a walk beside it."""
    from ocnn_cli.lab.world.render import render_panoramas
    from ocnn_cli.lab.world.scenes import load_scene

    scene = load_scene("home-11")
    folder = tmp_path_factory.mktemp("lane")
    ys = np.arange(0.6, 4.6, 1.0 / FPS)
    along = np.c_[np.full_like(ys, 8.96), ys, np.zeros_like(ys)]
    panos = folder / "panos"
    panos.mkdir()
    rows = ["name,scene,room,x,y,yaw_deg"]
    for i, image in enumerate(render_panoramas(scene, along, SIZE)):
        write_rgb(panos / f"m{i:02d}.png", image)
        rows.append(f"m{i:02d}.png,home-11,lane,{along[i, 0]:.3f},{along[i, 1]:.3f},0")
    (panos / "poses.csv").write_text("\n".join(rows) + "\n")
    map_path = folder / "map"
    build_map(panos, map_path, load_embedder(str(ruled_checkpoint)))
    frames = render_panoramas(scene, along[:-1] + [0.1, 0.1, 0.0], SIZE)
    return map_path, frames, panos


def test_a_tracker_adds_the_filtered_answer_to_each_frame(walk):
    map_path, frames, _ = walk
    with Localizer.open(map_path) as loc:
        tracker = loc.track(top_k=3)
        assert tracker.note is None
        answers = [tracker.update(frame, 0.2 * i, Odometry(0.2, 0.0, 0.0) if i else None)
                   for i, frame in enumerate(frames[:6])]
        alone = loc.query(frames[5], top_k=3, name=answers[5].query).to_dict()
    last = answers[-1].to_dict()
    assert {k: v for k, v in last.items() if k != "filtered"} == {**alone, "time_s": 1.0}
    filtered = last["filtered"]
    assert set(filtered) == {"exemplar", "scene", "room", "position", "rotation_deg", "in_map",
                             "confidence", "p_off", "reset", "note", "smoothed"}
    assert filtered["exemplar"].startswith("m") and filtered["room"] == "lane"
    assert 0.0 <= filtered["confidence"] <= 1.0 and filtered["note"] is None
    assert answers[2].filtered["smoothed"] is None  # the lag (3 frames) is not full yet
    assert filtered["smoothed"]["time_s"] == pytest.approx(0.4)  # three frames back
    assert "filtered" not in alone  # a plain query's answer has no such field


def test_bad_streams_are_refused_with_one_line_and_a_gap_restarts(walk):
    map_path, frames, _ = walk
    with Localizer.open(map_path) as loc:
        tracker = loc.track()
        tracker.update(frames[0], 1.0)
        with pytest.raises(TrackError, match="not after the track's last frame"):
            tracker.update(frames[1], 0.8)
        with pytest.raises(TrackError, match="192x96 but this track's frames are 96x48"):
            tracker.update(np.zeros((96, 192, 3), np.uint8), 1.2)
        with pytest.raises(TrackError, match="finite number"):
            tracker.update(frames[1], float("nan"))
        with pytest.raises(TrackError, match="odometry dx"):
            tracker.update(frames[1], 1.2, Odometry(float("nan"), 0.0, 0.0))
        assert tracker.state.frames == 1  # none of those counted
        assert tracker.update(frames[1], 1.2).filtered["reset"] is None
        assert tracker.update(frames[2], 60.0).filtered["reset"] == "gap"


def test_maps_the_filter_cannot_use_answer_per_frame_with_a_note(tmp_path, walk,
                                                                 ruled_checkpoint):
    _, frames, panos = walk
    pixels = tmp_path / "pixels"
    build_map(panos, pixels, load_embedder("pixels"))
    bare = tmp_path / "bare"  # positions dropped
    (tmp_path / "none.csv").write_text("name,x,y\n")
    build_map(panos, bare, load_embedder(str(ruled_checkpoint)), tmp_path / "none.csv")
    for path, note in ((pixels, NO_RULE), (bare, NO_POSITIONS)):
        with Localizer.open(path) as loc:
            tracker = loc.track()
            answer = tracker.update(frames[0], 0.0)
            assert tracker.note == note
            assert answer.filtered["note"] == note
            assert answer.filtered["exemplar"] == answer.best.name
            with pytest.raises(TrackError, match="not after"):
                tracker.update(frames[1], 0.0)


def test_odometry_log_composes_the_rows_between_two_frames(tmp_path):
    log = tmp_path / "odo.csv"
    log.write_text("time_s,dx,dy,dyaw_deg\n0.0,0,0,0\n0.1,0.5,0,90\n0.2,0.5,0,0\n0.3,0,0,0\n")
    odometry = OdometryLog(log)
    moved = odometry.between(0.0, 0.2)
    assert (moved.dx, moved.dy, moved.dyaw_deg) == pytest.approx((0.5, 0.5, 90.0))
    assert odometry.between(0.2, 0.3).metres == 0.0
    assert odometry.between(0.2, 0.5) is None  # past the log's end: unknown, not "still"


def test_query_sequence_on_a_video(tmp_path, walk):
    map_path, frames, _ = walk
    video = write_video(tmp_path / "now.mp4", frames, FPS)
    result = runner.invoke(app, ["query", str(video), "--sequence", "--every", "0.2",
                                 "--map", str(map_path), "--json", "--top-k", "2"])
    assert result.exit_code == 0, result.output
    answers = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(answers) == len(frames)
    assert all(a["filtered"]["note"] is None and len(a["top"]) == 2 for a in answers)
    odometry = tmp_path / "odo.csv"
    odometry.write_text("time_s,dx,dy,dyaw_deg\n" + "".join(
        f"{0.1 * i:.1f},0.1,0,0\n" for i in range(2 * len(frames))))
    moved = runner.invoke(app, ["query", str(video), "--sequence", "--odometry",
                                str(odometry), "--every", "0.2", "--map", str(map_path)])
    assert moved.exit_code == 0, moved.output
    assert "filtered: m" in moved.stdout


@pytest.mark.parametrize("args, message", [
    (["--odometry", "{odo}"], "--odometry needs --sequence"),
    (["--sequence", "--max-metres", "1"], "--max-metres cannot be used with --sequence"),
    (["--sequence", "--odometry", "{bad}"], "bad.csv:3: dx='nan' is not finite"),
    (["--sequence", "--odometry", "{back}"], "back.csv:3: time_s must increase"),
])
def test_query_sequence_errors_are_one_line(tmp_path, walk, args, message):
    map_path, frames, _ = walk
    video = write_video(tmp_path / "now.mp4", frames[:3], FPS)
    (tmp_path / "odo.csv").write_text("time_s,dx,dy,dyaw_deg\n0,0,0,0\n")
    (tmp_path / "bad.csv").write_text("time_s,dx,dy,dyaw_deg\n0,0,0,0\n0.1,nan,0,0\n")
    (tmp_path / "back.csv").write_text("time_s,dx,dy,dyaw_deg\n0.5,0,0,0\n0.1,0,0,0\n")
    args = [a.format(odo=tmp_path / "odo.csv", bad=tmp_path / "bad.csv",
                     back=tmp_path / "back.csv") for a in args]
    result = runner.invoke(app, ["query", str(video), "--map", str(map_path), *args])
    assert result.exit_code == 2
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_query_sequence_refuses_still_images(walk):
    map_path, _, panos = walk
    result = runner.invoke(app, ["query", str(panos / "m00.png"), "--sequence", "--map",
                                 str(map_path)])
    assert result.exit_code == 2 and "--sequence takes videos" in result.output
