"""The Python API (`from ocnn_cli import Localizer`), against the CLI that goes through it."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import photo_panorama, write_rgb
from ocnn_cli.db.errors import MapError, MapLocked, NameTaken, UnknownExemplar
from ocnn_cli.db.store import MapStore
from ocnn_cli.models.images import PanoramaError
from ocnn_cli.models.poses import Pose, PosesError
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.descriptors import load_embedder
from ocnn_cli.exemplars import BuildError, ExemplarNameError

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _cli_json(*args: str) -> list[dict]:
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    return [json.loads(line) for line in result.stdout.splitlines()]


def _build(pano_dir: Path, map_path: Path, model: str) -> Path:
    result = runner.invoke(app, ["map", "build", str(pano_dir), "--map", str(map_path),
                                 "--model", model, "-q"])
    assert result.exit_code == 0, result.output
    return map_path


@pytest.fixture
def built(tmp_path, pano_dir, tiny_checkpoint):
    """A map made by the tiny (untrained) O-CNN: the network's path."""
    return _build(pano_dir, tmp_path / "map", str(tiny_checkpoint))


@pytest.fixture
def built_pixels(tmp_path, pano_dir):
    """A map made by `pixels`, whose nearest neighbours are predictable."""
    return _build(pano_dir, tmp_path / "map", "pixels")


def test_importing_the_api_loads_no_torch():
    code = ("import sys; from ocnn_cli import Localizer; import ocnn_cli.commands.query, "
            "ocnn_cli.commands.map, ocnn_cli.commands.serve; "
            "print(sorted(m for m in ('torch', 'matplotlib', 'fastapi') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT)}, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_query_and_query_many_equal_the_cli(built, pano_dir):
    from ocnn_cli import Localizer

    cli = _cli_json("query", str(pano_dir / "p2.png"), str(pano_dir / "p6.png"), "--map",
                    str(built), "--top-k", "3")
    with Localizer.open(built) as localizer:
        one = localizer.query(pano_dir / "p2.png", top_k=3)
        data = (pano_dir / "p6.png").read_bytes()
        pixels = cv2.imread(str(pano_dir / "p6.png"))[..., ::-1].copy()
        many = localizer.query_many([data, pixels], top_k=3, names=[str(pano_dir / "p6.png")] * 2)
        info = localizer.info()
    assert one.to_dict() == cli[0]
    assert many[0].to_dict() == cli[1]
    assert many[1].to_dict() == many[0].to_dict()  # decoded pixels answer as their bytes do
    assert info["exemplars"] == 8 and info == json.loads(runner.invoke(
        app, ["map", "info", "--map", str(built), "--json"]).stdout)


def test_query_each_answers_beside_a_bad_image_and_times_every_stage(built, pano_dir):
    from ocnn_cli import Localizer, PanoramaError
    from ocnn_cli.timing import STAGES

    images = [pano_dir / "p2.png", b"not an image", pano_dir / "p6.png"]
    with Localizer.open(built) as localizer:
        timings: dict[str, float] = {}
        good, bad, other = localizer.query_each(images, top_k=2, timings=timings)
        assert isinstance(bad, PanoramaError) and "image-1: not a JPEG or PNG" in str(bad)
        assert good.to_dict() == localizer.query(images[0], top_k=2).to_dict()
        assert other.to_dict() == localizer.query(images[2], top_k=2).to_dict()
        assert set(timings) == set(STAGES) and min(timings.values()) > 0
        with pytest.raises(PanoramaError, match="image-1"):
            localizer.query_many(images)


def test_add_remove_and_their_errors(built_pixels, pano_dir):
    built = built_pixels
    from ocnn_cli import Localizer

    new = photo_panorama(21)[::-1].copy()
    with Localizer.open(built) as localizer:
        assert localizer.add(new, "hall", Pose(name="hall", x=3.0, y=4.0, room="hall"))
        assert not localizer.add(new, "hall again")  # the same pixels: already held
        answer = localizer.query(new, top_k=1)
        assert answer.best.name == "hall" and (answer.best.x, answer.best.room) == (3.0, "hall")
        with pytest.raises(NameTaken):
            localizer.add(photo_panorama(22), "hall")
        for bad in ("", "a/b", "..", "tab\there", "x" * 300):
            with pytest.raises(ExemplarNameError):
                localizer.add(photo_panorama(23), bad)
        with pytest.raises(PanoramaError, match="2:1"):
            localizer.add(np.zeros((64, 64, 3), np.uint8), "square")
        with pytest.raises(PanoramaError, match="not a JPEG or PNG"):
            localizer.query(b"GIF89a....")
        with MapStore.open(built, writable=True), pytest.raises(MapLocked):
            localizer.add(photo_panorama(24), "while locked")
        kept = list((built / "images").iterdir())
        assert len(kept) == 1 and kept[0].suffix == ".png"  # the refused adds kept nothing
        assert localizer.remove("hall") == 1
        assert not kept[0].exists()  # a removal removes what the add kept
        with pytest.raises(UnknownExemplar):
            localizer.remove(["p1.png", "nope"])
        assert localizer.info()["exemplars"] == 8  # nothing removed by the refused call


def test_sees_another_process_changes_without_reopening(built_pixels, pano_dir, tmp_path):
    built = built_pixels
    from ocnn_cli import Localizer

    more = tmp_path / "more"
    more.mkdir()
    write_rgb(more / "late.png", photo_panorama(30)[::-1].copy())
    with Localizer.open(built) as localizer:
        assert localizer.query(more / "late.png", top_k=1).best.name != "late.png"
        assert runner.invoke(app, ["map", "build", str(more), "--map", str(built),
                                   "-q"]).exit_code == 0  # the rerun takes the map's model
        model = MapStore.open(built).meta["model_source"]
        assert model == "pixels"
        assert localizer.query(more / "late.png", top_k=1).best.name == "late.png"
        assert runner.invoke(app, ["map", "remove", "late.png", "--map",
                                   str(built)]).exit_code == 0
        assert localizer.query(more / "late.png", top_k=1).best.name != "late.png"
        rebuilt = runner.invoke(app, ["map", "build", str(more), "--map", str(built), "--model",
                                      model, "--rebuild", "-q"])
        assert rebuilt.exit_code == 0  # the map's files are swapped for new ones
        assert localizer.info()["exemplars"] == 1
        assert localizer.query(pano_dir / "p3.png", top_k=1).best.name == "late.png"


def test_a_held_localizer_searches_a_map_rebuilt_with_another_model_with_that_model(
        tmp_path, pano_dir, tiny_checkpoint, other_tiny_checkpoint):
    from ocnn_cli import Localizer
    from ocnn_cli.mapping import build_map

    built = _build(pano_dir, tmp_path / "map", str(tiny_checkpoint))
    query = photo_panorama(21)[::-1].copy()  # in no map
    other = load_embedder(str(other_tiny_checkpoint))
    assert other.dim == load_embedder(str(tiny_checkpoint)).dim  # same shape: no error to see
    with Localizer.open(built) as held, Localizer.open(built, str(tiny_checkpoint)) as pinned:
        before = held.query(query, top_k=3).to_dict()
        pinned.query(query)
        build_map(pano_dir, built, other, rebuild=True)
        after = held.query(query, top_k=3).to_dict()
        with Localizer.open(built) as fresh:
            expected = fresh.query(query, top_k=3).to_dict()
        assert after == expected and after["feature_distance"] != before["feature_distance"]
        assert held.embedder.sha256 == other.sha256
        with pytest.raises(BuildError, match="built with model"):  # its model is not the map's
            pinned.query(query)


def test_a_failed_add_leaves_no_file(built_pixels, monkeypatch):
    import ocnn_cli.db.store as store_module

    from ocnn_cli import Localizer

    def disk_full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(store_module, "write_index", disk_full)
    with Localizer.open(built_pixels) as localizer:
        with pytest.raises(MapError, match="No space left"):
            localizer.add(photo_panorama(21)[::-1].copy(), "door")
        assert localizer.info()["exemplars"] == 8
    assert not (built_pixels / "images").exists()


def test_pose_must_be_finite():
    for bad in ({"x": float("nan"), "y": 1.0}, {"x": 1.0, "y": float("inf")},
                {"x": 1.0, "y": 1.0, "yaw_deg": float("-inf")}, {"x": "1", "y": 1.0}):
        with pytest.raises(PosesError, match="not a finite number"):
            Pose(name="door", **bad)
    assert Pose(name="door", x=np.float32(1.0), y=2).y == 2


def test_index_option_is_a_choice(tmp_path, pano_dir):
    result = runner.invoke(app, ["map", "build", str(pano_dir), "--map", str(tmp_path / "m"),
                                 "--index", "hnsw", "--model", "pixels"])
    assert result.exit_code == 2 and "flat" in result.output and "ivf" in result.output


def test_help_lists_every_command_without_importing_any():
    code = ("import sys; from ocnn_cli.cli import app\n"
            "try:\n    app(['--help'], prog_name='ocnn')\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in sys.modules if m.startswith(('torch', 'numpy', 'cv2', "
            "'faiss', 'matplotlib', 'ocnn_cli.commands.'))))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT), "COLUMNS": "200"}, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    *help_lines, imported = done.stdout.strip().splitlines()
    assert imported == "[]"
    from ocnn_cli.cli import COMMANDS, load_command

    for name, (_, _, short) in COMMANDS.items():
        assert any(line.split()[1:2] == [name] and short in line for line in help_lines)
        command = load_command(name)  # the listed help is the command's own first paragraph
        assert " ".join(command.help.split("\n\n")[0].split()) == short, name


def test_rotation_deg_rounds_within_0_to_360():
    from ocnn_cli.localize import Answer, Match

    best = Match(name="e", feature_distance=0.1, rotation_deg=359.996)
    assert Answer(query="q", best=best, metres=None, top=[best]).to_dict()["rotation_deg"] == 0.0


def test_api_errors_name_api_parameters_and_an_empty_batch_is_no_answers(built, pano_dir):
    from ocnn_cli import Localizer

    wide = np.zeros((64, 200, 3), np.uint8)
    with Localizer.open(built) as localizer:
        for bad in (0, -1, 2.5, True):
            with pytest.raises(ValueError, match=rf"^top_k must be a whole number .* {bad!r}$"):
                localizer.query(pano_dir / "p1.png", top_k=bad)
        assert localizer.query_many([]) == []
        with pytest.raises(ValueError, match="^max_metres 9: outside the calibration"):
            localizer.query(pano_dir / "p1.png", max_metres=9)
        with pytest.raises(PanoramaError, match="pass force=True to resize"):
            localizer.query(wide)
        with pytest.raises(PanoramaError, match="pass force=True to resize"):
            localizer.add(wide, "wide")
    cli = runner.invoke(app, ["query", str(pano_dir / "p1.png"), "--map", str(built),
                              "--max-metres", "9"])
    assert cli.exit_code == 2 and "error: --max-metres 9: outside" in cli.stderr
