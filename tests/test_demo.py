"""`ocnn demo`, as `make demo` runs it: it renders a scene, maps it, queries it and draws.

Slow: the demo renders its scene's whole mapping path (about a minute of CPU on 2 cores).
"""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

ROOT = Path(__file__).resolve().parents[1]
NUMBER = re.compile(r"\d+\.\d")

pytestmark = pytest.mark.slow


def _ocnn(folder: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "OCNN_MAP"}
    env.update(PYTHONPATH=str(ROOT), MPLCONFIGDIR=str(folder / ".mpl"))
    return subprocess.run([sys.executable, "-m", "ocnn_cli", *args], cwd=folder, env=env,
                          capture_output=True, text=True, timeout=600)


def _recall_row(stdout: str) -> list[float]:
    """The recall table's one row: recall at e = 0 .. 1 m, then the mean (percent)."""
    rows = [[float(v) for v in NUMBER.findall(line)] for line in stdout.splitlines()]
    rows = [row for row in rows if len(row) == 12]
    assert len(rows) == 1, stdout
    return rows[0]


def test_demo_maps_queries_and_draws(tmp_path: Path) -> None:
    done = _ocnn(tmp_path, "demo", "--out", "demo-out")
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    out = tmp_path / "demo-out"

    recall = _recall_row(done.stdout)
    assert recall == sorted(recall[:11]) + recall[11:], "recall must not fall as e grows"
    assert abs(sum(recall[:11]) / 11 - recall[11]) < 0.1, "the mean is the mean of the row"
    # The shipped model finds most places (68.9 on home-11 today); a broken model, a map of
    # the wrong scene or answers shuffled against their queries land near 10.
    assert recall[11] >= 50.0, done.stdout

    mapping = next(out.glob("data/*/mapping"))
    with (mapping / "poses.csv").open(newline="") as handle:
        exemplars = sum(1 for _ in csv.DictReader(handle))
    assert f"({exemplars} exemplars)" in done.stdout, done.stdout
    figure = cv2.imread(str(out / "demo-answers.png"))
    assert figure is not None and min(figure.shape[:2]) >= 300

    # The map the demo left behind is a map a user can keep using.
    assert _ocnn(tmp_path, "map", "verify", "--map", str(out / "map")).returncode == 0
    query = sorted((mapping.parent / "localization").glob("*.png"))[0]
    answer = _ocnn(tmp_path, "query", str(query), "--map", str(out / "map"), "--json")
    assert answer.returncode == 0, answer.stderr
    assert (mapping / json.loads(answer.stdout)["exemplar"]).exists()
