"""`ocnn bench --condition`: as mapped and rearranged scored on the same queries."""

from __future__ import annotations

import json

import pytest
from conftest import small_split
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.lab.bench.methods import make_method
from ocnn_cli.lab.bench.precision_recall import average_precision, pr_curve, recall_at_precision
from ocnn_cli.lab.bench.recall import Condition, evaluate_conditions
from ocnn_cli.lab.bench.rows import load_open_set, load_recall


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    """One scene, 3 queries a room, in both conditions."""
    return small_split(tmp_path_factory, "both", queries_per_room=3, rearranged=True)


@pytest.fixture(scope="module")
def as_mapped_only(tmp_path_factory):
    return small_split(tmp_path_factory, "mapped", queries_per_room=1)


def test_both_conditions_score_the_same_queries_and_rearranging_changes_answers(both):
    results = evaluate_conditions(make_method("pixels"), both, list(Condition))
    mapped, moved = results[Condition.as_mapped], results[Condition.rearranged]
    assert mapped.queries == moved.queries > 0
    assert mapped.query == moved.query and mapped.truth == moved.truth
    assert (mapped.distance_m == moved.distance_m).all()  # the same poses
    assert mapped.predicted != moved.predicted  # the moved furniture changes some answers
    with pytest.raises(ValueError, match="condition"):
        moved.difference_to(mapped)  # paired differences stay within a condition


def test_cli_json_is_labelled_by_condition(both, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["bench", "--metric", "recall-tolerance", "--methods",
                                      "pixels,ocnn-clcr", "--condition", "both", "--data",
                                      str(both), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert payload["conditions"] == ["as-mapped", "rearranged"]
    labelled = [(m["name"], m["condition"]) for m in payload["methods"]]
    assert labelled == [("pixels", "as-mapped"), ("ocnn-clcr", "as-mapped"),
                        ("pixels", "rearranged"), ("ocnn-clcr", "rearranged")]
    pixels_mapped, _, pixels_moved, _ = payload["methods"]
    assert pixels_mapped["per_query"]["query"] == pixels_moved["per_query"]["query"]
    assert pixels_moved["versus_reference"]["reference"] == "ocnn-clcr"
    assert "low" in pixels_moved["intervals"]["mean_recall_tolerance"]
    assert (out / "recall_tolerance.png").exists()
    assert (out / "recall_tolerance_rearranged.png").stat().st_size > 1000


def test_default_condition_is_as_mapped(both):
    result = CliRunner().invoke(app, ["bench", "--methods", "pixels", "--data", str(both),
                                      "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert [m["condition"] for m in payload["methods"]] == ["as-mapped"]


def test_rearranged_on_a_split_without_it_is_a_one_line_error(as_mapped_only):
    result = CliRunner().invoke(app, ["bench", "--methods", "pixels", "--condition",
                                      "rearranged", "--data", str(as_mapped_only)])
    assert result.exit_code == 2
    assert "no rearranged queries" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.output


def test_condition_is_refused_for_navigation():
    result = CliRunner().invoke(app, ["bench", "--metric", "navigation", "--condition",
                                      "rearranged"])
    assert result.exit_code == 2 and "--condition" in result.stderr


def test_metric_all_reports_both_conditions(both, tmp_path):
    from ocnn_cli.lab.bench.run import BenchSettings, run

    report = run("all", ["pixels"], BenchSettings(data=both))
    payload = report.payload
    assert payload["conditions"] == ["as-mapped", "rearranged"]
    (mapped,), (moved,) = payload["recall"], payload["recall_rearranged"]
    assert (mapped["condition"], moved["condition"]) == ("as-mapped", "rearranged")
    assert "per_query" not in mapped  # the rows are in rows.npz, beside results.json
    written = {p.name for p in report.write(tmp_path)}
    assert {"recall_tolerance.png", "recall_tolerance_rearranged.png",
            "recall_distance_rearranged.png", "rows.npz"} <= written
    rows = load_recall(tmp_path / "rows.npz")
    (mapped_rows,), (moved_rows,) = rows[Condition.as_mapped], rows[Condition.rearranged]
    assert mapped_rows.query == moved_rows.query and mapped_rows.queries == mapped["queries"]
    results = json.loads((tmp_path / "results.json").read_text())
    for entry, again in ((results["recall"][0], mapped_rows),
                         (results["recall_rearranged"][0], moved_rows)):
        # every figure, interval and time of the entry, recomputed from its rows alone
        assert json.dumps(again.to_dict(again, rows=False)) == json.dumps(entry)
    (open_set,) = load_open_set(tmp_path / "rows.npz")
    summary = results["precision_recall"]["methods"][0]
    assert (open_set.name, len(open_set.score)) == ("pixels", summary["rows"])
    curve = pr_curve(open_set.score, open_set.correct, open_set.in_map)
    assert recall_at_precision(curve, 0.99) == summary["recall_at"]["99"]
    assert average_precision(curve) == summary["average_precision"]
    summary = (tmp_path / "summary.md").read_text()
    rearranged = summary.split("## Rearranged")[1]
    moved_mean = moved["intervals"]["mean_recall_tolerance"]
    assert f"| pixels | {100 * moved_mean['estimate']:.1f} [" in rearranged
    assert f"| pixels | {100 * mapped['mean_recall_tolerance']:.1f} [" in summary.split(
        "## Rearranged")[0]


def test_each_conditions_table_shows_the_times_of_its_own_run():
    """On the full run's results (docs/results.json) the rearranged queries took other times
    than the as-mapped ones; each table shows its own."""
    from pathlib import Path

    from ocnn_cli.lab.bench.report import markdown_summary

    results = json.loads((Path(__file__).resolve().parents[1] / "docs" / "results.json")
                         .read_text())
    mapped, rearranged = markdown_summary(results).split("## Rearranged")
    for rows, text in ((results["recall"], mapped), (results["recall_rearranged"], rearranged)):
        for r in rows:
            line = next(t for t in text.splitlines() if t.startswith(f"| {r['name']} | "))
            assert line.endswith(f"| {r['speed']['median_ms']:.1f} |"), line
    assert {f"{r['speed']['median_ms']:.1f}" for r in results["recall"]} != {
        f"{r['speed']['median_ms']:.1f}" for r in results["recall_rearranged"]}
