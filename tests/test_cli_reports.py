"""The CLI says what happened: folders without images, skipped files and their exit status,
answers labelled by the path as given, positions a build could not give, the map's model."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from conftest import photo_panorama, write_rgb, write_video
from ocnn_cli.db.store import MapStore
from typer.testing import CliRunner

from ocnn_cli.cli import app

runner = CliRunner()


def _build(source, map_path, *extra: str):
    return runner.invoke(app, ["map", "build", str(source), "--map", str(map_path), *extra])


@pytest.fixture
def built(tmp_path, pano_dir):
    result = _build(pano_dir, tmp_path / "map", "--model", "pixels", "-q")
    assert result.exit_code == 0, result.output
    return tmp_path / "map"


@pytest.mark.parametrize("content", [[], ["walk.mp4", "notes.txt"]])
def test_query_on_a_folder_without_images_is_an_error_like_map_build(tmp_path, built, content):
    folder = tmp_path / "nothing"
    folder.mkdir()
    for name in content:
        (folder / name).write_bytes(b"x")
    query = runner.invoke(app, ["query", str(folder), "--map", str(built)])
    build = _build(folder, tmp_path / "other", "--model", "pixels")
    for result in (query, build):
        assert result.exit_code == 2, result.output
        assert f"error: {folder}: no JPEG or PNG images" in result.stderr
    if content:
        assert "walk.mp4" in query.stderr  # says why a video there was not read
    assert query.stdout == ""


def test_query_on_a_missing_path_stops_before_any_answer(tmp_path, built, pano_dir):
    result = runner.invoke(app, ["query", str(pano_dir / "p1.png"), str(tmp_path / "gone.png"),
                                 "--map", str(built), "--json"])
    assert result.exit_code == 2 and result.stdout == ""
    assert f"error: {tmp_path / 'gone.png'}: no such file or folder" in result.stderr


def test_query_skips_junk_like_map_build_and_labels_answers_by_their_path(tmp_path, built):
    runs = tmp_path / "runs"
    for sub in ("a", "b"):
        (runs / sub).mkdir(parents=True)
        write_rgb(runs / sub / "now.png", photo_panorama(2 if sub == "a" else 5))
    (runs / "a" / "junk.jpg").write_bytes(b"not an image")
    write_rgb(runs / "a" / "square.png", photo_panorama(1)[:, :64].copy())
    os.symlink(runs / "nowhere.png", runs / "a" / "link.png")
    os.mkfifo(runs / "a" / "pipe.png")
    folder_a, folder_b = str(runs / "a"), str(runs / "b")
    query = runner.invoke(app, ["query", folder_a, folder_b, "--map", str(built), "--json"])
    build = _build(runs / "a", tmp_path / "m2", "--model", "pixels", "-q")
    assert query.exit_code == 3 and build.exit_code == 3, query.output + build.output
    answers = [json.loads(line) for line in query.stdout.splitlines()]
    assert [a["query"] for a in answers] == [f"{folder_a}/now.png", f"{folder_b}/now.png"]
    assert [a["exemplar"] for a in answers] == ["p2.png", "p5.png"]
    lines = query.stderr.splitlines()
    assert all(line.startswith("skipped: ") for line in lines) and len(lines) == 4
    for name, reason in [("junk.jpg", "not a JPEG or PNG image"),
                         ("square.png", "not an equirectangular 2:1"),
                         ("link.png", "broken symbolic link"),
                         ("pipe.png", "not a regular file")]:
        assert any(line.startswith(f"skipped: {folder_a}/{name}: ") and reason in line
                   for line in lines), (name, lines)
        assert any(line.startswith("skipped: ") and name in line and reason in line
                   for line in build.stderr.splitlines()), (name, build.stderr)
    assert "error:" not in query.stderr and "error:" not in build.stderr


def test_build_says_which_positions_it_could_not_give(tmp_path, pano_dir):
    (pano_dir / "poses.csv").write_text(
        "name,x,y\np0.png,0,0\np1.png,1,0\nghost.png,3,3\np2.jpg,2,0\n")
    result = _build(pano_dir, tmp_path / "map", "--model", "pixels", "-q")
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 2, result.stderr
    assert "6 of 8 added exemplar(s) have no position" in warnings[0]
    assert "p2.png, p3.png, p4.png, ... (3 more)" in warnings[0]
    assert "2 row(s) of" in warnings[1] and "ghost.png, p2.jpg" in warnings[1]
    query = runner.invoke(app, ["query", str(pano_dir / "p5.png"), "--map",
                                str(tmp_path / "map"), "--json"])
    assert json.loads(query.stdout)["in_map_null_reason"]  # says why in_map is null


def test_build_without_poses_says_so(tmp_path, pano_dir):
    (pano_dir / "poses.csv").unlink()
    result = _build(pano_dir, tmp_path / "map", "--model", "pixels", "-q")
    assert result.exit_code == 0
    assert "8 of 8 added exemplar(s) have no position (no poses.csv" in result.stderr


def test_video_frames_the_poses_do_not_cover_are_listed(tmp_path):
    video = write_video(tmp_path / "walk.mp4", np.stack([photo_panorama(i) for i in range(8)]),
                        fps=5)
    poses = tmp_path / "walk.csv"  # rows for the first five frames (0 to 0.8 s) only
    poses.write_text("time_s,x,y\n" + "".join(f"{i / 5:.1f},{i},0\n" for i in range(5)))
    result = _build(video, tmp_path / "map", "--every", "0.2", "--poses", str(poses),
                    "--model", "pixels", "-q")
    assert result.exit_code == 0, result.output
    assert f"3 of 8 added exemplar(s) have no position (no row in {poses})" in result.stderr
    assert "walk.mp4@1.00, walk.mp4@1.20, walk.mp4@1.40" in result.stderr


def test_a_rerun_of_map_build_takes_the_maps_model(tmp_path, pano_dir, tiny_checkpoint):
    map_path = tmp_path / "map"
    assert _build(pano_dir, map_path, "--model", str(tiny_checkpoint), "-q").exit_code == 0
    write_rgb(pano_dir / "new.png", photo_panorama(20))
    again = _build(pano_dir, map_path)
    assert again.exit_code == 0, again.output
    assert "added 1, already there 8" in again.stdout
    with MapStore.open(map_path) as store:
        assert store.meta["model_source"] == str(tiny_checkpoint)
    rebuilt = _build(pano_dir, map_path, "--rebuild", "-q")
    assert rebuilt.exit_code == 0, rebuilt.output
    with MapStore.open(map_path) as store:
        assert store.meta["model_source"] == str(tiny_checkpoint) and len(store) == 9


def test_map_info_says_a_writable_map_is_writable(built):
    result = runner.invoke(app, ["map", "info", "--map", str(built), "--json"])
    assert json.loads(result.stdout)["writable"] is True


def _help(*command: str) -> str:
    """A command's help with rich's box and wrapping taken out: its words, one space apart."""
    text = runner.invoke(app, [*command, "--help"]).stdout
    return " ".join(text.replace("│", " ").split())


def test_help_texts():
    verify = _help("map", "verify")
    assert "1 when the map has a problem" in verify and "2 when it cannot be opened" in verify
    assert "No progress bar and no summary" in _help("map", "build")

