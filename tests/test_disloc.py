"""DisLoc baseline: Hamming embedding, retrieval, burstiness, places, mode, bench method."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import cv2
import faiss
import numpy as np
import pytest
from ocnn_cli.models.disloc import (
    BITS,
    DislocIndex,
    DislocSettings,
    Vocabulary,
    cluster_places,
    learn_vocabulary,
    mode_vote,
    popcount,
    random_projection,
    root_sift,
    sift_descriptors,
)

from ocnn_cli.lab.bench.disloc_method import VOCABULARY, DislocMethod
from ocnn_cli.lab.world.render import render_nfov, render_panoramas
from ocnn_cli.lab.world.scenes import load_scene

cv2.setNumThreads(1)
faiss.omp_set_num_threads(1)


@pytest.fixture(scope="module")
def rendered() -> tuple[np.ndarray, list[list[np.ndarray]]]:
    """One pose per room of home-11: positions (R, 2) and each pose's four views' SIFT."""
    scene = load_scene("home-11")
    rng = np.random.default_rng(0)
    xy = np.concatenate([scene.sample_free(rng, 1, room=r.index) for r in scene.rooms])
    poses = np.c_[xy, rng.uniform(0, 360, len(xy))]
    views = render_nfov(scene, poses, size=128)
    return xy, [[sift_descriptors(v) for v in four] for four in views]


@pytest.fixture(scope="module")
def shipped() -> Vocabulary:
    return Vocabulary.load(VOCABULARY)


def test_hamming_embedding_balanced_bits_and_zero_self_distance(rendered):
    descriptors = np.concatenate([d for four in rendered[1] for d in four])
    vocab = learn_vocabulary(descriptors, words=8, iterations=5)
    words = vocab.assign(descriptors)
    sigs = vocab.embed(descriptors, words)
    np.testing.assert_array_equal(popcount(sigs ^ vocab.embed(descriptors, words)), 0)
    assert 0.4 <= popcount(sigs).mean() / BITS <= 0.6


def test_shipped_vocabulary(shipped, rendered):
    assert shipped.centroids.shape == (4096, 128) and shipped.medians.shape == (4096, BITS)
    np.testing.assert_allclose(shipped.projection @ shipped.projection.T, np.eye(BITS),
                               atol=1e-5)
    descriptors = np.concatenate([d for four in rendered[1] for d in four])
    sigs = shipped.embed(descriptors, shipped.assign(descriptors))
    assert 0.4 <= popcount(sigs).mean() / BITS <= 0.6  # unseen scene, still balanced


def test_vocabulary_round_trip_without_pickle(tmp_path, rendered):
    descriptors = np.concatenate([d for four in rendered[1] for d in four])
    vocab = learn_vocabulary(descriptors, words=8, iterations=2, info={"test": 1})
    vocab.save(tmp_path / "v.npz")
    again = Vocabulary.load(tmp_path / "v.npz")
    np.testing.assert_allclose(again.centroids, vocab.centroids, atol=1e-3)  # float16
    np.testing.assert_array_equal(again.projection, vocab.projection)
    assert (again.assign(descriptors) == vocab.assign(descriptors)).mean() > 0.99
    assert again.info == '{"test": 1}'
    np.savez(tmp_path / "bad.npz", centroids=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ValueError):
        Vocabulary.load(tmp_path / "bad.npz")


def test_retrieves_each_exemplar_from_its_own_views(shipped, rendered):
    xy, views = rendered
    index = DislocIndex(shipped, [np.concatenate(four) for four in views], xy)
    assert [index.locate(four) for four in views] == list(range(len(views)))


def _hand_index(exemplars: list[list[int]], settings: DislocSettings,
                xs: list[float] | None = None) -> tuple:
    """Three words, each descriptor one of three fixed vectors; exemplars at x = xs (default
    10 m apart) on a line."""
    protos = np.eye(3, 128, dtype=np.float32)
    vocab = Vocabulary(protos, random_projection(0), np.zeros((3, BITS), np.float32))
    descs = [protos[np.asarray(e)] for e in exemplars]
    x = 10.0 * np.arange(len(exemplars)) if xs is None else np.asarray(xs)
    return DislocIndex(vocab, descs, np.c_[x, np.zeros(len(x))], settings), protos


def test_burstiness_lowers_a_repeated_feature():
    # exemplar 0: feature f nine times; 1: f once and g; 2: g (so f's idf is log(3/2) > 0)
    on, protos = _hand_index([[0] * 9, [0, 1], [1]], DislocSettings(burstiness=True))
    off, _ = _hand_index([[0] * 9, [0, 1], [1]], DislocSettings(burstiness=False))
    f = protos[[0]]
    # query side: f matches exemplar 0 nine times -> divided by sqrt(9)
    assert on.retrieve(f)[1][0] == pytest.approx(off.retrieve(f)[1][0] / 3)
    # database side: four query copies of f match exemplar 1's single f -> by sqrt(4)
    assert on.retrieve(f[[0] * 4])[1][1] == pytest.approx(off.retrieve(f[[0] * 4])[1][1] / 2)
    # a feature seen at one place only still scores fully on both sides
    assert on.retrieve(protos[[1]])[1][2] == pytest.approx(off.retrieve(protos[[1]])[1][2])


def _brute_force_scores(index: DislocIndex, query: np.ndarray) -> np.ndarray:
    """First-stage scores by the module docstring's formula, one pair at a time."""
    s = index.settings
    view = index.vocabulary.quantize(query)
    word_of = np.repeat(np.arange(index.vocabulary.size), np.diff(index.offsets))
    pairs = []  # (q, j, h) within the Hamming threshold
    for q, (w, sig) in enumerate(zip(view.words, view.signatures)):
        for j in range(index.offsets[w], index.offsets[w + 1]):
            h = int(popcount(np.array([sig ^ index.signature[j]]))[0])
            if h <= s.hamming_threshold:
                pairs.append((q, j, h))
    total = np.zeros(index.count)
    for q, j, h in pairs:
        d = int(index.delta[j])
        m = (index.idf2[word_of[j]] * np.exp(-h**2 / s.sigma**2)
             * (max(0.0, 1 - h / d) ** 2 if d else 0.0))
        in_e = sum(1 for q2, j2, _ in pairs if q2 == q and index.exemplar[j2] == index.exemplar[j])
        on_j = sum(1 for _, j2, _ in pairs if j2 == j)
        total[index.exemplar[j]] += m / np.sqrt(in_e * on_j)
    return total / (index.norms * np.sqrt(index.idf2[view.words].sum()))


def test_scores_match_the_formula_pair_by_pair():
    # 6 words, 12 exemplars of noisy copies of them (near-duplicates: many matches per
    # query feature and exemplar, and per database feature), 1 m apart so that the
    # distinctiveness radii vary; the query repeats features too.
    rng = np.random.default_rng(3)
    centroids = root_sift(rng.uniform(0, 1, (6, 128)).astype(np.float32))
    # medians off the centroids by about the noise: some bits split a word, some hardly
    medians = centroids @ random_projection(1).T + rng.normal(0, 0.01, (6, BITS))
    vocab = Vocabulary(centroids, random_projection(1), medians.astype(np.float32))

    def noisy(words: np.ndarray) -> np.ndarray:
        return centroids[words] + rng.normal(0, 0.01, (len(words), 128)).astype(np.float32)

    exemplars = [noisy(rng.integers(0, 6, rng.integers(5, 30))) for _ in range(12)]
    settings = replace(DislocSettings(), k_nearest=3, exclude_radius_m=2.5)
    at = np.c_[np.arange(12.0), np.zeros(12)]
    index = DislocIndex(vocab, exemplars, at, settings)
    plain = DislocIndex(vocab, exemplars, at, replace(settings, burstiness=False))
    assert len(set(index.delta.tolist())) > 5
    for query in (noisy(rng.integers(0, 6, 25)), exemplars[4][:10]):
        expected = _brute_force_scores(index, query)
        assert (expected > 0).sum() >= 3
        assert not np.allclose(plain.retrieve(query)[1], expected)  # bursts are divided
        np.testing.assert_allclose(index.retrieve(query)[1], expected, rtol=1e-9, atol=1e-12)


def test_distinctiveness_removes_a_feature_with_twins_elsewhere():
    # f at exemplars 0..11 (all 10 m apart): 11 exact twins elsewhere -> delta 0, no vote
    index, protos = _hand_index([[0, 1]] + [[0]] * 11 + [[1]], DislocSettings())
    assert (index.delta[index.offsets[0]:index.offsets[1]] == 0).all()
    assert (index.retrieve(protos[[0]])[1] == 0).all()
    few = replace(DislocSettings(), k_nearest=20)  # fewer than K confusers: distinctive
    index, protos = _hand_index([[0, 1]] + [[0]] * 11 + [[1]], few)
    assert (index.retrieve(protos[[0]])[1][:12] > 0).all()


def test_geometric_burstiness_prefers_a_place_specific_feature():
    # A (x=0) and D (x=0.5) are one place holding f; B and C, two places, both hold g and h.
    # All words are held by 2 of 4 exemplars (same idf). First stage: B (two matches) beats
    # A; but g and h each match two places, so re-ranked they count half and A wins.
    exemplars, xs = [[0], [1, 2], [1, 2], [0]], [0.0, 10.0, 20.0, 0.5]
    index, protos = _hand_index(exemplars, DislocSettings(), xs)
    np.testing.assert_array_equal(index.places, [0, 1, 2, 0])
    answer, base = index.retrieve(protos)
    assert base[1] > base[0] and answer == 0
    top_only, _ = _hand_index(exemplars, DislocSettings(shortlist=1), xs)
    assert top_only.retrieve(protos)[0] == 1


def test_places_are_greedy_clusters_not_chains():
    path = np.c_[np.arange(7) * 0.5, np.zeros(7)]  # 0 .. 3 m, 0.5 m apart
    np.testing.assert_array_equal(cluster_places(path, 1.0), [0, 0, 0, 1, 1, 1, 2])


def test_mode_vote_majority_then_summed_score_then_lowest_index():
    scores = np.zeros((4, 8))
    scores[:, 5] = 2.0
    scores[:, 3] = 1.0
    assert mode_vote([3, 3, 5, -1], scores) == 3  # majority beats a higher score
    assert mode_vote([3, 5, 3, 5], scores) == 5  # 2-2 tie: higher summed score
    assert mode_vote([3, 5, 7, 6], scores) == 5  # all differ: the same rule
    assert mode_vote([3, 5, -1, -1], np.zeros((4, 8))) == 3  # equal sums: lowest index
    assert mode_vote([-1, -1, -1, -1], scores) == -1


def test_method_localizes_a_folder_against_itself(tmp_path):
    scene = load_scene("home-11")
    rng = np.random.default_rng(1)
    xy = np.concatenate([scene.sample_free(rng, 1, room=r.index) for r in scene.rooms])
    poses = np.c_[xy, rng.uniform(0, 360, len(xy))]
    names = [f"{i:05d}.png" for i in range(len(poses))]
    with (tmp_path / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "x", "y", "yaw_deg"])
        for name, pano, (x, y, yaw) in zip(names, render_panoramas(scene, poses), poses):
            assert cv2.imwrite(str(tmp_path / name), cv2.cvtColor(pano, cv2.COLOR_RGB2BGR))
            writer.writerow([name, x, y, yaw])
    method = DislocMethod()
    result = method.localize(tmp_path, tmp_path)
    assert result.exemplar == names
    assert result.rotation_deg is None and result.feature_distance is None
    assert result.metres is None and len(result.seconds_per_query) == len(names)
    assert method.name == "disloc" and not method.has_rotation and not method.has_distance


def test_train_disloc_vocabulary_command_writes_a_loadable_vocabulary(tmp_path):
    """`ocnn train disloc-vocabulary`, turned down: 8 words from one pose a training scene."""
    from ocnn_cli.models.disloc import Vocabulary
    from typer.testing import CliRunner

    from ocnn_cli.cli import app

    out = tmp_path / "vocab.npz"
    result = CliRunner().invoke(app, ["train", "disloc-vocabulary", "--out", str(out),
                                      "--words", "8", "--poses-per-scene", "1", "--nfov-size",
                                      "64", "--kmeans-sample", "500", "--iterations", "2"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["descriptors"] > 8 and summary["settings"]["words"] == 8
    vocab = Vocabulary.load(out)
    assert vocab.size == 8 and len(set(vocab.assign(vocab.centroids.astype(np.float32)))) == 8
