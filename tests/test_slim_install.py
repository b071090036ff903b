"""The slim install (`pip install .`, no PyTorch) maps, queries and serves.

It installs the package into a fresh virtual environment (about 1.5 minutes from the local
package index) and is part of `make test`, which is all that `.ci/run` runs.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from conftest import photo_panorama, write_rgb

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(args, capture_output=True, text=True, timeout=900, **kwargs)
    assert done.returncode == 0, f"{args}: {done.stderr[-3000:]}"
    return done


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_slim_install_maps_queries_and_serves(tmp_path):
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)])
    _run([str(venv / "bin" / "pip"), "install", "--quiet", str(ROOT)])
    no_torch = subprocess.run([str(venv / "bin" / "python"), "-c", "import torch"],
                              capture_output=True, text=True, timeout=120)
    assert no_torch.returncode != 0 and "No module named 'torch'" in no_torch.stderr

    panos = tmp_path / "panos"
    panos.mkdir()
    for i in range(6):
        write_rgb(panos / f"p{i}.png", photo_panorama(i, (160, 320)))
    ocnn = str(venv / "bin" / "ocnn")
    env = {**os.environ, "OCNN_MAP": str(tmp_path / "map")}
    env.pop("OCNN_BACKEND", None)
    _run([ocnn, "map", "build", str(panos), "--quiet"], env=env)
    answer = json.loads(_run([ocnn, "query", str(panos / "p2.png"), "--json"], env=env).stdout)
    assert answer["exemplar"] == "p2.png" and answer["feature_distance"] < 1e-4
    training = subprocess.run([ocnn, "train", "--out", str(tmp_path / "m")], env=env,
                              capture_output=True, text=True, timeout=120)
    assert training.returncode == 2 and "pip install 'ocnn[train]'" in training.stderr

    port = _free_port()
    server = subprocess.Popen([ocnn, "serve", "--port", str(port)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        url = f"http://127.0.0.1:{port}"
        for _ in range(120):  # up to a minute for the worker to load the model
            try:
                with urllib.request.urlopen(f"{url}/healthz", timeout=2):
                    break
            except OSError:
                assert server.poll() is None, server.stderr.read().decode()[-2000:]
                time.sleep(0.5)
        request = urllib.request.Request(f"{url}/v1/query", data=(panos / "p4.png").read_bytes(),
                                         headers={"Content-Type": "image/png"})
        with urllib.request.urlopen(request, timeout=30) as reply:
            assert json.loads(reply.read())["exemplar"] == "p4.png"
    finally:
        server.terminate()
        server.wait(timeout=30)
