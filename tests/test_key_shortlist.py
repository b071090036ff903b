"""The store's roll-key shortlist (db/key_index.py): its answers equal an exhaustive search's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import small_split
from ocnn_cli.db import key_index
from ocnn_cli.db.hits import rescore
from ocnn_cli.db.roll_key import roll_key, shortlist_depth
from ocnn_cli.db.store import MapStore
from ocnn_cli.models.images import load_panorama
from ocnn_cli.models.openset import TOP_K, decide
from ocnn_cli.models.poses import read_poses
from ocnn_cli.models.rolls import roll_branches

from ocnn_cli.descriptors import load_embedder

W, D = 20, 8
META = {"model": "test", "model_sha256": "0" * 64, "variant": "CLCR", "w": W, "d": D}


def unit(z: np.ndarray) -> np.ndarray:
    return (z / np.linalg.norm(z, axis=(-2, -1), keepdims=True)).astype(np.float32)


def look_alike(z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``z`` (w, d) with the phases of its DFT along the roll axis scrambled: the same roll key,
    another descriptor (far from z at every roll)."""
    spectrum = np.fft.rfft(z.astype(np.float64), axis=0)
    phases = np.exp(2j * np.pi * rng.random(spectrum.shape))
    phases[0] = phases[-1] = rng.choice([-1.0, 1.0], size=spectrum.shape[1])  # stay real
    return np.fft.irfft(spectrum * phases, n=len(z), axis=0).astype(np.float32)


def exhaustive(store: MapStore, rolls: np.ndarray, k: int) -> list[int]:
    ids, vectors = store.vectors()
    return [h.id for h in rescore(rolls, ids, vectors, k)]


def test_look_alike_keys_ahead_of_the_nearest_exemplar_stay_in_the_shortlist(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ten exemplars share the query's key exactly but are far at every roll; the nearest
    exemplar ranks 11th by key. A shortlist of one answers a look-alike; the store's depth
    answers the nearest exemplar, as the exhaustive search does (in a map larger than that
    depth, the others random: their keys say nothing, so only the best is compared)."""
    rng = np.random.default_rng(0)
    query = unit(rng.normal(size=(W, D)))
    nearest = unit(np.roll(query, 3, axis=0) + 0.03 * rng.normal(size=(W, D)))
    decoys = [unit(look_alike(query, rng)) for _ in range(10)]
    others = list(unit(rng.normal(size=(2 * shortlist_depth(TOP_K), W, D))))
    z = np.stack([*decoys, nearest, *others])
    np.testing.assert_allclose(roll_key(z[:10]), roll_key(query)[None].repeat(10, 0), atol=1e-5)
    with MapStore.create(tmp_path / "map", META, W * D) as store:
        store.add([{"name": f"e{i}"} for i in range(len(z))], z.reshape(len(z), -1))
        rolls = roll_branches(query[None])[0]
        assert exhaustive(store, rolls, TOP_K)[0] == 10
        assert store.search(rolls, TOP_K)[0].id == 10
        monkeypatch.setattr(key_index, "shortlist_depth", lambda k, size=0: 1)
        assert store.search(rolls, TOP_K)[0].id in range(10)  # a look-alike: too shallow
        # Left-out exemplars are left out of the key search itself (FAISS's selector):
        # without the look-alikes, the nearest exemplar is the key's first.
        assert [h.id for h in store.search(rolls, TOP_K, exclude=range(10))] == [10]


def test_the_shortlist_grows_with_the_map(tmp_path: Path) -> None:
    """More look-alikes than the smallest shortlist (256 at k = 32): a large map shortlists
    a share of itself, so the nearest exemplar is still found (a fixed depth missed it)."""
    rng = np.random.default_rng(1)
    query = unit(rng.normal(size=(W, D)))
    nearest = unit(np.roll(query, 5, axis=0) + 0.03 * rng.normal(size=(W, D)))
    decoys = [unit(look_alike(query, rng)) for _ in range(300)]
    others = list(unit(rng.normal(size=(1600, W, D))))
    z = np.stack([*decoys, nearest, *others])
    assert shortlist_depth(TOP_K) < 301 <= shortlist_depth(TOP_K, len(z))
    with MapStore.create(tmp_path / "map", META, W * D) as store:
        store.add([{"name": f"e{i}"} for i in range(len(z))], z.reshape(len(z), -1))
        rolls = roll_branches(query[None])[0]
        assert exhaustive(store, rolls, TOP_K)[0] == 300
        assert store.search(rolls, TOP_K)[0].id == 300


def test_queries_that_are_not_rolls_are_searched_at_every_row(tmp_path: Path) -> None:
    """Rows that are not one descriptor's rolls have no key: every row is searched."""
    rng = np.random.default_rng(1)
    z = unit(rng.normal(size=(300, W, D)))
    rows = unit(rng.normal(size=(W, W, D))).reshape(W, -1)
    assert not key_index.are_rolls(rows[None], W)
    assert key_index.are_rolls(roll_branches(z[:2]), W)
    with MapStore.create(tmp_path / "map", META, W * D) as store:
        store.add([{"name": f"e{i}"} for i in range(len(z))], z.reshape(len(z), -1))
        assert [h.id for h in store.search(rows, 10)] == exhaustive(store, rows, 10)


@pytest.fixture(scope="module")
def dense_home(tmp_path_factory) -> Path:
    """home-11 mapped every 0.1 m (64x128), 8 queries a room in both conditions."""
    return small_split(tmp_path_factory, "dense", spacing=0.1, queries_per_room=8,
                       rearranged=True) / "home-11"


def test_answers_on_real_descriptors_equal_the_exhaustive_search(
    dense_home: Path, tmp_path: Path
) -> None:
    """The shipped model on a dense map larger than the shortlist: every query's answer (its
    best exemplar, the top 5 listed, in_map and confidence from the 32 rows the rule reads)
    is the exhaustive search's."""
    embedder = load_embedder("ocnn-clcr")
    poses = read_poses(dense_home / "mapping" / "poses.csv")
    z = embedder.embed([load_panorama(dense_home / "mapping" / n) for n in poses])
    assert len(z) > shortlist_depth(TOP_K, len(z))
    queries = [load_panorama(folder / n) for folder in
               (dense_home / "localization", dense_home / "localization-rearranged")
               for n in read_poses(folder / "poses.csv")]
    xy = np.array([[p.x, p.y] for p in poses.values()])
    meta = {**META, "w": embedder.w, "d": embedder.d}

    def answer(hits: list) -> tuple:
        ids = [h.id for h in hits]
        distances = np.array([h.distance for h in hits])
        return (list(zip(ids[:5], distances[:5], strict=True)),
                decide(embedder.openset, embedder.calibration, distances, xy[ids]))

    with MapStore.create(tmp_path / "map", meta, embedder.dim) as store:
        store.add([{"name": n} for n in poses], z.reshape(len(z), -1))
        ids, vectors = store.vectors()
        rolls = roll_branches(embedder.embed(queries))
        for query, hits in zip(rolls, store.search_batch(rolls, TOP_K), strict=True):
            assert answer(hits) == answer(rescore(query, ids, vectors, TOP_K))


def test_rescoring_narrowed_in_float32_ranks_as_float64_does() -> None:
    """Candidates tied to within float32's rounding (and exact copies): narrowing them in
    float32 first keeps every one of the k best, in float64's order."""
    rng = np.random.default_rng(2)
    base = unit(rng.normal(size=(W, D)))
    near = base[None] + 1e-4 * rng.normal(size=(300, W, D))
    near[::7] = base  # exact copies: ties broken by id
    vectors = np.concatenate([near, unit(rng.normal(size=(300, W, D)))]).reshape(600, -1)
    ids = rng.permutation(600)
    rolls = roll_branches(np.roll(base, 4, axis=0)[None])[0]
    for k in (1, 5, 32):
        everything = rescore(rolls, ids, vectors, len(ids))[:k]  # too few to narrow
        narrowed = rescore(rolls, ids, vectors, k)
        assert [(h.id, h.distance, h.best_roll) for h in narrowed] == \
            [(h.id, h.distance, h.best_roll) for h in everything]
