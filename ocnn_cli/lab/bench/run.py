"""The bench's one entry point: ``run(metric, methods, settings)``, for the CLI and the API.

`METRICS` is the table of metric name -> function; each function takes the method names
(None: its default) and the settings, and returns a `BenchReport`. A new metric is one
function and one row (its heavy imports inside it, so that `ocnn --help` stays fast).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

DEFAULT_METHODS = ("ocnn-clcr", "pixels")
DEFAULT_EPISODES = 10  # navigation episodes a scene for --metric navigation


class BenchError(ValueError):
    """Settings or methods a metric cannot run with (a user mistake)."""


@dataclass(frozen=True)
class BenchSettings:
    """What a run uses besides its metric and methods."""

    data: Path | None = None  # evaluation split folder; None: the default, rendered once
    validation: bool = False  # recall metrics: the validation split instead (`--split val`)
    episodes: int | None = None  # navigation episodes a scene; None: the metric's default
    quick: bool = False  # --metric all only: a small smoke run
    # recall metrics: "as-mapped" (None), "rearranged" or "both"; all: both where the split
    # has them (None) or the one named
    condition: str | None = None
    workers: int | None = None  # --metric all: processes (None: one a CPU core)
    walks: int | None = None  # --metric sequence: walks a scene (None: its default)
    cache: Path | None = None  # --metric sequence: where the answered frames are kept
    progress: Callable[[int, int], None] | None = field(default=None, compare=False)
    on_stage: Callable[[str], None] | None = field(default=None, compare=False)

    def stage(self, text: str) -> None:
        if self.on_stage is not None:
            self.on_stage(text)


@dataclass
class BenchReport:
    """A run's results: ``payload`` (JSON), ``tables`` (rich renderables for people), and
    ``write(out)``, which writes its files under ``out`` and returns their paths."""

    metric: str
    payload: dict
    tables: list[Any]
    write: Callable[[Path], list[Path]]


def _write_json(payload: dict, filename: str) -> Callable[[Path], list[Path]]:
    def write(out: Path) -> list[Path]:
        out.mkdir(parents=True, exist_ok=True)
        (out / filename).write_text(json.dumps(payload, indent=2) + "\n")
        return [out / filename]

    return write


def _methods(names: list[str], **options) -> list:
    from ocnn_cli.lab.bench.methods import make_method

    return [make_method(name, **options.get(name, {})) for name in names]


def _split(settings: BenchSettings) -> Path:
    from ocnn_cli.lab.bench.evalset import EVAL_SPLIT, VALIDATION_SPLIT, ensure_test_split
    from ocnn_cli.lab.world.scenes import TEST_SCENES, VALIDATION_SCENES

    if settings.validation:
        return ensure_test_split(settings.data, VALIDATION_SPLIT, settings.progress,
                                 settings.on_stage, VALIDATION_SCENES)
    return ensure_test_split(settings.data, EVAL_SPLIT, settings.progress, settings.on_stage,
                             TEST_SCENES)


CONDITIONS = ("as-mapped", "rearranged", "both")  # `ocnn bench --condition`


def _conditions(data: Path, condition: str | None, default: str) -> list:
    """The recall conditions a run scores: ``condition`` (None: ``default``), checked
    against what the split at ``data`` holds."""
    from ocnn_cli.lab.bench.recall import Condition, split_conditions

    wanted = condition or default
    if wanted not in CONDITIONS:
        raise BenchError(f"--condition: unknown {wanted!r}; choose from {', '.join(CONDITIONS)}")
    available = split_conditions(data)
    if wanted == "both" and condition is None:
        return available
    chosen = list(Condition) if wanted == "both" else [Condition(wanted)]
    missing = [c.value for c in chosen if c not in available]
    if missing:
        raise BenchError(f"--condition {wanted}: {data} has no {missing[0]} queries "
                         "(render them with `ocnn world generate ... --rearranged`)")
    return chosen


def _suite_conditions(data: Path, condition: str | None) -> list:
    """--metric all: as mapped always (its speed and its comparisons), and rearranged when
    asked for or, by default, when the split has it."""
    from ocnn_cli.lab.bench.recall import Condition

    chosen = _conditions(data, condition, "both")
    return [Condition.as_mapped, *(c for c in chosen if c is not Condition.as_mapped)]


def _recall(metric: str, names: list[str], settings: BenchSettings) -> BenchReport:
    from ocnn_cli.lab.bench import report
    from ocnn_cli.lab.bench.method import reference_method
    from ocnn_cli.lab.bench.recall import evaluate_conditions

    data = _split(settings)
    conditions = _conditions(data, settings.condition, "as-mapped")
    by_condition: dict = {c: [] for c in conditions}
    methods = _methods(names)
    for method in methods:
        settings.stage(f"{metric}: {method.name}")
        for condition, result in evaluate_conditions(method, data, conditions).items():
            by_condition[condition].append(result)
    name = reference_method([m.name for m in methods])  # a checkpoint path's is its stem
    references = {c: next(r for r in rs if r.name == name) for c, rs in by_condition.items()}
    payload = {"metric": metric, "data": str(data), "reference": name,
               "conditions": [c.value for c in conditions],
               "methods": [r.to_dict(references[c])
                           for c, rs in by_condition.items() for r in rs]}
    tabulate = (report.recall_tolerance_table if metric == "recall-tolerance"
                else report.recall_distance_table)
    tables = [tabulate(rs, references[c], c.value) for c, rs in by_condition.items()]

    def write(out: Path) -> list[Path]:
        from ocnn_cli.lab.bench import figures

        written = _write_json(payload, "results.json")(out)
        return written + [figures.plot_recall(rs, out / figures.recall_filename(kind, c.value),
                                              kind, c.value)
                          for c, rs in by_condition.items() for kind in figures.KINDS]

    return BenchReport(metric, payload, tables, write)


def _navigation(names: list[str], settings: BenchSettings) -> BenchReport:
    from ocnn_cli.lab.bench import report
    from ocnn_cli.lab.bench.method import reference_method
    from ocnn_cli.lab.bench.navigation import run_navigation

    methods = _methods(names)
    fields = {m.name: m.navigator() for m in methods}
    for name, navigator in fields.items():
        if navigator is None:
            raise BenchError(f"{name}: has no feature distance, so it cannot navigate")
    results = []
    for name, navigator in fields.items():
        settings.stage(f"navigation: {name}")
        results.append(run_navigation(name, navigator,
                                      episodes=settings.episodes or DEFAULT_EPISODES,
                                      progress=settings.progress))
    reference = next(r for r in results if r.name == reference_method(list(fields)))
    payload = {"metric": "navigation", "reference": reference.name,
               "methods": [r.to_dict(reference) for r in results]}
    return BenchReport("navigation", payload, [report.navigation_table(results, reference)],
                       _write_json(payload, "navigation.json"))


def _speed(names: list[str], settings: BenchSettings) -> BenchReport:
    """Per-query time of every method on the first evaluation scene, in one run."""
    from ocnn_cli.lab.bench import report
    from ocnn_cli.lab.bench.method import reference_method
    from ocnn_cli.lab.bench.recall import scene_dirs
    from ocnn_cli.lab.bench.speed import measure_speed

    mapping_dir, queries_dir = scene_dirs(_split(settings))[0]
    scene = mapping_dir.parent.name
    settings.stage(f"speed on {scene}")
    methods = _methods(names)
    results = measure_speed(methods, mapping_dir, queries_dir,
                            reference_method([m.name for m in methods]))
    payload = {"metric": "speed", "scene": scene, "methods": [r.to_dict() for r in results]}
    table = report.speed_table(results, f"Warm per-query time on {scene}")
    return BenchReport("speed", payload, [table], _write_json(payload, "speed.json"))


def _precision_recall(names: list[str], settings: BenchSettings) -> BenchReport:
    """"Not in the map": one room left out of its scene's map at a time (issue 13)."""
    from ocnn_cli.lab.bench import precision_recall as pr
    from ocnn_cli.lab.bench import precision_recall_report as pr_report
    from ocnn_cli.lab.bench.method import reference_method

    methods = _methods(names)
    payload = pr.run_precision_recall(
        methods, _split(settings), main=reference_method([m.name for m in methods]),
        on_method=lambda name: settings.stage(f"precision-recall: {name}"),
        progress=settings.progress)

    def write(out: Path) -> list[Path]:
        written = _write_json(payload, "precision_recall.json")(out)
        return written + [pr_report.plot_precision_recall(payload, out / "precision_recall.png")]

    return BenchReport("precision-recall", payload,
                       [pr_report.precision_recall_table(payload)], write)


def _all(names: list[str] | None, settings: BenchSettings) -> BenchReport:
    """Every metric for every method; results.json, summary.md and the figures."""
    from ocnn_cli.lab.bench import report
    from ocnn_cli.lab.bench.evalset import ensure_test_split
    from ocnn_cli.lab.bench.suite import FULL, QUICK, run_suite, write_suite
    from ocnn_cli.lab.workers import default_workers

    suite = QUICK if settings.quick else FULL
    if settings.episodes is not None:
        suite = dataclasses.replace(suite, episodes=settings.episodes)
    data = ensure_test_split(settings.data, suite.split, progress=settings.progress,
                             on_stage=settings.on_stage)
    result = run_suite(suite, data, names, on_stage=settings.on_stage,
                       progress=settings.progress,
                       conditions=_suite_conditions(data, settings.condition),
                       workers=settings.workers or default_workers())
    tables = []
    for condition, recall in result.conditions().items():
        reference = next(r for r in recall if r.name == result.reference)
        tables += [report.recall_tolerance_table(recall, reference, condition.value),
                   report.recall_distance_table(recall, reference, condition.value)]
    if result.navigation:
        tables.append(report.navigation_table(result.navigation,
                                              result.reference_navigation()))
    tables.append(report.speed_table(result.speed(), "Warm per-query time (same run)"))
    if result.precision_recall:
        from ocnn_cli.lab.bench.precision_recall_report import precision_recall_table

        tables.append(precision_recall_table(result.precision_recall))
    return BenchReport("all", result.to_dict(), tables, lambda out: write_suite(result, out))


def _sequence(names: list[str], settings: BenchSettings) -> BenchReport:
    """Robot walks: per-frame answers against the track's filter (issue 26)."""
    from ocnn_cli.lab.bench.figures import plot_trajectory
    from ocnn_cli.lab.bench.sequence import SequenceSettings, run_sequence
    from ocnn_cli.lab.bench.sequence_report import sequence_table

    if settings.data is not None:
        raise BenchError("--metric sequence renders its own walks and maps (no --data)")
    walks = SequenceSettings() if settings.walks is None else SequenceSettings(
        walks=settings.walks, validation_walks=settings.walks)
    try:
        result = run_sequence(names, walks, settings.on_stage, settings.progress,
                              settings.cache)
    except ValueError as exc:
        raise BenchError(str(exc)) from None

    def write(out: Path) -> list[Path]:
        paths = _write_json(result.payload, "sequence.json")(out)
        if result.figure is not None:
            paths.append(plot_trajectory(result.figure, out / "sequence_walk.png"))
        return paths

    return BenchReport("sequence", result.payload, [sequence_table(result.payload)], write)


SEQUENCE_METHODS = ("ocnn-clcr", "netvlad")
RECALL_METRICS = ("recall-tolerance", "recall-distance")
MetricFunction = Callable[[list[str] | None, BenchSettings], BenchReport]
METRICS: dict[str, MetricFunction] = {
    "recall-tolerance": functools.partial(_recall, "recall-tolerance"),
    "recall-distance": functools.partial(_recall, "recall-distance"),
    "navigation": _navigation,
    "speed": _speed,
    "precision-recall": _precision_recall,
    "sequence": _sequence,
    "all": _all,
}
# The metric choices of `ocnn bench --metric` (a Typer enum), one per row of METRICS.
Metric = Enum("Metric", {name.replace("-", "_"): name for name in METRICS}, type=str)
# The choices of `ocnn bench --condition` (a Typer enum).
ConditionChoice = Enum("ConditionChoice", {c.replace("-", "_"): c for c in CONDITIONS}, type=str)


def run(metric: str, methods: list[str] | None = None,
        settings: BenchSettings = BenchSettings()) -> BenchReport:
    """Run ``metric`` on ``methods`` (None: the metric's default methods)."""
    from ocnn_cli.lab.bench.methods import check_method_name

    try:
        metric = Metric(metric).value
    except ValueError:
        raise BenchError(f"unknown metric {metric!r}; choose from {', '.join(METRICS)}") from None
    if settings.quick and metric != "all":
        raise BenchError("--quick: only with --metric all")
    if settings.condition is not None and metric not in ("all", *RECALL_METRICS):
        raise BenchError(f"--condition: only with --metric {', '.join(RECALL_METRICS)} or all "
                         f"({metric} runs as mapped)")
    if methods is not None:
        if not methods:
            raise BenchError("--methods: name at least one method")
        for name in methods:
            try:
                check_method_name(name)
            except ValueError as exc:
                raise BenchError(str(exc)) from None
    if settings.validation and metric not in (*RECALL_METRICS, "precision-recall"):
        raise BenchError(f"--split val: only with --metric {', '.join(RECALL_METRICS)} or "
                         "precision-recall (where settings are chosen)")
    if settings.walks is not None and metric != "sequence":
        raise BenchError(f"--walks: only with --metric sequence ({metric} has no walks)")
    if settings.cache is not None and metric != "sequence":
        raise BenchError(f"--cache: only with --metric sequence ({metric} keeps no frames)")
    if settings.cache is not None and settings.cache.exists() and not settings.cache.is_dir():
        raise BenchError(f"--cache {settings.cache}: not a folder")
    if metric != "all" and methods is None:
        methods = list(SEQUENCE_METHODS if metric == "sequence" else DEFAULT_METHODS)
    return METRICS[metric](methods, settings)
