"""hloc's formats out of a map: the rotation-invariant roll key, `ocnn export hloc` read back
the way hloc reads global features, and `ocnn export pairs` against `ocnn query`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from conftest import write_rgb
from ocnn_cli.db.roll_key import roll_key
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.panorama import roll_yaw

runner = CliRunner()


def _unit(rng, *shape) -> np.ndarray:
    z = rng.normal(size=shape)
    return z / np.linalg.norm(z, axis=(-2, -1), keepdims=True)


@pytest.mark.parametrize("w", [20, 7])
def test_roll_key_is_invariant_keeps_the_norm_and_bounds_the_feature_distance(w):
    rng = np.random.default_rng(w)
    a, b = _unit(rng, 50, w, 8), _unit(rng, 50, w, 8)
    key_a, key_b = roll_key(a), roll_key(b)
    assert key_a.shape == (50, (w // 2 + 1) * 8)
    np.testing.assert_allclose(np.linalg.norm(key_a, axis=1), 1.0, atol=1e-6)
    for k in (1, 3, w - 1):
        np.testing.assert_allclose(roll_key(np.roll(a, -k, axis=1)), key_a, atol=1e-6)
    feature = np.array([min(np.linalg.norm(np.roll(a[i], -k, axis=0) - b[i])
                            for k in range(w)) for i in range(50)])
    bound = np.linalg.norm(key_a - key_b, axis=1)
    assert (bound <= feature + 1e-6).all()
    assert (bound < feature - 1e-3).any()  # a bound, not the distance itself


def _ocnn(*args: str):
    return runner.invoke(app, [*map(str, args)])


@pytest.fixture(params=["pixels", "tiny"])
def built(request, tmp_path, pano_dir, tiny_checkpoint):
    """A map of pano_dir, and a query folder: p3 turned right by 90 degrees, p6 as it is."""
    model = str(tiny_checkpoint) if request.param == "tiny" else "pixels"
    map_path = tmp_path / "map"
    done = _ocnn("map", "build", pano_dir, "--map", map_path, "--model", model, "--quiet")
    assert done.exit_code == 0, done.output
    queries = tmp_path / "queries"
    queries.mkdir()
    image = cv2.imread(str(pano_dir / "p3.png"))[..., ::-1]
    write_rgb(queries / "turned.png", roll_yaw(image, 90.0))
    write_rgb(queries / "same6.png", cv2.imread(str(pano_dir / "p6.png"))[..., ::-1])
    return map_path, queries


def _list_h5_names(path: Path) -> list[str]:
    """hloc/utils/io.py list_h5_names: the parents of every dataset."""
    names = []
    with h5py.File(str(path), "r") as fd:
        fd.visititems(lambda _, obj: names.append(obj.parent.name.strip("/"))
                      if isinstance(obj, h5py.Dataset) else None)
    return sorted(set(names))


def _get_descriptors(names: list[str], path: Path) -> np.ndarray:
    """hloc/pairs_from_retrieval.py get_descriptors."""
    with h5py.File(str(path), "r", libver="latest") as fd:
        return np.stack([fd[n]["global_descriptor"].__array__() for n in names]).astype(
            np.float32)


def test_export_hloc_reads_back_as_hloc_reads_global_features(tmp_path, built):
    map_path, queries = built
    out = tmp_path / "global-feats-ocnn.h5"
    done = _ocnn("export", "hloc", out, "--map", map_path, "--queries", queries)
    assert done.exit_code == 0, done.output
    exemplars = [f"p{i}.png" for i in range(8)]
    assert _list_h5_names(out) == sorted(exemplars + ["same6.png", "turned.png"])
    db = _get_descriptors(exemplars, out)
    query = _get_descriptors(["turned.png", "same6.png"], out)
    np.testing.assert_allclose(np.linalg.norm(db, axis=1), 1.0, atol=1e-5)
    with h5py.File(out, "r") as fd:
        assert list(fd["p0.png"]["image_size"][()]) == [128, 64]  # (width, height) as hloc
        assert "rotation-invariant" in fd.attrs["ocnn_descriptor"]
    # The descriptor does not see the turn (90 degrees: whole columns for both models).
    np.testing.assert_allclose(query[0], db[3], atol=2e-3)
    np.testing.assert_allclose(query[1], db[6], atol=2e-3)
    # hloc's retrieval: the inner product, best first (ties aside: an untrained network's
    # descriptors can lie close together). The turned copy of p3 finds p3.
    scores = query @ db.T
    assert scores[0, 3] == pytest.approx(1.0, abs=5e-3) and scores[0, 3] >= scores[0].max() - 1e-4
    assert scores[1, 6] >= scores[1].max() - 1e-4


def test_export_hloc_refuses_names_that_collide_and_writes_nothing(tmp_path, built, pano_dir):
    map_path, _ = built
    out = tmp_path / "g.h5"
    done = _ocnn("export", "hloc", out, "--map", map_path, "--queries", pano_dir / "p2.png")
    assert done.exit_code == 2 and "p2.png" in done.stderr and "Traceback" not in done.output
    assert not out.exists() and not list(tmp_path.glob(".g.h5*"))
    done = _ocnn("export", "hloc", tmp_path / "missing" / "g.h5", "--map", map_path)
    assert done.exit_code == 2 and "no such directory" in done.stderr


def test_export_pairs_first_pair_of_each_query_is_ocnn_querys_best(tmp_path, built):
    map_path, queries = built
    (queries / "broken.png").write_bytes(b"not an image")
    out = tmp_path / "pairs-ocnn.txt"
    done = _ocnn("export", "pairs", out, "--map", map_path, "--queries", queries, "--top-k", "3")
    assert done.exit_code == 3, done.output  # broken.png skipped, the rest written
    assert "skipped:" in done.stderr and "broken.png" in done.stderr
    pairs: dict[str, list[str]] = {}
    for line in out.read_text().splitlines():
        q, r = line.split()  # hloc/utils/parsers.py parse_retrieval
        pairs.setdefault(q, []).append(r)
    assert sorted(pairs) == ["same6.png", "turned.png"]
    assert all(len(r) == 3 and len(set(r)) == 3 for r in pairs.values())
    answered = _ocnn("query", queries / "turned.png", queries / "same6.png", "--map", map_path,
                     "--json", "--top-k", "3")
    assert answered.exit_code == 0, answered.output
    for answer in map(json.loads, answered.stdout.splitlines()):
        name = Path(answer["query"]).name
        assert pairs[name][0] == answer["exemplar"]
        assert pairs[name] == [m["exemplar"] for m in answer["top"]]
    assert pairs["turned.png"][0] == "p3.png"


def test_prefixes_name_images_as_hloc_does_by_their_path_in_its_image_folder(tmp_path, built):
    map_path, queries = built
    out, pairs = tmp_path / "g.h5", tmp_path / "pairs.txt"
    prefixes = ["--map-prefix", "db/", "--query-prefix", "query/"]
    done = _ocnn("export", "hloc", out, "--map", map_path, "--queries", queries, *prefixes)
    assert done.exit_code == 0, done.output
    assert _list_h5_names(out) == sorted([f"db/p{i}.png" for i in range(8)]
                                         + ["query/same6.png", "query/turned.png"])
    done = _ocnn("export", "pairs", pairs, "--map", map_path, "--queries", queries, *prefixes)
    assert done.exit_code == 0, done.output
    before = pairs.read_text()
    assert "query/turned.png db/p3.png" in before.splitlines()
    done = _ocnn("export", "pairs", pairs, "--map", map_path, "--queries", queries,
                 "--query-prefix", "my queries/")
    assert done.exit_code == 2 and "without spaces" in done.stderr
    assert pairs.read_text() == before  # left as it was
