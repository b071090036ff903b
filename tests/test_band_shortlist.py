"""The store's roll-band shortlist (db/band_index.py): its answers equal an exhaustive search's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import small_split
from ocnn_cli.db import band_index
from ocnn_cli.db.hits import rescore
from ocnn_cli.db.roll_band import band_frequencies, merge_rolls, roll_band, shortlist_sizes
from ocnn_cli.db.store import MapStore
from ocnn_cli.models.images import load_panorama
from ocnn_cli.models.openset import TOP_K, decide
from ocnn_cli.models.poses import read_poses
from ocnn_cli.models.rolls import roll_branches

from ocnn_cli.descriptors import load_embedder

W, D = 20, 160  # the default model's shape: its band keeps 6 of 11 frequencies
META = {"model": "test", "model_sha256": "0" * 64, "variant": "CLCR", "w": W, "d": D}


def unit(z: np.ndarray) -> np.ndarray:
    return (z / np.linalg.norm(z, axis=(-2, -1), keepdims=True)).astype(np.float32)


def high_frequencies(rng: np.random.Generator) -> np.ndarray:
    """(w, d) made of the frequencies the band drops alone: invisible to it."""
    spectrum = rng.normal(size=(W // 2 + 1, D)) + 1j * rng.normal(size=(W // 2 + 1, D))
    spectrum[: band_frequencies(W, D)] = 0
    return np.fft.irfft(spectrum, n=W, axis=0).astype(np.float32)


def exhaustive(store: MapStore, rolls: np.ndarray, k: int) -> list[int]:
    ids, vectors = store.vectors()
    return [h.id for h in rescore(rolls, ids, vectors, k)]


def test_merging_keeps_each_exemplar_once_at_its_nearest_roll() -> None:
    distances = np.array([[0.5, 0.9, 2.0], [0.1, 0.7, 0.8]])
    labels = np.array([[4, 7, 1], [7, 9, -1]])
    assert merge_rolls(distances, labels, 10).tolist() == [7, 4, 9, 1]
    assert merge_rolls(distances, labels, 2).tolist() == [7, 4]


def test_look_alike_bands_ahead_of_the_nearest_exemplar_stay_in_the_shortlist(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Five exemplars share the query's band at one heading exactly but differ in the
    frequencies it drops, so they are far; the nearest exemplar ranks 6th there. A shortlist
    of one answers a look-alike; the store's depths answer the nearest exemplar, as the
    exhaustive search does (the others random)."""
    rng = np.random.default_rng(0)
    place = rng.normal(size=(W, D)).astype(np.float32)
    place -= np.fft.irfft(np.fft.rfft(place, axis=0) * (np.arange(W // 2 + 1) >=
                          band_frequencies(W, D))[:, None], n=W, axis=0).astype(np.float32)
    nearest = place + 0.05 * rng.normal(size=(W, D)).astype(np.float32)
    decoys = [place + 3 * high_frequencies(rng) for _ in range(5)]
    others = list(rng.normal(size=(200, W, D)).astype(np.float32))
    z = np.stack([*decoys, nearest, *others])
    frequencies = band_frequencies(W, D)
    np.testing.assert_allclose(roll_band(z[:5], frequencies),
                               roll_band(place, frequencies)[None].repeat(5, 0), atol=1e-4)
    query = np.roll(place, -3, axis=0)  # the camera turned by 3 columns
    rolls = roll_branches(query[None])[0]
    with MapStore.create(tmp_path / "map", META, W * D) as store:
        store.add([{"name": f"e{i}"} for i in range(len(z))], z.reshape(len(z), -1))
        assert exhaustive(store, rolls, 1) == [5]
        best = store.search(rolls, 1)[0]
        assert best.id == 5 and best.best_roll == W - 3
        monkeypatch.setattr(band_index, "shortlist_sizes", lambda k: (1, 1))
        assert store.search(rolls, 1)[0].id in range(5)  # a look-alike: too shallow
        # Left-out exemplars are left out of the band search itself (masked before each roll's
        # nearest are taken):
        # without the look-alikes, the nearest exemplar is the band's first.
        assert [h.id for h in store.search(rolls, 1, exclude=range(5))] == [5]


def test_queries_that_are_not_rolls_are_shortlisted_row_by_row(tmp_path: Path) -> None:
    """The band bounds the distance to any row, not only to a descriptor's rolls: rows that
    are each another exemplar turned and perturbed (a query of R rows that are not one
    descriptor's rolls) get the exhaustive top 10. The map varies slowly with heading, as
    real descriptors do, plus white noise that the band drops half of."""
    rng = np.random.default_rng(1)
    smooth = np.fft.irfft(np.fft.rfft(rng.normal(size=(300, W, D)), axis=1)
                          * (np.arange(W // 2 + 1) < 4)[:, None], n=W, axis=1)
    z = unit(smooth + 0.1 * rng.normal(size=(300, W, D)))
    rows = np.roll(z[:W], 2, axis=1) + 0.02 * rng.normal(size=(W, W, D))
    rows = rows.reshape(W, -1).astype(np.float32)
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
    assert len(z) > shortlist_sizes(TOP_K)[1]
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
    base = unit(rng.normal(size=(W, 8)))
    near = base[None] + 1e-4 * rng.normal(size=(300, W, 8))
    near[::7] = base  # exact copies: ties broken by id
    vectors = np.concatenate([near, unit(rng.normal(size=(300, W, 8)))]).reshape(600, -1)
    ids = rng.permutation(600)
    rolls = roll_branches(np.roll(base, 4, axis=0)[None])[0]
    for k in (1, 5, 32):
        everything = rescore(rolls, ids, vectors, len(ids))[:k]  # too few to narrow
        narrowed = rescore(rolls, ids, vectors, k)
        assert [(h.id, h.distance, h.best_roll) for h in narrowed] == \
            [(h.id, h.distance, h.best_roll) for h in everything]


def test_bands_grown_one_add_at_a_time_and_pruned_shortlist_as_if_built_at_once() -> None:
    """Adds of one (the service's) grow the block-major arrays, removals compact
    them: the shortlist is that of the bands of the rows left, built in one go; left-out
    ids are never listed."""
    rng = np.random.default_rng(2)
    z = unit(rng.normal(size=(150, W, D))).reshape(150, -1)
    grown = band_index.BandIndex(W, W * D)
    for i in range(150):
        grown.add(np.array([i]), z[i : i + 1])
    grown.remove(np.arange(0, 150, 3))
    left = np.setdiff1d(np.arange(150), np.arange(0, 150, 3))
    built = band_index.BandIndex.of(left, z[left], W)
    queries = roll_branches(np.roll(z[[1, 5]].reshape(2, W, D), 4, axis=1))
    none = np.empty(0, np.int64)
    np.testing.assert_array_equal(grown.shortlist(queries, 10, 50, none),
                                  built.shortlist(queries, 10, 50, none))
    assert grown.shortlist(queries, 10, 50, none)[:, 0].tolist() == [1, 5]
    excluded = grown.shortlist(queries, 10, 50, np.array([1, 5]))
    assert not np.isin(excluded, [1, 5]).any() and (excluded >= 0).all()
