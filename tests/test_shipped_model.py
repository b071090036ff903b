"""The shipped default model beats raw pixels on a small evaluation split, through the CLI.

One evaluation scene is rendered (its mapping path and 300 localization queries under changed
light, camera height and sensor noise), mapped with each model by `ocnn map build` and queried
with `ocnn query --json`: the product's own path, scored here from the poses alone.

The margin: a query's recall-tolerance is the share of tolerances e = 0, 0.1, .., 1 m at which
its answer lies within e of its true closest exemplar; the mean over queries is the paper's
mean recall-tolerance. The test asks the mean of the paired difference (O-CNN minus pixels,
query by query) to be at least 10 points, and its 99% normal lower bound to be above 0.
Measured here (home-12, 117 exemplars, 300 queries): 66.5 against 38.2, a paired difference of
28.4 points (standard error 2.7, so a 99% lower bound of 21.4); O-CNN is better on 146 queries
and worse on 32.

Why it cannot be flaky: nothing in it is random at run time. The world, the queries and their
appearance changes come from fixed seeds; the weights ship with the code; the search is exact
(flat FAISS). Rerun on the same code, it gives the same numbers. It changes only when the
code, the world or the weights change, and then only by whole queries: one query moves the
mean by at most 1/300 of 100 points, so a change that flips a few near-ties cannot cross the
margin; it takes a model (or a world) 15 points worse.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENE = "home-12"
QUERIES = 300
TOLERANCES = np.round(np.arange(0, 11) * 0.1, 1)  # the paper's e = 0 .. 1 m
MARGIN_POINTS = 10.0
Z_99 = 2.576

pytestmark = pytest.mark.slow


def _ocnn(folder: Path, *args: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLCONFIGDIR": str(folder / ".mpl")}
    done = subprocess.run([sys.executable, "-m", "ocnn_cli", *args], cwd=folder, env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"ocnn {' '.join(args)}: {done.stderr}"
    return done.stdout


def _positions(poses_csv: Path) -> dict[str, np.ndarray]:
    with poses_csv.open(newline="") as handle:
        return {row["name"]: np.array([float(row["x"]), float(row["y"])])
                for row in csv.DictReader(handle)}


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("split")
    _ocnn(folder, "world", "generate", "data", "--split", "test", "--scene", SCENE,
          "--queries", str(QUERIES), "--spacing", "0.5", "--nfov-size", "0", "--quiet")
    return folder


def per_query_recall(folder: Path, model: str) -> np.ndarray:
    """Each query's share of tolerances met, in the localization poses.csv's order."""
    mapping, queries = folder / "data" / SCENE / "mapping", folder / "data" / SCENE / "localization"
    map_dir = folder / f"map-{model}"
    _ocnn(folder, "map", "build", str(mapping), "--map", str(map_dir), "--model", model,
          "--quiet")
    answers = [json.loads(line) for line in
               _ocnn(folder, "query", str(queries), "--map", str(map_dir), "--json",
                     "--top-k", "1").splitlines() if line.strip()]
    by_name = {Path(a["query"]).name: a["exemplar"] for a in answers}
    exemplars, query_xy = _positions(mapping / "poses.csv"), _positions(queries / "poses.csv")
    assert len(by_name) == len(query_xy) == QUERIES
    names = list(exemplars)
    map_xy = np.stack([exemplars[n] for n in names])
    shares = []
    for name, xy in query_xy.items():
        truth = map_xy[np.argmin(np.linalg.norm(map_xy - xy, axis=1))]
        error = np.linalg.norm(exemplars[by_name[name]] - truth)
        shares.append(float((error <= TOLERANCES + 1e-6).mean()))
    return 100 * np.array(shares)


def test_shipped_default_beats_pixels(split: Path) -> None:
    ocnn = per_query_recall(split, "ocnn-clcr")
    pixels = per_query_recall(split, "pixels")
    difference = ocnn - pixels
    lower = difference.mean() - Z_99 * difference.std(ddof=1) / np.sqrt(len(difference))
    summary = (f"mean recall-tolerance {ocnn.mean():.1f} (ocnn-clcr) against {pixels.mean():.1f} "
               f"(pixels); paired difference {difference.mean():.1f}, 99% lower bound "
               f"{lower:.1f} over {len(difference)} queries")
    assert difference.mean() >= MARGIN_POINTS and lower > 0, summary
