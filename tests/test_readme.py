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
import os
import re
import shlex
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PROGRAMS = (".venv/bin/ocnn", "ocnn")
LINE_TIMEOUT_S = 420

# The inputs the README's lines name, prepared in the folder before the first line runs.
PANORAMAS = "my_panoramas"
QUERY_IMAGE = "now.jpg"
SPLIT = "small-split"  # a one-scene evaluation split, for the lines that evaluate
SPLIT_SCENE = "home-11"
TRAIN_SCENE = "home-01"
SPLIT_COMMAND = ["world", "generate", SPLIT, "--split", "test", "--scene", SPLIT_SCENE,
                 "--queries", "12", "--spacing", "1.0", "--size", "64x128", "--quiet"]


@dataclass(frozen=True)
class Run:
    """How one README line runs here."""

    args: tuple[str, ...] | None = None  # instead of the line (sizes turned down); None: as is
    slow: bool = False
    xfail: str | None = None  # whose current work fixes it (strict: passing fails)
    serve: bool = False  # start it, GET /healthz, stop it
    exit_codes: tuple[int, ...] = (0,)
    needs_split: bool = False


def _args(text: str) -> tuple[str, ...]:
    return tuple(shlex.split(text))


# README line (the words after `ocnn`, comment dropped) -> how it runs, in the README's order.
COMMANDS: dict[str, list[Run]] = {
    "map build my_panoramas/": [Run()],
    "query now.jpg": [Run()],
    "query now.jpg --json": [Run()],
    "map info | list | remove NAME | verify": [
        Run(_args("map info")), Run(_args("map list")),
        Run(_args("map remove pano-05.png")), Run(_args("map verify"))],
    "world list": [Run()],
    "world preview home-11 plan.png": [Run()],
    "world generate data/train --split train": [
        Run(_args(f"world generate data/train --split train --scene {TRAIN_SCENE} --places 2 "
                  "--size 64x128 --quiet"), slow=True)],
    "train --variant clcr --data data/train --out runs/clcr": [
        Run(_args("train --variant clcr --data data/train --out runs/clcr --iterations 20 "
                  "--batch 16 --quiet"), slow=True)],
    "train netvlad --data data/train --out runs/netvlad": [
        Run(_args("train netvlad --data data/train --out runs/netvlad --iterations 3 "
                  "--queries-per-batch 2 --quiet"), slow=True)],
    "train posenet --map-data ocnn-data/test-128x256-seed0-q400/home-11/mapping --out "
    "runs/posenet": [
        Run(_args(f"train posenet --map-data {SPLIT}/{SPLIT_SCENE}/mapping --out runs/posenet "
                  "--iterations 5 --batch 8 --quiet"), slow=True, needs_split=True)],
    "bench --metric recall-tolerance --methods ocnn-clcr,disloc,netvlad,posenet": [
        Run(_args(f"bench --metric recall-tolerance --methods ocnn-clcr,disloc,netvlad,posenet "
                  f"--data {SPLIT} --quiet"), slow=True, needs_split=True)],
    "bench --metric navigation --methods ocnn-clcr,netvlad --episodes 10": [
        Run(_args("bench --metric navigation --methods ocnn-clcr,netvlad --episodes 1 --quiet"),
            slow=True)],
    "bench --metric speed --methods ocnn-clcr,disloc,netvlad,posenet": [
        Run(_args(f"bench --metric speed --methods ocnn-clcr,disloc,netvlad,posenet "
                  f"--data {SPLIT}"), slow=True, needs_split=True)],
    "bench --metric all --out results/": [
        Run(_args(f"bench --metric all --out results/ --quick --data {SPLIT} --quiet"),
            slow=True, needs_split=True)],
    "bench --metric all --quick": [
        Run(_args(f"bench --metric all --quick --data {SPLIT} --quiet"), slow=True,
            needs_split=True)],
    "navigate home-11 --start 7.25,6.5 --target 8.96,6.56 --out episode.png": [
        Run(slow=True)],
}


def readme_lines(text: str) -> list[str]:
    """The `ocnn` lines of the README's fenced code blocks, as the words after the program."""
    lines, in_block = [], False
    for raw in text.splitlines():
        if raw.lstrip().startswith("```"):
            in_block = not in_block
            continue
        if not in_block:
            continue
        words = shlex.split(raw, comments=True)
        if words and words[0] in PROGRAMS and len(words) > 1:
            lines.append(" ".join(words[1:]))
    return lines


def _steps() -> list:
    params = []
    for n, line in enumerate(readme_lines(README.read_text())):
        runs = COMMANDS.get(line, [None])
        for k, run in enumerate(runs):
            marks = []
            if run is not None and run.slow:
                marks.append(pytest.mark.slow)
            if run is not None and run.xfail:
                marks.append(pytest.mark.xfail(reason=run.xfail, strict=True))
            label = f"{n:02d}.{k}-{' '.join(run.args) if run and run.args else line}"
            params.append(pytest.param(line, run, id=re.sub(r"\s+", "_", label)[:90],
                                       marks=marks))
    return params


def test_every_readme_line_has_an_entry() -> None:
    lines = readme_lines(README.read_text())
    unknown = [line for line in lines if line not in COMMANDS]
    stale = [line for line in COMMANDS if line not in lines]
    assert not unknown, (f"README lines with no entry in tests/test_readme.py COMMANDS (say how "
                         f"each runs, sizes turned down if it takes minutes): {unknown}")
    assert not stale, f"COMMANDS entries whose line is no longer in the README: {stale}"


def test_readme_line_parsing() -> None:
    text = ("intro `ocnn query x.jpg` in prose\n```\nmake demo    # not ocnn\n"
            ".venv/bin/ocnn map build a/   # embeds\nocnn world list\n```\n"
            ".venv/bin/ocnn outside --a-block\n")
    assert readme_lines(text) == ["map build a/", "world list"]


@dataclass
class Folder:
    """The folder the lines run in, and what the lines so far have prepared."""

    path: Path
    env: dict[str, str]
    split_ready: bool = False
    log: list[str] = field(default_factory=list)


def _prepare_inputs(folder: Path) -> None:
    """my_panoramas/: six rendered panoramas of one room with a poses.csv; now.jpg: a view
    0.2 m from one of them, turned 40 degrees."""
    from ocnn_cli.world.render import render_panoramas
    from ocnn_cli.world.scenes import load_scene

    scene = load_scene(SPLIT_SCENE)
    xy = scene.sample_free(np.random.default_rng(7), 6, room=0)
    poses = np.c_[xy, np.zeros(6)]
    query_pose = np.array([[xy[2, 0] + 0.2, xy[2, 1], 40.0]])
    panoramas = folder / PANORAMAS
    panoramas.mkdir()
    images = render_panoramas(scene, np.r_[poses, query_pose], (64, 128))
    with (panoramas / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "x", "y", "yaw_deg", "scene", "room"])
        for i, (image, pose) in enumerate(zip(images[:-1], poses)):
            name = f"pano-{i:02d}.png"
            assert cv2.imwrite(str(panoramas / name), image[..., ::-1])
            writer.writerow([name, f"{pose[0]:.3f}", f"{pose[1]:.3f}", "0", SPLIT_SCENE, "0"])
    assert cv2.imwrite(str(folder / QUERY_IMAGE), images[-1][..., ::-1])


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Folder:
    path = tmp_path_factory.mktemp("readme")
    _prepare_inputs(path)
    env = {k: v for k, v in os.environ.items() if k != "OCNN_MAP"}
    env.update(MPLCONFIGDIR=str(path / ".mpl"), PYTHONPATH=str(ROOT))
    return Folder(path, env)


def _ocnn(args: tuple[str, ...] | list[str]) -> list[str]:
    return [sys.executable, "-m", "ocnn_cli", *args]


def _run(folder: Folder, args, exit_codes=(0,)) -> subprocess.CompletedProcess:
    done = subprocess.run(_ocnn(args), cwd=folder.path, env=folder.env, capture_output=True,
                          text=True, timeout=LINE_TIMEOUT_S)
    output = f"$ ocnn {shlex.join(args)}\nexit {done.returncode}\n{done.stdout}\n{done.stderr}"
    assert done.returncode in exit_codes and "Traceback" not in done.stderr, output
    return done


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _serve(folder: Folder, args: tuple[str, ...]) -> None:
    """Start the server on a free loopback port, wait for /healthz to answer 200, stop it."""
    port = _free_port()
    words = list(args)
    if "--port" in words:
        words[words.index("--port") + 1] = str(port)
    else:
        words += ["--port", str(port)]
    server = subprocess.Popen(_ocnn(words), cwd=folder.path, env=folder.env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        status, deadline = None, time.monotonic() + 120
        while status != 200 and time.monotonic() < deadline and server.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
                    status = r.status
            except OSError:
                time.sleep(0.5)
    finally:
        server.terminate()
        try:
            _, err = server.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            _, err = server.communicate()
    assert status == 200, f"$ ocnn {shlex.join(words)}: /healthz never answered 200\n{err}"
    assert "Traceback" not in err, err


@pytest.mark.parametrize(("line", "run"), _steps())
def test_readme_line(folder: Folder, line: str, run: Run | None) -> None:
    if run is None:
        pytest.fail(f"README line `ocnn {line}` has no entry in COMMANDS")
    if run.needs_split and not folder.split_ready:
        _run(folder, SPLIT_COMMAND)
        folder.split_ready = True
    args = run.args or tuple(shlex.split(line))
    if run.serve:
        _serve(folder, args)
    else:
        _run(folder, args, run.exit_codes)
