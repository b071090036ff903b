"""The second stage (ocnn_cli/rerank.py, ocnn_cli/ranking.py): the fine re-rank, its store,
old maps, and the faces' `rerank` parameter."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
from conftest import photo_panorama, write_rgb
from ocnn_cli.db.store import MapError, MapStore
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.descriptors import Embedder
from ocnn_cli.ranking import OLD_MAP, RERANKED, SEARCH, rank, rerank_depth
from ocnn_cli.rerank import (
    RERANK,
    RerankError,
    encode,
    fine_roll_distances,
    fine_similarities,
)

W, D, V = 8, 4, 6  # descriptor columns and values a column; fine values a column
runner = CliRunner()


class _Arrays(Embedder):
    """An embedder of given arrays: what rank() reads of one (roll, fine_shape)."""

    @property
    def fine_shape(self) -> tuple[int, int]:
        return (W, V)


def _embedder() -> _Arrays:
    return _Arrays(name="arrays", sha256="0" * 64, w=W, d=D, roll=True, input_size=(4, 8))


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x)).astype(np.float32)


def _store(tmp_path, z: np.ndarray, fine: np.ndarray, xs) -> MapStore:
    store = MapStore.create(tmp_path / "map", {"model": "arrays", "w": W}, W * D,
                            fine_dim=W * V)
    store.add([{"name": f"e{i}", "x": float(x), "y": 0.0} for i, x in enumerate(xs)],
              z.reshape(len(z), -1), encode(fine))
    return store


def test_the_fine_stage_picks_the_exemplar_that_the_pooled_descriptors_miss(tmp_path):
    rng = np.random.default_rng(0)
    z_query = _unit(rng.normal(size=(W, D)))
    # e0's pooled descriptor is a hair closer to the query than e1's (the search answers
    # e0); only e1's fine map is the query's own, turned by 3 columns.
    z = np.stack([_unit(z_query + 0.01 * rng.normal(size=(W, D))),
                  _unit(z_query + 0.02 * rng.normal(size=(W, D)))])
    fine_query = _unit(rng.normal(size=(W, V)))
    fine = np.stack([_unit(rng.normal(size=(W, V))), np.roll(fine_query, -3, axis=0)])
    with _store(tmp_path, z, fine, [0.0, 0.1]) as store:
        single = rank(store, _embedder(), z_query[None], 2)[0]
        two = rank(store, _embedder(), z_query[None], 2, fine=fine_query[None], depth=2)[0]
    assert [h.id for h in single.hits] == [0, 1] and single.decided_by == SEARCH
    assert [h.id for h in two.hits] == [1, 0] and two.decided_by == RERANKED
    # the rule reads the search's own ranking, which the re-rank leaves as it was
    assert np.array_equal(two.decision_inputs()[0], single.decision_inputs()[0])
    # e1's column c is the query's column c + 3: roll 3 (the query turned left by 3 bins)
    assert np.argmin(two.fine_rolls[1]) == 3 and two.fine_rolls[1].min() < 0.02  # int8 codes


def test_fine_similarities_are_the_rolled_inner_products_and_tolerate_one_column():
    rng = np.random.default_rng(1)
    query = _unit(rng.normal(size=(W, V)))
    candidates = np.stack([_unit(rng.normal(size=(W, V))) for _ in range(3)])
    expected = np.array([[np.sum(np.roll(query, -k, axis=0) * c) for k in range(W)]
                         for c in candidates])
    assert np.allclose(fine_similarities(query, candidates), expected, atol=1e-6)
    # a map whose every other column is shifted by one (parallax) is a worse match at no
    # tolerance, and the same match as its own at a tolerance of one column (columns of one
    # norm, as the cells of models/fine.py are)
    query /= np.linalg.norm(query, axis=1, keepdims=True) * np.sqrt(W)
    shifted = query.copy()
    shifted[::2] = np.roll(query, 1, axis=0)[::2]
    assert fine_roll_distances(query, shifted[None])[0, 0] > 0.5
    assert fine_roll_distances(query, shifted[None], tolerance=1)[0, 0] < 1e-3


def test_rerank_values_and_their_errors():
    embedder = _embedder()
    assert rerank_depth(embedder, "auto") == RERANK.depth
    assert rerank_depth(embedder, "none") == 0
    assert rerank_depth(embedder, "7") == rerank_depth(embedder, 7) == 7
    for bad in ("deep", 0, 33, True, 2.5):
        with pytest.raises(RerankError, match="--rerank must be auto, none or a depth"):
            rerank_depth(embedder, bad, "--rerank")


def test_fine_descriptors_go_with_their_exemplar_and_verify_checks_them(tmp_path):
    rng = np.random.default_rng(2)
    z = np.stack([_unit(rng.normal(size=(W, D))) for _ in range(3)])
    fine = np.stack([_unit(rng.normal(size=(W, V))) for _ in range(3)])
    store = _store(tmp_path, z, fine, [0, 1, 2])
    assert np.array_equal(store.fine([2, 0]), encode(fine[[2, 0]]))
    # the codes keep the maps: their cosine with the float map is 1 within 1e-4
    assert np.allclose(fine_similarities(fine[2], store.fine([2]).reshape(1, W, V)).max(),
                       1.0, atol=1e-4)
    with pytest.raises(MapError, match=r"fine descriptors are none, expected int8 \(1, 48\)"):
        store.add([{"name": "e9"}], z[:1].reshape(1, -1))
    store.remove(["e1"])
    assert store.verify() == []
    db = sqlite3.connect(tmp_path / "map" / "map.db")
    assert [r[0] for r in db.execute("select id from fine order by id")] == [0, 2]
    db.execute("update fine set data = ? where id = 2", [b"\x00" * 10])
    db.execute("delete from fine where id = 0")
    db.commit()
    db.close()
    problems = store.verify()
    store.close()
    assert any("id 2: fine descriptor has 10 bytes, expected 48" in p for p in problems)
    assert any("1 exemplar(s) without a fine descriptor (ids 0)" in p for p in problems)


@pytest.fixture(scope="module")
def small_map(tmp_path_factory):
    """Four photo panoramas 0.1 m apart, mapped with the shipped default (its ONNX graph)."""
    root = tmp_path_factory.mktemp("rerank")
    panos = root / "panos"
    panos.mkdir()
    rows = ["name,x,y"]
    for i in range(4):
        write_rgb(panos / f"p{i}.png", photo_panorama(i, (80, 160)))
        rows.append(f"p{i}.png,{0.1 * i:.1f},0")
    (panos / "poses.csv").write_text("\n".join(rows) + "\n")
    result = runner.invoke(app, ["map", "build", str(panos), "--map", str(root / "map"), "-q"])
    assert result.exit_code == 0, result.output
    return root


def _json(*args: str) -> dict:
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_rotation_is_refined_on_a_turned_panorama(small_map, tmp_path):
    from ocnn_cli import Localizer

    # p1 turned by 37 of its 160 columns (83.25 degrees): between two 18-degree bins
    turned = np.roll(photo_panorama(1, (80, 160)), -37, axis=1)  # column c shows p1's c + 37
    with Localizer.open(small_map / "map") as localizer:
        coarse = localizer.query(turned, rerank="none")
        fine = localizer.query(turned)
    assert coarse.best.name == fine.best.name == "p1.png"
    assert fine.decided_by == "rerank" and coarse.decided_by == "search"
    truth = 360 - 37 / 160 * 360  # yaw_exemplar - yaw_query
    assert abs(fine.best.rotation_deg - truth) < 2.0
    assert abs(coarse.best.rotation_deg - truth) < 2.0


def test_an_old_map_answers_single_stage_with_a_note_and_a_rebuild_re_embeds(small_map,
                                                                           tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(small_map / "map", old)
    db = sqlite3.connect(old / "map.db")  # as a map built before fine descriptors were kept
    db.execute("drop table fine")
    db.execute("delete from meta where key = 'fine_dim'")
    db.commit()
    db.close()
    query = str(small_map / "panos" / "p2.png")
    answer = _json("query", query, "--map", str(old))
    assert answer["decided_by"] == "search" and answer["rerank_note"] == OLD_MAP
    assert answer["exemplar"] == "p2.png"
    assert runner.invoke(app, ["map", "verify", "--map", str(old)]).exit_code == 0
    result = runner.invoke(app, ["map", "build", str(small_map / "panos"), "--map", str(old),
                                 "--rebuild", "-q"])
    assert result.exit_code == 0, result.output
    again = _json("query", query, "--map", str(old))
    assert again["decided_by"] == "rerank" and again["rerank_note"] is None


def test_cli_api_and_http_agree_on_rerank(small_map):
    import httpx
    from test_service import running_server

    from ocnn_cli import Localizer

    query = small_map / "panos" / "p3.png"
    with Localizer.open(small_map / "map") as localizer:
        api = {v: localizer.query(query, top_k=3, rerank=v).to_dict() for v in ("none", "auto")}
    with running_server(small_map / "map") as (url, _):
        for value in ("none", "auto"):
            cli = _json("query", str(query), "--map", str(small_map / "map"), "--top-k", "3",
                        "--rerank", value)
            response = httpx.post(f"{url}/v1/query", content=query.read_bytes(),
                                  params={"top_k": 3, "rerank": value, "name": str(query)},
                                  headers={"Content-Type": "image/png"}, timeout=60)
            assert response.status_code == 200, response.text
            assert response.json() == cli == api[value]
        bad = httpx.post(f"{url}/v1/query", content=query.read_bytes(),
                         params={"rerank": "deep"}, headers={"Content-Type": "image/png"},
                         timeout=60)
    assert api["none"]["decided_by"] == "search" and api["auto"]["decided_by"] == "rerank"
    assert bad.status_code == 422
    assert bad.json() == {"error": "rerank must be auto, none or a depth from 1 to 32, not "
                                   "'deep'"}
    result = runner.invoke(app, ["query", str(query), "--map", str(small_map / "map"),
                                 "--rerank", "deep"])
    assert result.exit_code == 2 and "--rerank must be auto, none" in result.output
