"""`map build` and `query`: the product path, through the API and the CLI, with bad input."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import photo_panorama, write_rgb
from ocnn_cli.db.store import MapStore
from ocnn_cli.models.poses import PosesError, read_poses
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.descriptors import load_embedder
from ocnn_cli.localize import localize_files
from ocnn_cli.mapping import BuildError, build_map
from ocnn_cli.panorama import roll_yaw

runner = CliRunner()


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _answers(paths, map_path):
    return list(localize_files(list(paths), map_path, top_k=3))


@pytest.mark.parametrize("source", ["pano_dir", "rendered_dir"])
@pytest.mark.parametrize("model", ["pixels", "tiny"])
def test_own_image_and_rolled_image_come_back(tmp_path, request, tiny_checkpoint, model, source):
    pano_dir = request.getfixturevalue(source)
    embedder = load_embedder(str(tiny_checkpoint) if model == "tiny" else "pixels")
    map_path = tmp_path / "map"
    report = build_map(pano_dir, map_path, embedder)
    assert len(report.added) == 8 and not report.skipped
    bin_deg = 360.0 / embedder.w
    queries = tmp_path / "q"
    queries.mkdir()
    image = cv2.imread(str(pano_dir / "p3.png"))[..., ::-1]
    write_rgb(queries / "same.png", image)
    turn = 4 * bin_deg  # the query camera turned right by four bins
    write_rgb(queries / "turned.png", roll_yaw(image, turn))
    same, turned = _answers([queries / "same.png", queries / "turned.png"], map_path)
    assert same.best.name == "p3.png" and same.best.feature_distance < 1e-3
    # the second stage refines the rotation from the fine rolls: hundredths of a degree
    assert min(same.best.rotation_deg, 360 - same.best.rotation_deg) < 0.01
    assert turned.best.name == "p3.png" and turned.best.feature_distance < 0.05
    expected = (-turn) % 360  # yaw_e - yaw_q: turn back left
    error = abs((turned.best.rotation_deg - expected + 180) % 360 - 180)
    assert error <= bin_deg / 2
    assert same.best.x == pytest.approx(float(read_poses(pano_dir / "poses.csv")["p3.png"].x))


def test_second_build_adds_only_new_images(tmp_path, pano_dir):
    embedder = load_embedder("pixels")
    map_path = tmp_path / "map"
    (pano_dir / "p7.png").rename(tmp_path / "p7.png")
    assert len(build_map(pano_dir, map_path, embedder).added) == 7
    (tmp_path / "p7.png").rename(pano_dir / "p7.png")
    report = build_map(pano_dir, map_path, embedder)
    assert report.added == ["p7.png"] and len(report.already) == 7
    with MapStore.open(map_path) as store:
        assert len(store) == 8 and store.verify() == []


def test_rebuild_starts_over(tmp_path, pano_dir):
    embedder = load_embedder("pixels")
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, embedder)
    report = build_map(pano_dir, map_path, embedder, rebuild=True)
    assert len(report.added) == 8
    with MapStore.open(map_path) as store:
        assert len(store) == 8


def test_bad_files_are_skipped_with_reasons_and_good_ones_added(tmp_path, pano_dir):
    (pano_dir / "corrupt.png").write_bytes((pano_dir / "p0.png").read_bytes()[:500])
    (pano_dir / "notes.jpg").write_text("not an image")
    write_rgb(pano_dir / "camera.png", np.zeros((768, 1280, 3), np.uint8))
    write_rgb(pano_dir / "dot.png", np.zeros((1, 1, 3), np.uint8))
    assert cv2.imwrite(str(pano_dir / "deep.png"), np.zeros((32, 64), np.uint16))
    map_path = tmp_path / "map"
    result = runner.invoke(app, ["map", "build", str(pano_dir), "--map", str(map_path),
                                 "--model", "pixels", "--quiet"])
    assert result.exit_code == 3
    reasons = {Path(line.split(": ")[1]).name: line for line in result.stderr.splitlines()}
    assert set(reasons) == {"corrupt.png", "notes.jpg", "camera.png", "dot.png", "deep.png"}
    assert "truncated" in reasons["corrupt.png"] and "not a JPEG or PNG" in reasons["notes.jpg"]
    assert "2:1" in reasons["camera.png"] and "too small" in reasons["dot.png"]
    assert "8-bit" in reasons["deep.png"]
    with MapStore.open(map_path) as store:
        assert len(store) == 8


def test_huge_image_is_refused_by_its_header(tmp_path, pano_dir):
    data = bytearray((pano_dir / "p0.png").read_bytes())
    data[16:24] = (200_000).to_bytes(4, "big") + (100_000).to_bytes(4, "big")  # IHDR size
    data[29:33] = zlib.crc32(bytes(data[12:29])).to_bytes(4, "big")  # keep the chunk valid
    (pano_dir / "huge.png").write_bytes(bytes(data))
    report = build_map(pano_dir, tmp_path / "map", load_embedder("pixels"))
    assert [Path(p).name for p, _ in report.skipped] == ["huge.png"]
    assert "too large" in report.skipped[0][1]


def test_grayscale_panorama_is_accepted(tmp_path, pano_dir):
    grey = cv2.cvtColor(photo_panorama(2), cv2.COLOR_RGB2GRAY)
    assert cv2.imwrite(str(pano_dir / "grey.png"), grey)
    report = build_map(pano_dir, tmp_path / "map", load_embedder("pixels"))
    assert "grey.png" in report.added


def test_same_name_other_content_is_skipped(tmp_path, pano_dir):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    other = tmp_path / "other"
    other.mkdir()
    write_rgb(other / "p1.png", photo_panorama(5)[::-1].copy())
    report = build_map(other, map_path, load_embedder("pixels"))
    assert report.skipped and "already in the map" in report.skipped[0][1]


def test_empty_directory_is_an_error(tmp_path):
    (tmp_path / "empty").mkdir()
    result = runner.invoke(app, ["map", "build", str(tmp_path / "empty"), "--map",
                                 str(tmp_path / "map"), "--model", "pixels"])
    assert result.exit_code == 2
    assert "no JPEG or PNG images" in result.stderr and "Traceback" not in result.output
    assert not (tmp_path / "map").exists()


@pytest.mark.parametrize(
    "rows, message",
    [
        ("name,x\np0.png,1\n", "missing column"),
        ("name,x,y\np0.png,1,\n", "missing y"),
        ("name,x,y\np0.png,one,2\n", "not a number"),
        ("name,x,y\np0.png,1,2\np0.png,3,4\n", "duplicate name"),
    ],
)
def test_bad_poses_are_refused_and_map_unchanged(tmp_path, pano_dir, rows, message):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    before = _snapshot(map_path)
    write_rgb(pano_dir / "new.png", photo_panorama(11))
    (pano_dir / "poses.csv").write_text(rows)
    with pytest.raises(PosesError, match=message):
        build_map(pano_dir, map_path, load_embedder("pixels"))
    assert _snapshot(map_path) == before


def test_query_against_missing_or_empty_map(tmp_path, pano_dir):
    result = runner.invoke(app, ["query", str(pano_dir / "p0.png"), "--map",
                                 str(tmp_path / "nowhere")])
    assert result.exit_code == 2 and "nowhere" in result.stderr
    MapStore.create(tmp_path / "empty", {"model": "pixels", "w": 32, "model_sha256": "x",
                                         "model_source": "pixels"}, dim=512).close()
    result = runner.invoke(app, ["query", str(pano_dir / "p0.png"), "--map",
                                 str(tmp_path / "empty")])
    assert result.exit_code == 2 and "error:" in result.stderr
    assert "Traceback" not in result.output


def test_map_built_with_another_model_is_refused(tmp_path, pano_dir, tiny_checkpoint):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    before = _snapshot(map_path)
    with pytest.raises(BuildError, match="built with model 'pixels'"):
        build_map(pano_dir, map_path, load_embedder(str(tiny_checkpoint)))
    assert _snapshot(map_path) == before


def _without_root_override(command: list[str]) -> list[str]:
    """Root ignores permissions, so as root (as in CI) run the command without the capabilities
    that override them. It stays uid 0, so it can still read a checkout only root can read
    (a clone in a `mktemp -d` folder), which a switch to `nobody` could not."""
    if os.geteuid() != 0:
        return command
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: cannot make a directory read-only")
    dropped = ["setpriv", "--bounding-set=-dac_override,-dac_read_search", "--"]
    probe = subprocess.run([*dropped, sys.executable, "-c", "import ocnn_cli.cli"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        reason = (probe.stderr.strip().splitlines() or ["no message"])[-1]
        pytest.skip(f"root without permission overrides cannot run the package here: {reason}")
    return [*dropped, *command]


def test_read_only_map_directory(pano_dir):
    work = Path(tempfile.mkdtemp(prefix="ocnn-ro-"))
    panos, map_path = work / "panos", work / "map"
    try:
        shutil.copytree(pano_dir, panos)
        build_map(panos, map_path, load_embedder("pixels"))
        write_rgb(panos / "new.png", photo_panorama(12))
        before = _snapshot(map_path)
        map_path.chmod(0o555)
        env = {**os.environ, "HOME": str(work), "MPLCONFIGDIR": str(work)}
        ocnn = [sys.executable, "-m", "ocnn_cli", "map", "build", str(panos), "--map",
                str(map_path), "--model", "pixels"]
        done = subprocess.run(_without_root_override(ocnn), capture_output=True, text=True,
                              env=env)
        assert done.returncode == 2, done.stderr
        assert "read-only" in done.stderr and "Traceback" not in done.stderr
        query = [sys.executable, "-m", "ocnn_cli", "query", str(panos / "p1.png"), "--map",
                 str(map_path), "--json"]
        done = subprocess.run(_without_root_override(query), capture_output=True, text=True,
                              env=env)
        assert done.returncode == 0 and '"exemplar": "p1.png"' in done.stdout, done.stderr
        assert _snapshot(map_path) == before
    finally:
        if map_path.exists():
            map_path.chmod(0o755)
        shutil.rmtree(work, ignore_errors=True)


def test_cli_query_prints_json_per_query(tmp_path, pano_dir):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    result = runner.invoke(app, ["query", str(pano_dir / "p2.png"), str(pano_dir / "p5.png"),
                                 "--map", str(map_path), "--json", "--top-k", "2"])
    assert result.exit_code == 0, result.output
    import json

    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert [a["exemplar"] for a in lines] == ["p2.png", "p5.png"]
    assert len(lines[0]["top"]) == 2 and lines[0]["position"] == [2.0, 0.0]


def test_default_map_location_from_environment(tmp_path, pano_dir, monkeypatch):
    monkeypatch.setenv("OCNN_MAP", str(tmp_path / "envmap"))
    assert runner.invoke(app, ["map", "build", str(pano_dir), "--model", "pixels",
                               "-q"]).exit_code == 0
    result = runner.invoke(app, ["query", str(pano_dir / "p4.png"), "--json"])
    assert result.exit_code == 0 and '"exemplar": "p4.png"' in result.stdout


def test_concurrent_build_gets_a_clear_message(tmp_path, pano_dir):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    with MapStore.open(map_path, writable=True):
        result = runner.invoke(app, ["map", "build", str(pano_dir), "--map", str(map_path),
                                     "--model", "pixels"])
    assert result.exit_code == 2 and "being written by another process" in result.stderr


def test_build_killed_halfway_then_verify_and_rerun(tmp_path, pano_dir):
    for i in range(8, 140):  # enough images for several batches
        write_rgb(pano_dir / f"p{i}.png", photo_panorama(i))
    map_path = tmp_path / "map"
    script = textwrap.dedent(
        f"""
        import ocnn_cli.exemplars as m
        from ocnn_cli.descriptors import load_embedder
        real = m.add_batch
        calls = []
        def slow(*a):
            real(*a)
            calls.append(1)
            if len(calls) == 2:
                print("two batches", flush=True)
                import time; time.sleep(60)
        m.add_batch = slow
        from ocnn_cli.mapping import build_map
        build_map({str(pano_dir)!r}, {str(map_path)!r}, load_embedder("pixels"))
        """
    )
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "two batches"
    time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    result = runner.invoke(app, ["map", "verify", "--map", str(map_path)])
    assert result.exit_code == 0, result.output
    with MapStore.open(map_path) as store:
        assert len(store) == 64
    report = build_map(pano_dir, map_path, load_embedder("pixels"))
    assert len(report.added) == 140 - 64 and len(report.already) == 64
    shutil.rmtree(map_path)


# --------------------------------------------------------------- rebuilds: in place, losing nothing


def _rebuild(pano_dir: Path, map_path: Path, *extra: str):
    return runner.invoke(app, ["map", "build", str(pano_dir), "--map", str(map_path),
                               "--model", "pixels", "--rebuild", *extra])


def _debris(map_path: Path) -> list[str]:
    """What a rebuild may leave beside or inside the map: staging folders, temp files."""
    return sorted(p.name for p in [*map_path.parent.iterdir(), *map_path.iterdir()]
                  if "rebuild" in p.name or p.name.endswith((".tmp", ".old")))


def _map_files(map_path: Path) -> dict[str, bytes]:
    return {k: v for k, v in _snapshot(map_path).items() if k != "map.lock"}


def _add_door(map_path: Path) -> np.ndarray:
    from ocnn_cli import Localizer, Pose

    door = photo_panorama(21)[::-1].copy()  # upside down: unlike every folder image
    with Localizer.open(map_path) as localizer:
        assert localizer.add(door, "door", Pose(name="door", x=1.5, y=2.5, room="hall"))
    return door


@pytest.mark.parametrize("refusal", ["map is a mount point", "parent is read-only"])
def test_rebuild_works_where_the_map_directory_cannot_be_renamed(tmp_path, pano_dir,
                                                                 monkeypatch, refusal):
    """A Docker volume: renaming the mount point fails with EBUSY; writing its parent, EROFS
    (simulated: the tests run as root, to whom nothing is read-only)."""
    import errno

    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    (pano_dir / "p7.png").unlink()
    real_rename, real_replace, real_mkdtemp = os.rename, os.replace, tempfile.mkdtemp

    def refused(src, dst) -> bool:
        if refusal == "map is a mount point":
            return map_path in (Path(src), Path(dst))
        return map_path.parent in (Path(src).parent, Path(dst).parent)

    def rename(src, dst, **kwargs):
        if refused(src, dst):
            raise OSError(errno.EBUSY if "mount" in refusal else errno.EROFS, refusal, str(src))
        return real_rename(src, dst, **kwargs)

    def replace(src, dst, **kwargs):
        if refused(src, dst):
            raise OSError(errno.EBUSY if "mount" in refusal else errno.EROFS, refusal, str(src))
        return real_replace(src, dst, **kwargs)

    def mkdtemp(suffix=None, prefix=None, dir=None):
        if refusal == "parent is read-only" and dir is not None and Path(dir) == tmp_path:
            raise OSError(errno.EROFS, "Read-only file system", str(dir))
        return real_mkdtemp(suffix, prefix, dir)

    monkeypatch.setattr(os, "rename", rename)
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(tempfile, "mkdtemp", mkdtemp)
    result = _rebuild(pano_dir, map_path, "-q")
    assert result.exit_code == 0, result.output
    with MapStore.open(map_path) as store:
        assert len(store) == 7 and store.verify() == []
    assert _debris(map_path) == []


@pytest.mark.parametrize("step", ["staging folder", "swap"])
def test_rebuild_that_truly_cannot_write_says_so_and_changes_nothing(tmp_path, pano_dir,
                                                                     monkeypatch, step):
    import errno

    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    (pano_dir / "p7.png").unlink()
    before = _map_files(map_path)
    real_replace = os.replace

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    def replace(src, dst, **kwargs):
        if Path(dst) == map_path / "map.db":
            read_only()
        return real_replace(src, dst, **kwargs)

    if step == "swap":
        monkeypatch.setattr(os, "replace", replace)
    else:
        monkeypatch.setattr(tempfile, "mkdtemp", read_only)
    result = _rebuild(pano_dir, map_path)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Read-only" in lines[0]
    assert _map_files(map_path) == before and _debris(map_path) == []


def test_sigterm_during_a_rebuild_leaves_the_old_map_and_no_folder(tmp_path, pano_dir):
    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    for i in range(8, 80):  # several batches
        write_rgb(pano_dir / f"p{i}.png", photo_panorama(i))
    before = _map_files(map_path)
    script = textwrap.dedent(
        f"""
        import time
        import ocnn_cli.exemplars as m
        from ocnn_cli.descriptors import load_embedder
        real = m.add_batch
        def slow(*a):
            real(*a)
            print("one batch", flush=True)
            time.sleep(60)
        m.add_batch = slow
        from ocnn_cli.mapping import build_map
        build_map({str(pano_dir)!r}, {str(map_path)!r}, load_embedder("pixels"), rebuild=True)
        """
    )
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "one batch", child.stderr.read()
    child.send_signal(signal.SIGTERM)
    assert child.wait(60) == 128 + signal.SIGTERM, child.stderr.read()
    assert "Traceback" not in child.stderr.read()
    assert _debris(map_path) == [] and _map_files(map_path) == before


def test_rebuild_keeps_the_exemplars_added_through_the_api(tmp_path, pano_dir):
    from ocnn_cli import Localizer

    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    door = _add_door(map_path)
    result = _rebuild(pano_dir, map_path)
    assert result.exit_code == 0, result.output
    assert "added 8" in result.stdout and "kept 1 added through the API" in result.stdout
    with Localizer.open(map_path) as localizer:
        best = localizer.query(door, top_k=1).best
        assert best.name == "door" and best.feature_distance < 1e-4
        assert (best.x, best.y, best.room) == (1.5, 2.5, "hall")
        assert localizer.info()["exemplars"] == 9 and localizer.verify() == []


@pytest.mark.parametrize("loss", ["kept image gone", "name taken by a folder image"])
def test_rebuild_that_would_lose_an_api_exemplar_refuses(tmp_path, pano_dir, loss):
    from ocnn_cli import Localizer

    map_path = tmp_path / "map"
    (pano_dir / "p7.png").rename(tmp_path / "p7.png")
    build_map(pano_dir, map_path, load_embedder("pixels"))
    _add_door(map_path)
    if loss == "kept image gone":
        for kept in (map_path / "images").iterdir():
            kept.unlink()
    else:  # an API add named p7.png, then the folder's own p7.png (another image) comes back
        with Localizer.open(map_path) as localizer:
            assert localizer.add(photo_panorama(22)[::-1].copy(), "p7.png")
        (tmp_path / "p7.png").rename(pano_dir / "p7.png")
    before = _map_files(map_path)
    result = _rebuild(pano_dir, map_path)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "would lose 1 exemplar(s) added through the API" in lines[0]
    assert _map_files(map_path) == before and _debris(map_path) == []


def test_verify_reports_stray_and_missing_kept_images(tmp_path, pano_dir):
    from ocnn_cli import Localizer

    map_path = tmp_path / "map"
    build_map(pano_dir, map_path, load_embedder("pixels"))
    _add_door(map_path)
    assert runner.invoke(app, ["map", "verify", "--map", str(map_path)]).exit_code == 0
    with Localizer.open(map_path) as localizer:
        assert localizer.add(photo_panorama(23)[:, ::-1].copy(), "window")
        window = next(map_path / r["source"] for r in localizer.list() if r["name"] == "window")
    window.unlink()
    (map_path / "images" / f"{'0' * 64}.png").write_bytes(b"left by a crash")
    result = runner.invoke(app, ["map", "verify", "--map", str(map_path)])
    assert result.exit_code == 1
    problems = result.stderr.strip().splitlines()
    assert len(problems) == 2
    assert any(f"{'0' * 64}.png" in p and "no exemplar uses" in p for p in problems)
    assert any("'window'" in p and "missing" in p for p in problems)
