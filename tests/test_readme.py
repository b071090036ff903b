"""Every `ocnn ...` line of the README's code blocks runs, in order, in one fresh folder.

Each line runs as `python -m ocnn_cli ...` with this interpreter (so it tests this checkout)
and fails on an unexpected exit status or a traceback. `COMMANDS` says how each README line
runs: as written, or with its sizes turned down (fewer iterations, one small scene, `--quick`),
or as a server that is started, asked `/healthz` and stopped. A README line that is not in
`COMMANDS`, or an entry whose line left the README, fails `test_every_readme_line_has_an_entry`:
a new or changed README line needs an entry here.

The lines that take more than a few seconds are marked `slow` (`pytest -m slow
tests/test_readme.py` runs them, about 5 minutes on 2 cores); `make test` runs the fast ones.
No fast line depends on a slow one's output, nor a slow one on a fast one's, so either set
runs alone.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import camera_looking, panorama_camera, write_colmap, write_opensfm, write_video

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PROGRAMS = (".venv/bin/ocnn", "ocnn")
CURL = "curl"  # curl lines talk to the server an `ocnn serve` line started
# The default evaluation split's folder spells out its settings; in a key it is `<split>`.
SPLIT_FOLDER = re.compile(r"ocnn-data/[^/\s]+/")
LINE_TIMEOUT_S = 420

# The inputs the README's lines name, prepared in the folder before the first line runs.
PANORAMAS = "my_panoramas"
QUERY_IMAGE = "now.jpg"
SPLIT = "small-split"  # a one-scene evaluation split, for the lines that evaluate
SPLIT_SCENE = "home-11"
TRAIN_SCENE = "home-02"
SPLIT_COMMAND = ["world", "generate", SPLIT, "--split", "test", "--scene", SPLIT_SCENE,
                 "--queries", "12", "--spacing", "1.0", "--size", "64x128", "--nfov-size", "0",
                 "--quiet"]


@dataclass(frozen=True)
class Run:
    """How one README line runs here."""

    args: tuple[str, ...] | None = None  # instead of the line (sizes turned down); None: as is
    slow: bool = False
    xfail: str | None = None  # whose current work fixes it (strict: passing fails)
    serve: bool = False  # start it and GET /healthz; it stops before the next non-curl line
    curl: bool = False  # a `curl` line, sent to the server the line before started
    exit_codes: tuple[int, ...] = (0,)
    needs_split: bool = False
    database: bool = False  # with $OCNN_MAP naming a map in the suite's Postgres (conftest)


def _args(text: str) -> tuple[str, ...]:
    return tuple(shlex.split(text))


# README line (the words after `ocnn`, comment dropped) -> how it runs, in the README's order.
COMMANDS: dict[str, list[Run]] = {
    "map build my_panoramas/": [Run()],
    "query now.jpg": [Run()],
    "query now.jpg --json": [Run()],
    "query now.jpg --max-metres 1.0": [Run()],
    "map info | list | remove NAME | verify": [
        Run(_args("map info")), Run(_args("map list")),
        Run(_args("map remove pano-05.png")), Run(_args("map verify"))],
    "map build walk.mp4 --every 0.2 --poses walk.csv": [Run()],
    "query now.mp4 --every 0.5 --json": [Run()],
    "query now.mp4 --every 0.2 --sequence --json": [Run()],
    "serve --map ocnn-map": [Run(serve=True)],
    "curl --data-binary @now.jpg -H Content-Type: image/jpeg "
    "http://127.0.0.1:8765/v1/query?top_k=3": [Run(curl=True)],
    "map build my_panoramas/ --model ocnn-clcr": [Run(database=True)],
    "query now.jpg --top-k 3": [Run(database=True)],
    "serve --workers 2": [Run(serve=True, database=True)],
    "map build site/images/ --poses site/reconstruction.json --map site-map": [Run()],
    "query now.jpg --map site-map": [Run()],
    "map build site/images/ --poses colmap-site/sparse_equirectangular/0 --level --scale "
    "pano-00.jpg,pano-05.jpg,4.2 --map site-map-colmap": [Run()],
    "map build site/images/ --poses colmap-site/sparse/0 --view-prefix pano_camera4/ --level "
    "--scale pano-00.jpg,pano-05.jpg,4.2 --map site-map-views": [Run()],
    "export hloc global-feats-ocnn.h5 --map site-map --queries now.jpg": [Run()],
    "export pairs pairs-ocnn.txt --map site-map --queries now.jpg --top-k 5": [Run()],
    "world list": [Run()],
    "world preview home-11 plan.png": [Run()],
    "world generate data/train --split train": [
        Run(_args(f"world generate data/train --split train --scene {TRAIN_SCENE} --places 2 "
                  "--size 64x128 --quiet"), slow=True)],
    "train --recipe ocnn-clcr --seed 1 --data data/train --out runs/clcr": [
        Run(_args("train --recipe ocnn-clcr --seed 1 --data data/train --out runs/clcr "
                  "--iterations 20 --batch 32 --quiet"), slow=True)],
    "train --recipe netvlad --seed 1 --data data/train --out runs/netvlad": [
        Run(_args("train netvlad --seed 1 --data data/train --out runs/netvlad --iterations 3 "
                  "--queries-per-batch 2 --quiet"), slow=True)],
    "bench --split val --metric recall-tolerance --condition both --methods "
    "runs/clcr.safetensors": [
        Run(_args(f"world generate {SPLIT}-val --split val --scene office-01 "
                  "--queries-per-room 1 --spacing 1.0 --size 64x128 --rearranged --quiet"),
            slow=True),
        Run(_args(f"bench --split val --metric recall-tolerance --condition both --methods "
                  f"runs/clcr.safetensors --data {SPLIT}-val --quiet"), slow=True)],
    "train posenet --map-data ocnn-data/<split>/home-11/mapping --out runs/posenet": [
        Run(_args(f"train posenet --map-data {SPLIT}/{SPLIT_SCENE}/mapping --out runs/posenet "
                  "--iterations 5 --batch 8 --quiet"), slow=True, needs_split=True)],
    # PoseNet trains a model per map (1,200 steps here, 150 with --quick): it runs in the
    # `--quick` lines only. The seven ablation variants share ocnn-clcr's code path.
    "bench --metric recall-tolerance --methods ocnn-clcr,disloc,netvlad,posenet": [
        Run(_args(f"bench --metric recall-tolerance --methods ocnn-clcr,disloc,netvlad "
                  f"--data {SPLIT} --quiet"), slow=True, needs_split=True)],
    "bench --metric recall-tolerance --methods ocnn-clcr,netvlad --condition both": [
        Run(_args(f"world generate {SPLIT}-both --split test --scene {SPLIT_SCENE} "
                  "--queries-per-room 1 --spacing 1.0 --size 64x128 --nfov-size 0 "
                  "--rearranged --quiet"), slow=True),
        Run(_args(f"bench --metric recall-tolerance --methods ocnn-clcr,netvlad --condition "
                  f"both --data {SPLIT}-both --quiet"), slow=True)],
    "bench --metric navigation --methods ocnn-clcr,netvlad --episodes 10": [
        Run(_args("bench --metric navigation --methods ocnn-clcr,netvlad --episodes 1 --quiet"),
            slow=True)],
    "bench --metric speed --methods ocnn-clcr,disloc,netvlad,posenet": [
        Run(_args(f"bench --metric speed --methods ocnn-clcr,disloc,netvlad --data {SPLIT}"),
            slow=True, needs_split=True)],
    "bench --metric precision-recall --methods ocnn-clcr,netvlad,disloc,pixels": [
        Run(_args(f"bench --metric precision-recall --methods ocnn-clcr,pixels --data {SPLIT} "
                  "--quiet"), slow=True, needs_split=True)],
    "bench --metric sequence --methods ocnn-clcr,netvlad --out results/": [
        Run(_args("bench --metric sequence --methods ocnn-clcr --walks 2 --out results/ "
                  "--quiet"), slow=True)],
    "bench --metric all --out results/": [
        Run(_args(f"bench --metric all --out results/ --quick --methods ocnn-clcr,pixels "
                  f"--data {SPLIT} --quiet"), slow=True, needs_split=True)],
    "bench --metric all --quick": [
        Run(_args(f"bench --metric all --quick --methods ocnn-clcr,disloc,netvlad,posenet,pixels "
                  f"--data {SPLIT} --quiet"), slow=True, needs_split=True)],
    "navigate home-11 --start 7.25,6.5 --target 8.96,6.56 --out episode.png": [
        Run(slow=True)],
}


def readme_lines(text: str) -> list[tuple[str, list[str]]]:
    """The `ocnn` and `curl` lines of the README's fenced code blocks: (the line's words
    after `ocnn` joined by spaces, the split folder's name as `<split>`, which keys COMMANDS;
    the words)."""
    lines, in_block = [], False
    for raw in text.splitlines():
        if raw.lstrip().startswith("```"):
            in_block = not in_block
            continue
        if not in_block:
            continue
        words = shlex.split(raw, comments=True)
        if words and words[0] in PROGRAMS and len(words) > 1:
            lines.append((SPLIT_FOLDER.sub("ocnn-data/<split>/", " ".join(words[1:])),
                          words[1:]))
        elif words and words[0] == CURL:
            lines.append((" ".join(words), words))
    return lines


def python_blocks(text: str) -> list[str]:
    """The README's ```python blocks."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def _steps() -> list:
    params = []
    for n, (line, words) in enumerate(readme_lines(README.read_text())):
        runs = COMMANDS.get(line, [None])
        for k, run in enumerate(runs):
            marks = []
            if run is not None and run.slow:
                marks.append(pytest.mark.slow)
            if run is not None and run.xfail:
                marks.append(pytest.mark.xfail(reason=run.xfail, strict=True))
            label = f"{n:02d}.{k}-{' '.join(run.args) if run and run.args else line}"
            params.append(pytest.param(line, words, run, id=re.sub(r"\s+", "_", label)[:90],
                                       marks=marks))
    return params


def test_every_readme_line_has_an_entry() -> None:
    lines = [line for line, _ in readme_lines(README.read_text())]
    unknown = [line for line in lines if line not in COMMANDS]
    stale = [line for line in COMMANDS if line not in lines]
    assert not unknown, (f"README lines with no entry in tests/test_readme.py COMMANDS (say how "
                         f"each runs, sizes turned down if it takes minutes): {unknown}")
    assert not stale, f"COMMANDS entries whose line is no longer in the README: {stale}"


def test_readme_split_folder_is_the_bench_default() -> None:
    """The `ocnn-data/...` folder a README line names is the one the bench renders (the
    runner gives those lines its small split instead, so it checks the name here)."""
    from ocnn_cli.lab.bench.evalset import default_test_dir

    named = {match.group(0).rstrip("/") for _, words in readme_lines(README.read_text())
             for word in words if (match := SPLIT_FOLDER.match(word))}
    assert named <= {str(default_test_dir())}, named


def test_readme_line_parsing() -> None:
    text = ("intro `ocnn query x.jpg` in prose\n```\nmake demo    # not ocnn\n"
            ".venv/bin/ocnn map build a/   # embeds\nocnn world list\n"
            "ocnn train posenet --map-data ocnn-data/test-s0.1-q3/home-11/mapping\n"
            "curl -H 'A: b' 'http://h/x?k=3'\n```\n.venv/bin/ocnn outside --a-block\n"
            "```python\nprint(1)\n```\n")
    assert readme_lines(text) == [("map build a/", ["map", "build", "a/"]),
                                  ("world list", ["world", "list"]),
                                  ("train posenet --map-data ocnn-data/<split>/home-11/mapping",
                                   ["train", "posenet", "--map-data",
                                    "ocnn-data/test-s0.1-q3/home-11/mapping"]),
                                  ("curl -H A: b http://h/x?k=3",
                                   ["curl", "-H", "A: b", "http://h/x?k=3"])]
    assert python_blocks(text) == ["print(1)\n"]


@dataclass
class Folder:
    """The folder the lines run in, and the server a `serve` line left running."""

    path: Path
    env: dict[str, str]
    split_ready: bool = False
    server: subprocess.Popen | None = None
    port: int = 0

    def stop_server(self) -> str:
        """Stop the running server; its stderr."""
        if self.server is None:
            return ""
        self.server.terminate()
        try:
            _, err = self.server.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.server.kill()
            _, err = self.server.communicate()
        self.server = None
        assert "Traceback" not in err, err
        return err


def _render(folder: Path, poses: np.ndarray) -> np.ndarray:
    from ocnn_cli.lab.world.render import render_panoramas
    from ocnn_cli.lab.world.scenes import load_scene

    return render_panoramas(load_scene(SPLIT_SCENE), poses, (64, 128))


def _prepare_inputs(folder: Path) -> None:
    """What the README's lines name, rendered in one room of an evaluation scene:
    my_panoramas/ (six panoramas and a poses.csv); now.jpg (0.2 m from one of them, turned 40
    degrees) and the Python example's door.jpg, a.jpg, b.jpg; walk.mp4 (2 s at 5 fps along a
    line) with walk.csv (time_s,x,y,yaw_deg,room), and now.mp4 (1 s back along it)."""
    from ocnn_cli.lab.world.scenes import load_scene

    xy = load_scene(SPLIT_SCENE).sample_free(np.random.default_rng(7), 10, room=0)
    poses = np.c_[xy[:6], np.zeros(6)]
    stills = np.c_[xy[[2, 6, 7, 8]] + [0.2, 0.0], [40.0, 0.0, 90.0, 180.0]]
    walk = np.c_[np.linspace(xy[0], xy[9], 10), np.zeros(10)]
    images = _render(folder, np.r_[poses, stills, walk])
    panoramas = folder / PANORAMAS
    panoramas.mkdir()
    with (panoramas / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "x", "y", "yaw_deg", "scene", "room"])
        for i, (image, pose) in enumerate(zip(images[:6], poses)):
            name = f"pano-{i:02d}.png"
            assert cv2.imwrite(str(panoramas / name), image[..., ::-1])
            writer.writerow([name, f"{pose[0]:.3f}", f"{pose[1]:.3f}", "0", SPLIT_SCENE, "0"])
    for name, image in zip([QUERY_IMAGE, "door.jpg", "a.jpg", "b.jpg"], images[6:10]):
        assert cv2.imwrite(str(folder / name), image[..., ::-1])
    write_video(folder / "walk.mp4", images[10:], fps=5)
    with (folder / "walk.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["time_s", "x", "y", "yaw_deg", "room"])
        for i, pose in enumerate(walk):
            writer.writerow([f"{i / 5:.2f}", f"{pose[0]:.3f}", f"{pose[1]:.3f}", "0", "0"])
    write_video(folder / "now.mp4", images[:9:-1][:5], fps=5)
    _prepare_reconstructions(folder)


def _prepare_reconstructions(folder: Path) -> None:
    """site/images/ (six panoramas 0.84 m apart on a line, pano-00 to pano-05 4.2 m, each
    turned its own way) with the reconstructions the README's lines read: OpenSfM's
    site/reconstruction.json, and COLMAP's colmap-site/sparse_equirectangular/0 and
    colmap-site/sparse/0 (panorama_sfm.py's rig views) in a frame tilted, shifted and
    scaled as COLMAP's arbitrary one is."""
    from ocnn_cli.lab.world.scenes import load_scene
    from ocnn_cli.sfm.geometry import rotation_from_axis_angle

    scene = load_scene(SPLIT_SCENE)
    rng = np.random.default_rng(11)
    line = None
    while line is None:
        start, angle = scene.sample_free(rng, 1, room=0)[0], rng.uniform(0, 2 * np.pi)
        points = start + np.outer(np.arange(6) * 0.84, [np.sin(angle), np.cos(angle)])
        line = points if scene.is_free(points).all() else None
    yaws = np.array([10.0, 75.0, 140.0, 205.0, 270.0, 335.0])
    images = _render(folder, np.c_[line, yaws])
    site = folder / "site" / "images"
    site.mkdir(parents=True)
    for i, image in enumerate(images):
        assert cv2.imwrite(str(site / f"pano-{i:02d}.jpg"), image[..., ::-1])
    names = [f"pano-{i:02d}.jpg" for i in range(6)]
    cameras = {n: panorama_camera(x, y, 1.2, yaw) for n, (x, y), yaw in zip(names, line, yaws)}
    write_opensfm(folder / "site" / "reconstruction.json", [cameras])
    tilt = rotation_from_axis_angle(np.array([1.0, 0.3, 0.0]) * 1.2)
    shift, scale = np.array([2.0, -1.0, 5.0]), 0.3

    def arbitrary(views: dict) -> dict:  # world' = scale * tilt world + shift
        out = {}
        for name, (rotation, t) in views.items():
            centre = scale * (tilt @ (-rotation.T @ t)) + shift
            out[name] = (rotation @ tilt.T, -(rotation @ tilt.T) @ centre)
        return out

    write_colmap(folder / "colmap-site" / "sparse_equirectangular" / "0", arbitrary(cameras),
                 binary=True)
    views = {}
    for name, (x, y), yaw in zip(names, line, yaws):
        for view, turn in enumerate([0, 90, 180, 270]):  # views 4-7: level, yaw 0 ... 270
            views[f"pano_camera{4 + view}/{name}"] = camera_looking(yaw + 180 + turn, x, y, 1.2)
    write_colmap(folder / "colmap-site" / "sparse" / "0", arbitrary(views), camera="PINHOLE")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = tmp_path_factory.mktemp("readme")
    _prepare_inputs(path)
    env = {k: v for k, v in os.environ.items() if k != "OCNN_MAP"}
    env.update(MPLCONFIGDIR=str(path / ".mpl"), PYTHONPATH=str(ROOT))
    folder = Folder(path, env)
    yield folder
    folder.stop_server()


def _ocnn(args) -> list[str]:
    return [sys.executable, "-m", "ocnn_cli", *args]


def _run(folder: Folder, command: list[str], exit_codes=(0,)) -> subprocess.CompletedProcess:
    done = subprocess.run(command, cwd=folder.path, env=folder.env, capture_output=True,
                          text=True, timeout=LINE_TIMEOUT_S)
    output = f"$ {shlex.join(command)}\nexit {done.returncode}\n{done.stdout}\n{done.stderr}"
    assert done.returncode in exit_codes and "Traceback" not in done.stderr, output
    return done


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _serve(folder: Folder, args: tuple[str, ...]) -> None:
    """Start the server on a free loopback port and wait for /healthz to answer 200."""
    folder.port = _free_port()
    words = list(args)
    if "--port" in words:
        words[words.index("--port") + 1] = str(folder.port)
    else:
        words += ["--port", str(folder.port)]
    folder.server = subprocess.Popen(_ocnn(words), cwd=folder.path, env=folder.env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True)
    status, deadline = None, time.monotonic() + 120
    while status != 200 and time.monotonic() < deadline and folder.server.poll() is None:
        try:
            url = f"http://127.0.0.1:{folder.port}/healthz"
            with urllib.request.urlopen(url, timeout=5) as answer:
                status = answer.status
        except OSError:
            time.sleep(0.5)
    if status != 200:
        err = folder.stop_server()
        pytest.fail(f"$ ocnn {shlex.join(words)}: /healthz never answered 200\n{err}")


def _curl(folder: Folder, words: list[str]) -> None:
    """A README curl line, sent to the server the serve line started, on its port."""
    if folder.server is None:
        pytest.fail(f"{shlex.join(words)}: no `ocnn serve` line before it started a server")
    if shutil.which(CURL) is None:
        pytest.skip("curl is not installed")
    command = [re.sub(r"127\.0\.0\.1:\d+", f"127.0.0.1:{folder.port}", w) for w in words]
    done = _run(folder, [*command, "--fail-with-body", "--silent", "--show-error"])
    assert "exemplar" in json.loads(done.stdout), done.stdout


@pytest.mark.parametrize(("line", "words", "run"), _steps())
def test_readme_line(folder: Folder, line: str, words: list[str], run: Run | None,
                     request) -> None:
    if run is None:
        pytest.fail(f"README line `{line}` has no entry in COMMANDS")
    if not run.curl:
        folder.stop_server()
    if run.needs_split and not folder.split_ready:
        _run(folder, _ocnn(SPLIT_COMMAND))
        folder.split_ready = True
    if run.database:
        folder.env["OCNN_MAP"] = request.getfixturevalue("pg_database") + "?map=readme"
    try:
        if run.curl:
            _curl(folder, words)
        elif run.serve:
            _serve(folder, run.args or tuple(words))
        else:
            _run(folder, _ocnn(run.args or words), run.exit_codes)
    finally:
        folder.env.pop("OCNN_MAP", None)


def test_readme_python_examples(folder: Folder) -> None:
    """Each ```python block runs in the folder (after the lines: it uses their map)."""
    folder.stop_server()
    if not (folder.path / "ocnn-map").exists():
        _run(folder, _ocnn(["map", "build", PANORAMAS, "--quiet"]))
    for code in python_blocks(README.read_text()):
        _run(folder, [sys.executable, "-c", code])
