"""`ocnn bench` on a small generated evaluation split, through the CLI and the API."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import small_split
from ocnn_cli.models.poses import read_poses
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.lab.bench.intervals import Interval
from ocnn_cli.lab.bench.methods import make_method
from ocnn_cli.lab.bench.metrics import TOLERANCES
from ocnn_cli.lab.bench.recall import Condition, evaluate, scene_dirs
from ocnn_cli.lab.bench.report import ordering
from ocnn_cli.lab.bench.rows import ROWS_FILE, load_recall
from ocnn_cli.lab.bench.run import BenchError, BenchSettings, run
from ocnn_cli.lab.bench.speed import WARM_UP
from ocnn_cli.lab.bench.suite import paper_numbers


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    return small_split(tmp_path_factory, "split", queries_per_scene=30)


def test_pixels_is_scored_against_the_nearest_exemplar_and_beats_chance(split):
    """The scores recomputed from the split's own poses.csv files, by brute force: the true
    place is the map exemplar nearest the query, the error the distance from the answered
    exemplar to it; and pixels beats a random answer by far (a broken embedder would not)."""
    result = evaluate(make_method("pixels"), split)
    ((mapping, queries),) = scene_dirs(split)
    exemplars, asked = read_poses(mapping / "poses.csv"), read_poses(queries / "poses.csv")
    names = list(exemplars)
    xy = np.asarray([[exemplars[n].x, exemplars[n].y] for n in names])
    assert result.query == list(asked) and result.queries == 30
    for k, query in enumerate(result.query):
        gaps = np.hypot(*(xy - [asked[query].x, asked[query].y]).T)
        assert gaps[names.index(result.truth[k])] == pytest.approx(gaps.min())  # ties either
        assert result.distance_m[k] == pytest.approx(gaps.min())
        answered, true = exemplars[result.predicted[k]], exemplars[result.truth[k]]
        assert result.error_m[k] == pytest.approx(np.hypot(answered.x - true.x,
                                                           answered.y - true.y))
    recall = np.asarray(result.recall_tolerance)
    np.testing.assert_allclose(recall, [(result.error_m <= e + 1e-6).mean() for e in TOLERANCES])
    truth_xy = np.asarray([[exemplars[t].x, exemplars[t].y] for t in result.truth])
    within_1m = np.hypot(*(xy[None] - truth_xy[:, None]).transpose(2, 0, 1)) <= 1.0 + 1e-6
    chance = within_1m.mean()  # a uniformly random exemplar's recall at 1 m
    assert recall[-1] > 5 * chance, (recall[-1], chance)
    assert sum(result.recall_distance_counts) == 30  # every query is 0 to 3 m from the path
    assert result.rotation_within_bin is not None and result.metres_within_half_m is None


def test_cli_prints_json_and_writes_figures(split, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["bench", "--metric", "recall-distance", "--methods",
                                      "pixels", "--data", str(split), "--out", str(out),
                                      "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert payload["methods"][0]["name"] == "pixels"
    assert (out / "results.json").exists() and (out / "recall_tolerance.png").exists()
    assert (out / "recall_distance.png").stat().st_size > 1000


def test_unknown_method_and_metric_are_one_line_errors(split):
    runner = CliRunner()
    result = runner.invoke(app, ["bench", "--methods", "nosuch", "--data", str(split)])
    assert result.exit_code == 2 and "unknown method 'nosuch'" in result.stderr
    result = runner.invoke(app, ["bench", "--metric", "speedy", "--data", str(split)])
    assert result.exit_code == 2 and "--metric" in result.stderr


def test_navigation_metric_through_the_cli():
    result = CliRunner().invoke(app, ["bench", "--metric", "navigation", "--methods", "pixels",
                                      "--episodes", "1", "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert payload["methods"][0]["name"] == "pixels"
    assert payload["methods"][0]["episodes"] == 3  # one per evaluation scene


def test_speed_metric_reports_ratios_to_the_reference_method(split):
    result = CliRunner().invoke(app, ["bench", "--metric", "speed", "--methods",
                                      "pixels,ocnn-clcr", "--data", str(split), "--json"])
    assert result.exit_code == 0, result.output
    pixels, ocnn = json.loads(result.stdout)["methods"]
    assert pixels["reference"] == ocnn["reference"] == "ocnn-clcr"  # the first O-CNN, not first
    assert pixels["queries"] == ocnn["queries"] == 30 - WARM_UP
    assert pixels["ratio_to_reference"] == pytest.approx(pixels["median_ms"] / ocnn["median_ms"])
    assert pixels["ratio_to_reference"] < 1.0  # a 16 x 32 thumbnail against a CNN
    assert pixels["p10_ms"] <= pixels["median_ms"] <= pixels["p90_ms"]


def test_metric_all_writes_every_table_and_figure(split, tmp_path):
    out = tmp_path / "all"
    result = CliRunner().invoke(app, ["bench", "--metric", "all", "--methods",
                                      "pixels,ocnn-clcr", "--data", str(split), "--episodes",
                                      "1", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert [r["name"] for r in payload["recall"]] == ["pixels", "ocnn-clcr"]
    assert [n["name"] for n in payload["navigation"]] == ["ocnn-clcr"]  # pixels: no navigator
    assert payload["navigation"][0]["episodes"] == 3
    speed = {s["name"]: s for s in payload["speed"]}
    assert payload["reference"] == "ocnn-clcr" == speed["pixels"]["reference"]
    assert speed["pixels"]["ratio_to_reference"] == pytest.approx(
        speed["pixels"]["median_ms"] / speed["ocnn-clcr"]["median_ms"])
    for r in payload["recall"]:  # the times of the recall run itself: its warm queries
        assert r["speed"]["median_ms"] == speed[r["name"]]["median_ms"]
        assert speed[r["name"]]["queries"] == 30 - WARM_UP
    assert payload["paper"] == paper_numbers() and paper_numbers()["navigation"]
    assert json.loads((out / "results.json").read_text())["recall"] == payload["recall"]
    pixels, ocnn = load_recall(out / ROWS_FILE)[Condition.as_mapped]  # the per-query rows
    assert json.dumps(pixels.difference_to(ocnn).to_dict()) == json.dumps(
        {k: v for k, v in payload["recall"][0]["versus_reference"].items() if k != "reference"})
    summary = (out / "summary.md").read_text()
    for r in payload["recall"]:  # the summary shows this run's numbers, the paper's beside
        mean = r["intervals"]["mean_recall_tolerance"]
        assert mean["estimate"] == pytest.approx(r["mean_recall_tolerance"])
        assert f"| {r['name']} | {_ci(mean)} | " in summary
        assert f"| {payload['paper']['mean_recall_tolerance'].get(r['name'], '-')} | " in summary
    difference = payload["recall"][0]["versus_reference"]["mean_recall_tolerance"]
    assert f"| pixels | {_ci(mean_of(payload, 'pixels'))} | {_ci(difference, '+')} |" in summary
    assert "Comparisons with ocnn-clcr" in summary and "pixels" in summary.split("Comparisons")[1]
    for figure in ("recall_tolerance", "recall_distance", "speed", "navigation",
                   "navigation_episode"):
        assert (out / f"{figure}.png").stat().st_size > 5000, figure


def _ci(interval: dict, sign: str = "") -> str:
    f = f"{sign}.1f"
    return (f"{100 * interval['estimate']:{f}} [{100 * interval['low']:{f}}, "
            f"{100 * interval['high']:{f}}]")


def mean_of(payload: dict, name: str) -> dict:
    return next(r for r in payload["recall"] if r["name"] == name)["intervals"][
        "mean_recall_tolerance"]


def test_recall_json_carries_intervals_and_the_paired_difference(split):
    result = CliRunner().invoke(app, ["bench", "--metric", "recall-tolerance", "--methods",
                                      "ocnn-clcr,netvlad", "--data", str(split), "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    ocnn, netvlad = payload["methods"]
    assert payload["reference"] == "ocnn-clcr" and ocnn["versus_reference"] is None
    versus = netvlad["versus_reference"]
    assert versus["reference"] == "ocnn-clcr" and versus["resamples"] == 1000
    for r in (ocnn, netvlad):  # anyone can recompute the figures from the per-query record
        errors = np.asarray(r["per_query"]["error_m"])
        recall = [(errors <= e + 1e-6).mean() for e in r["tolerances_m"]]
        np.testing.assert_allclose(recall, r["recall_tolerance"], atol=1e-9)
        for ci, value in zip(r["intervals"]["recall_tolerance"], recall):
            assert ci["low"] <= value <= ci["high"]
            assert ci["high"] > ci["low"] or value in (0.0, 1.0)
    assert ocnn["per_query"]["query"] == netvlad["per_query"]["query"]
    mean = versus["mean_recall_tolerance"]
    assert mean["estimate"] == pytest.approx(netvlad["mean_recall_tolerance"]
                                             - ocnn["mean_recall_tolerance"])
    assert mean["low"] <= mean["estimate"] <= mean["high"]
    for d, a, b in zip(versus["recall_tolerance"], netvlad["recall_tolerance"],
                       ocnn["recall_tolerance"]):
        assert d["estimate"] == pytest.approx(a - b)


def test_a_method_against_itself_differs_by_exactly_zero(split):
    pixels = evaluate(make_method("pixels"), split)
    same = pixels.difference_to(pixels)
    for ci in (same.mean_recall_tolerance, *same.recall_tolerance):
        assert ci.estimate == ci.low == ci.high == 0.0
    ci = pixels.intervals().mean_recall_tolerance
    assert ci.low < pixels.mean_recall_tolerance < ci.high


def test_report_calls_a_method_ahead_only_when_the_paired_interval_excludes_zero():
    ahead = ordering("a", "b", Interval(0.02, 0.005, 0.035), "recall")
    behind = ordering("a", "b", Interval(-0.02, -0.035, -0.005), "recall")
    tied = ordering("a", "b", Interval(0.02, -0.01, 0.05), "recall")
    assert ahead.startswith("a is ahead of b on recall by 2.0 points")
    assert behind.startswith("b is ahead of a on recall by 2.0 points")
    assert "ahead" not in tied and "not told apart" in tied and "+2.0" in tied
    unknown = ordering("a", "b", Interval(0.3, float("nan"), float("nan")), "success")
    assert "ahead" not in unknown and "too few" in unknown


def test_quick_only_with_all(split):
    result = CliRunner().invoke(app, ["bench", "--quick", "--data", str(split)])
    assert result.exit_code == 2 and "--quick" in result.stderr


def test_validation_split_is_its_own_folder_and_only_for_choosing_metrics(split, monkeypatch,
                                                                         tmp_path):
    from ocnn_cli.lab.bench import evalset
    from ocnn_cli.lab.world.scenes import VALIDATION_SCENES

    folder = evalset.default_test_dir(evalset.VALIDATION_SPLIT, VALIDATION_SCENES)
    assert folder.name.startswith("val-home-01-office-01-") and "nfov0" in folder.name
    assert folder != evalset.default_test_dir()
    seen = []
    monkeypatch.setattr(evalset, "generate_test_set",
                        lambda out, split, scenes, **kw: seen.append(scenes) or 1 / 0)
    monkeypatch.chdir(tmp_path)  # no split on disk: it would be rendered, of the val scenes
    with pytest.raises(ZeroDivisionError):
        run("recall-tolerance", ["pixels"], BenchSettings(validation=True))
    assert seen == [VALIDATION_SCENES]
    result = CliRunner().invoke(app, ["bench", "--split", "val", "--metric", "navigation"])
    assert result.exit_code == 2 and "--split val: only with --metric" in result.stderr
    result = CliRunner().invoke(app, ["bench", "--split", "train", "--data", str(split)])
    assert result.exit_code == 2 and "--split 'train'" in result.stderr


def test_a_checkpoint_path_is_a_method_and_the_reference(split, tiny_checkpoint):
    """A path's method is named by its stem: the reference used to be looked up by the path
    and not found (StopIteration, a traceback for `--methods runs/x.safetensors`)."""
    report = run("recall-tolerance", [str(tiny_checkpoint), "pixels"], BenchSettings(data=split))
    assert report.payload["reference"] == Path(tiny_checkpoint).stem
    pixels = report.payload["methods"][1]
    assert pixels["name"] == "pixels"
    assert pixels["versus_reference"]["reference"] == Path(tiny_checkpoint).stem


def test_run_is_the_api_of_the_command(split):
    report = run("recall-distance", ["pixels"], BenchSettings(data=split))
    method = report.payload["methods"][0]
    assert report.metric == "recall-distance" and sum(method["recall_distance_counts"]) == 30
    assert len(method["per_query"]["error_m"]) == 30
    for metric, settings in (("recall-tolerance", BenchSettings(data=split, quick=True)),
                             ("precision", BenchSettings(data=split))):
        with pytest.raises(BenchError):
            run(metric, ["pixels"], settings)
    with pytest.raises(BenchError, match="cannot navigate"):
        run("navigation", ["disloc"], BenchSettings())


def test_suite_in_two_processes_answers_as_in_one(split):
    from ocnn_cli.lab.bench.suite import FULL, run_suite

    settings = dataclasses.replace(FULL, episodes=1)
    runs = [run_suite(settings, split, ["pixels", "ocnn-clcr"], workers=w) for w in (1, 2)]
    for one, two in zip(runs[0].recall, runs[1].recall):
        assert one.name == two.name and one.predicted == two.predicted
        np.testing.assert_array_equal(one.error_m, two.error_m)
    assert len(runs[1].recall[0].seconds) == len(runs[0].recall[0].seconds)  # its own times
    outcomes = [[(e.outcome, e.steps) for e in run.navigation[0].episodes] for run in runs]
    assert outcomes[0] == outcomes[1] and len(outcomes[0]) == 3  # an episode a scene
