"""`ocnn bench` on a small generated evaluation split, through the CLI and the API."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from ocnn_cli.bench.methods import make_method
from ocnn_cli.bench.recall import evaluate
from ocnn_cli.bench.run import BenchError, BenchSettings, run
from ocnn_cli.bench.speed import WARM_UP
from ocnn_cli.bench.suite import paper_numbers
from ocnn_cli.cli import app
from ocnn_cli.world.datasets import generate_test_set


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    folder = tmp_path_factory.mktemp("split")
    generate_test_set(folder, scenes=["home-11"], size=(64, 128), queries=30)
    return folder


def test_pixels_recall_is_a_proper_curve(split):
    result = evaluate(make_method("pixels"), split)
    recall = np.asarray(result.recall_tolerance)
    assert result.queries == 30 and len(recall) == 11
    assert np.all(np.diff(recall) >= 0) and 0 <= recall[0] <= recall[-1] <= 1
    assert result.mean_recall_tolerance == pytest.approx(recall.mean())
    assert sum(result.recall_distance_counts) == 30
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
    summary = (out / "summary.md").read_text()
    for r in payload["recall"]:  # the summary shows this run's numbers, the paper's beside
        theirs = payload["paper"]["mean_recall_tolerance"].get(r["name"], "-")
        at_half = r["recall_tolerance"][5]
        assert (f"| {r['name']} | {100 * r['mean_recall_tolerance']:.1f} | {theirs} | "
                f"{100 * at_half:.1f} |") in summary
    for figure in ("recall_tolerance", "recall_distance", "speed", "navigation",
                   "navigation_episode"):
        assert (out / f"{figure}.png").stat().st_size > 5000, figure


def test_quick_only_with_all(split):
    result = CliRunner().invoke(app, ["bench", "--quick", "--data", str(split)])
    assert result.exit_code == 2 and "--quick" in result.stderr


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
