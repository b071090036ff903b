"""The "not in the map" rule (models/openset.py) and its precision-recall benchmark."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from ocnn_cli.models.openset import (
    OpenSetError,
    OpenSetRule,
    decide,
    fit_logistic,
    match_features,
    metres_limit,
    threshold_for_precision,
)
from typer.testing import CliRunner

from ocnn_cli.lab.bench.precision_recall import (
    OpenSetScores,
    average_precision,
    operating_point,
    paired_bootstrap,
    pr_curve,
    recall_at_precision,
)

CALIBRATION = {"feature": [0.2, 0.4, 0.6], "metres": [0.2, 1.0, 2.0]}


# --- precision-recall on hand-made scores -------------------------------------------------


def test_curve_of_hand_made_scores():
    # Ranked: right, wrong (in map), right, not in map; 3 queries have a place in the map.
    score = np.array([4.0, 3.0, 2.0, 1.0])
    correct = np.array([True, False, True, False])
    in_map = np.array([True, True, True, False])
    curve = pr_curve(score, correct, in_map)
    np.testing.assert_allclose(curve.precision, [1, 1 / 2, 2 / 3, 1 / 2])
    np.testing.assert_allclose(curve.recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert average_precision(curve) == pytest.approx(1 / 3 + (1 / 3) * (2 / 3))
    assert recall_at_precision(curve, 1.0) == pytest.approx(1 / 3)
    assert recall_at_precision(curve, 0.6) == pytest.approx(2 / 3)


def test_tied_scores_are_accepted_together():
    curve = pr_curve(np.array([2.0, 2.0, 1.0]), np.array([True, False, True]),
                     np.ones(3, bool))
    np.testing.assert_allclose(curve.precision, [0.5, 2 / 3])
    assert recall_at_precision(curve, 1.0) == 0.0  # no threshold keeps only the right one


def test_perfect_separation_and_weights():
    score = np.arange(6.0)[::-1]
    correct = np.array([True, True, True, False, False, False])
    curve = pr_curve(score, correct, correct)
    assert average_precision(curve) == pytest.approx(1.0)
    assert recall_at_precision(curve, 1.0) == pytest.approx(1.0)
    # Counting the first query twice is the same as listing it twice.
    weighted = pr_curve(score, correct, correct, weight=np.array([2.0, 1, 1, 1, 1, 1]))
    listed = pr_curve(np.r_[5.0, score], np.r_[True, correct], np.r_[True, correct])
    np.testing.assert_allclose(weighted.recall, listed.recall)


def test_operating_point():
    point = operating_point(np.array([True, True, False, False]),
                            np.array([True, False, True, False]),
                            np.array([True, True, True, False]))
    assert point == {"precision": 0.5, "recall": pytest.approx(1 / 3), "accepted": 0.5}


def _scores(name, score, correct, in_map):
    n = len(score)
    return OpenSetScores(name, "s", np.asarray(score, float), np.asarray(correct),
                         np.asarray(in_map), np.arange(n), np.arange(n) % 2, np.zeros(n, int),
                         np.ones(n, bool))


def test_paired_bootstrap_sees_a_real_difference_and_none_between_equals():
    rng = np.random.default_rng(1)
    correct = rng.random(400) < 0.6
    good = _scores("good", correct + 0.1 * rng.random(400), correct, np.ones(400, bool))
    noisy = _scores("noisy", correct + 2.0 * rng.random(400), correct, np.ones(400, bool))

    def stat(curve):
        return recall_at_precision(curve, 0.99)

    diff, low, high = paired_bootstrap(good, noisy, stat, good.score, noisy.score, 200)
    assert diff > 0.2 and low > 0
    same, low, high = paired_bootstrap(good, good, stat, good.score, good.score, 50)
    assert same == low == high == 0


def test_each_rule_is_compared_with_its_own_score():
    from ocnn_cli.lab.bench.precision_recall import _compare, summarize

    rng = np.random.default_rng(2)
    correct = rng.random(300) < 0.6
    s = _scores("ocnn-clcr", correct + 2.0 * rng.random(300), correct, np.ones(300, bool))
    s.confidence = correct + 0.1 * rng.random(300)  # a rule that reads more, and pays
    curves = [(summarize(name, "x", s, score, [], []), s, score)
              for name, score in (("ocnn-clcr", s.score), ("ocnn-clcr rule", s.confidence))]
    _compare(curves, "ocnn-clcr")
    v = curves[1][0].versus_score
    assert v["against"] == "ocnn-clcr (s)" and v["difference"] < -0.2 and v["high"] < 0
    assert curves[0][0].versus_score is None


# --- the rule ------------------------------------------------------------------------------


def test_features_of_hand_made_matches():
    distances = np.array([[0.30, 0.35, 0.50, 0.60]])
    positions = np.array([[[0, 0], [0.5, 0], [3, 0], [0, 0.4]]], float)
    f = match_features(distances, positions, CALIBRATION)
    assert f["distance"][0] == pytest.approx(0.30)
    assert f["margin"][0] == pytest.approx(0.20)  # the first one more than 1 m away: 0.50
    assert f["agreement"][0] == pytest.approx(2 / 3)  # 2 of the next 3 within 1 m
    assert f["metres"][0] == pytest.approx(0.6)
    # None of them far: the last distance stands in.
    near = match_features(distances, np.zeros((1, 4, 2)))
    assert near["margin"][0] == pytest.approx(0.30) and "metres" not in near


def test_logistic_regression_recovers_known_weights():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20000, 2))
    y = rng.random(20000) < 1 / (1 + np.exp(-(2.0 * x[:, 0] - 1.0 * x[:, 1] + 0.5)))
    weights, bias = fit_logistic(x, y, l2=0.0)
    np.testing.assert_allclose(weights, [2.0, -1.0], atol=0.1)
    assert bias == pytest.approx(0.5, abs=0.1)


def test_threshold_for_precision():
    confidence = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    correct = np.array([True, True, True, False, True])
    threshold, precision, recall = threshold_for_precision(confidence, correct, 0.99)
    assert (threshold, precision, recall) == (0.7, 1.0, 0.75)
    threshold, precision, _ = threshold_for_precision(confidence, correct, 0.75)
    assert (threshold, precision) == (0.5, 0.8)


def _rule(threshold=0.5) -> OpenSetRule:
    return OpenSetRule(["distance", "margin"], [0.4, 0.1], [0.1, 0.05], [-2.0, 1.0], 0.0,
                       threshold)


def test_rule_confidence_and_decision():
    rule = _rule()
    close = {"distance": np.array([0.25]), "margin": np.array([0.2])}
    far = {"distance": np.array([0.6]), "margin": np.array([0.0])}
    assert rule.confidence(close)[0] > 0.9 and rule.confidence(far)[0] < 0.1
    assert OpenSetRule.from_json(json.loads(json.dumps(rule.to_json()))) == rule
    with pytest.raises(OpenSetError, match="metres"):
        OpenSetRule(["metres"], [1.0], [1.0], [1.0], 0.0, 0.5).confidence(close)


@pytest.mark.parametrize("change", [{"threshold": 1.5}, {"weights": [1.0]},
                                    {"features": ["distance", "colour"]}, {"format": "x"}])
def test_bad_rules_are_refused(change):
    with pytest.raises(OpenSetError):
        OpenSetRule.from_json({**_rule().to_json(), **change})


def test_card_with_a_bad_rule_is_a_checkpoint_error(tmp_path, tiny_checkpoint):
    from ocnn_cli.models.zoo import CheckpointError, load_card

    for suffix in (".safetensors", ".json"):
        shutil.copy(tiny_checkpoint.with_suffix(suffix), tmp_path / f"t{suffix}")
    card = json.loads((tmp_path / "t.json").read_text())
    assert card["openset"] is None  # a card without a rule
    card["openset"] = {**_rule().to_json(), "threshold": 2.0}
    (tmp_path / "t.json").write_text(json.dumps(card))
    with pytest.raises(CheckpointError, match="threshold"):
        load_card(tmp_path / "t.json")


def test_max_metres_moves_the_decision():
    distances = np.array([0.4, 0.45])  # 1.0 m by the calibration
    xy = np.zeros((2, 2))
    assert decide(None, CALIBRATION, distances, xy, 1.2) == (True, None)
    assert decide(None, CALIBRATION, distances, xy, 0.8) == (False, None)
    assert decide(None, CALIBRATION, distances, xy) == (None, None)  # no rule: no answer
    in_map, confidence = decide(_rule(0.0), CALIBRATION, distances, xy, 0.8)
    assert in_map is False and 0 < confidence < 1  # the limit decides; confidence stays
    assert decide(_rule(0.0), CALIBRATION, distances, None) == (None, None)  # no positions
    assert metres_limit(CALIBRATION, 1.5) == 1.5
    for bad in (0.1, 2.5, float("nan")):
        with pytest.raises(OpenSetError, match="0.20 to 2.00 m"):
            metres_limit(CALIBRATION, bad)
    with pytest.raises(OpenSetError, match="no metres calibration"):
        metres_limit(None, 1.0)


# --- end to end: a map that lacks a room ---------------------------------------------------


def _copy_without_room(src: Path, dst: Path, room: str) -> list[str]:
    dst.mkdir(parents=True)
    with (src / "poses.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    kept = [r for r in rows if r["room"] != room]
    with (dst / "poses.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(kept)
    for r in kept:
        shutil.copy(src / r["name"], dst / r["name"])
    return [r["name"] for r in rows if r["room"] == room]


@pytest.fixture(scope="module")
def split_without_room(tmp_path_factory) -> tuple[Path, Path, list[str], list[str]]:
    """home-11 rendered here (map and 60 queries), its map built without room 0."""
    from ocnn_cli.descriptors import load_embedder
    from ocnn_cli.lab.world.datasets import generate_test_set
    from ocnn_cli.lab.world.protocol import TestSplit
    from ocnn_cli.mapping import build_map

    root = tmp_path_factory.mktemp("split")
    generate_test_set(root / "split", TestSplit(spacing=0.5, queries_per_scene=60, seed=7,
                                                nfov_size=0), ["home-11"])
    scene = root / "split" / "home-11"
    _copy_without_room(scene / "mapping", root / "mapping", "0")
    build_map(root / "mapping", root / "map", load_embedder("ocnn-clcr"))
    with (scene / "localization" / "poses.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    room0 = [scene / "localization" / r["name"] for r in rows if r["room"] == "0"]
    others = [scene / "localization" / r["name"] for r in rows if r["room"] != "0"]
    return root / "map", scene, room0, others


def test_map_missing_a_room_says_so_for_its_queries(split_without_room):
    from ocnn_cli.localize import localize_files

    map_path, _, room0, others = split_without_room
    assert len(room0) >= 5
    answers = list(localize_files(room0 + others, map_path))
    lost = [a.in_map for a in answers[: len(room0)]]
    known = [a.in_map for a in answers[len(room0):]]
    assert sum(v is False for v in lost) > 0.5 * len(lost)  # most of room 0: not in the map
    assert sum(known) > sum(lost)  # and the others more often in it than room 0's
    assert all(0 <= a.confidence <= 1 for a in answers)
    assert all(len(a.top) == 5 for a in answers)  # still listed when rejected


def test_cli_json_and_text_and_max_metres(split_without_room):
    from ocnn_cli.cli import app

    map_path, _, room0, _ = split_without_room
    runner = CliRunner()
    args = ["query", str(room0[0]), "--map", str(map_path)]
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    answer = json.loads(result.output)
    assert set(answer) >= {"in_map", "confidence", "exemplar", "top"}
    text = runner.invoke(app, args).output
    assert ("not in the map" in text) == (answer["in_map"] is False)
    # --max-metres: a limit beyond the answer's metres accepts it, one below rejects it.
    metres = answer["metres"]
    wide = runner.invoke(app, [*args, "--json", "--max-metres", "2.04"])
    tight = runner.invoke(app, [*args, "--json", "--max-metres", "0.22"])
    assert json.loads(wide.output)["in_map"] is (metres <= 2.04)
    assert json.loads(tight.output)["in_map"] is (metres <= 0.22)
    bad = runner.invoke(app, [*args, "--max-metres", "9"])
    assert bad.exit_code == 2 and "outside the calibration's range" in bad.output


# --- the benchmark on a small split -------------------------------------------------------


@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory) -> Path:
    from ocnn_cli.lab.world.datasets import generate_test_set
    from ocnn_cli.lab.world.protocol import TestSplit

    folder = tmp_path_factory.mktemp("two")
    generate_test_set(folder, TestSplit(spacing=0.5, queries_per_scene=20, nfov_size=0,
                                        size=(32, 64)), ["home-11", "home-12"])
    return folder


def test_precision_recall_bench_reports_every_trial(two_scenes, tmp_path):
    from ocnn_cli.lab.bench.precision_recall import load_scenes, make_trials
    from ocnn_cli.lab.bench.run import BenchSettings, run

    report = run("precision-recall", ["pixels", "posenet"], BenchSettings(data=two_scenes))
    payload = report.payload
    assert "posenet" in payload["left_out"]  # no score, and a model per map
    scenes = load_scenes(two_scenes)
    trials = make_trials(scenes)
    rooms = sum(len(set(s.map_room)) for s in scenes)
    assert payload["protocol"]["trials"] == len(trials) == rooms
    assert payload["protocol"]["rows"] == len(trials) * 40  # 20 own + 20 of the other scene
    (pixels,) = payload["methods"]
    assert 0 <= pixels["recall_at"]["100"] <= pixels["recall_at"]["99"] <= 1
    assert 0 < pixels["average_precision"] <= 1 and pixels["rule"] is None
    written = report.write(tmp_path / "out")
    assert (tmp_path / "out" / "precision_recall.png").stat().st_size > 5000
    assert json.loads(written[0].read_text())["methods"][0]["name"] == "pixels"


def test_precision_recall_bench_answers_as_a_map_without_the_room_would(two_scenes, tmp_path):
    """The shipped default, one trial: the bench's map with the left-out room excluded by id
    ranks, scores and decides as a map built without the room's images, asked through the
    Localizer: every ranked exemplar and distance, the rule's features and its confidence."""
    from ocnn_cli.db.store import MapStore
    from ocnn_cli.models.images import load_panorama
    from ocnn_cli.models.openset import TOP_K

    from ocnn_cli.lab.bench.methods import make_method
    from ocnn_cli.lab.bench.precision_recall import embedding_scores, load_scenes, make_trials
    from ocnn_cli.localize import Localizer
    from ocnn_cli.mapping import build_map
    from ocnn_cli.ranking import rank

    scenes = load_scenes(two_scenes)
    trial = make_trials(scenes)[0]
    method = make_method("ocnn-clcr")
    embedder = method.embedder
    scores = embedding_scores(method, scenes, [trial])
    asked = [scenes[s].queries_dir / scenes[s].query_names[q]
             for s, q in zip(trial.asked_scene, trial.asked_query)]
    _copy_without_room(scenes[0].mapping_dir, tmp_path / "reduced", trial.room)
    build_map(tmp_path / "reduced", tmp_path / "reduced-map", embedder)
    with Localizer.open(tmp_path / "reduced-map", embedder) as localizer:
        answers = localizer.query_many(asked, top_k=TOP_K, rerank="none")  # the bench's stage
        two_stage = localizer.query_many(asked, top_k=TOP_K)
    # the second stage reorders, but the rule reads the search's ranking: the same decision
    assert [a.decided_by for a in two_stage] == ["rerank"] * len(asked)
    assert [a.confidence for a in two_stage] == [a.confidence for a in answers]
    assert all(len(a.top) == min(TOP_K, int(trial.keep.sum())) for a in answers)
    np.testing.assert_allclose(-scores.score, [a.best.feature_distance for a in answers],
                               atol=1e-6)
    np.testing.assert_allclose(scores.confidence, [a.confidence for a in answers], atol=1e-6)
    assert scores.accepted.tolist() == [a.in_map for a in answers]
    features = match_features(
        np.array([[m.feature_distance for m in a.top] for a in answers]),
        np.array([[[m.x, m.y] for m in a.top] for a in answers]), embedder.calibration)
    for name, values in scores.features.items():
        np.testing.assert_allclose(values, features[name], atol=1e-6, err_msg=name)
    # The whole ranked list, exemplar by exemplar, through the bench's exclusion by id.
    build_map(scenes[0].mapping_dir, tmp_path / "full-map", embedder)
    z = embedder.embed([load_panorama(p, at_least=embedder.input_size) for p in asked])
    with MapStore.open(tmp_path / "full-map") as store:
        left_out = [r["id"] for r in store.list() if r["room"] == trial.room]
        ranked = rank(store, embedder, z, TOP_K, exclude=left_out)
    for found, answer in zip(ranked, answers):
        assert [r["name"] for r in found.rows] == [m.name for m in answer.top]
        np.testing.assert_allclose(found.distances, [m.feature_distance for m in answer.top],
                                   atol=1e-6)


def test_rule_is_never_fitted_on_evaluation_scenes(two_scenes):
    from ocnn_cli.lab.open_set import fit_card_rule

    with pytest.raises(OpenSetError, match="evaluation scene"):
        fit_card_rule("ocnn-clcr", two_scenes)
    with pytest.raises(OpenSetError, match="evaluation scene"):  # one of several folders
        fit_card_rule("ocnn-clcr", [two_scenes, two_scenes])
    with pytest.raises(OpenSetError, match="pixels"):
        fit_card_rule("pixels", two_scenes)


def test_fitted_rule_reaches_its_precision_on_its_own_answers():
    from ocnn_cli.models.openset import fit_rule

    rng = np.random.default_rng(2)
    distance = rng.uniform(0.1, 1.0, 5000)
    right = rng.random(5000) < 1 / (1 + np.exp(12 * (distance - 0.5)))
    in_map = right | (rng.random(5000) < 0.5)
    rule = fit_rule({"distance": distance}, right, in_map, ["distance"], 0.99)
    accepted = rule.in_map(rule.confidence({"distance": distance}))
    assert (accepted & right).sum() / accepted.sum() >= 0.99
    assert rule.weights[0] < 0  # farther: less sure
    assert rule.fitted["recall"] == pytest.approx((accepted & right).sum() / in_map.sum())
