"""`ocnn bench --metric all`: the paper's whole Section V in one run.

Recall-tolerance and recall-distance for O-CNN's seven variants, the three baselines and
`pixels`, as mapped and (where the split has it) rearranged, each method's map side built
once for both; local navigation (as mapped) for O-CNN and NetVLAD (the paper's table); and
per-query time of every method, taken from the same recall run's as-mapped queries (each
method localizes the same queries, one after another, so the times are side by side).
`quick` runs the same pipeline on a small split of its own (`evalset.QUICK_SPLIT`), one
navigation episode a scene and short PoseNet training: a smoke run whose numbers are not
the results. The paper's numbers come from `paper.json` beside this module.

With ``workers`` > 1 the methods' recall runs, the navigators' episodes and each method's
precision-recall scores are spread over that many processes (one thread each), a job to a
process at a time: the results are the same, and each method's per-query times are still
those of its own queries, taken while the other processes work on their own cores.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ocnn_cli import __version__
from ocnn_cli.lab.bench.evalset import EVAL_SPLIT, QUICK_SPLIT, ensure_test_split
from ocnn_cli.lab.bench.method import reference_method
from ocnn_cli.lab.bench.methods import make_method
from ocnn_cli.lab.bench.navigation import NavigationResult, run_navigation
from ocnn_cli.lab.bench.recall import Condition, MethodResult, evaluate_conditions
from ocnn_cli.lab.bench.rows import ROWS_FILE, save_rows
from ocnn_cli.lab.bench.speed import SpeedResult, speed_of, with_ratios
from ocnn_cli.lab.world.processes import in_processes
from ocnn_cli.lab.world.protocol import TestSplit

if TYPE_CHECKING:
    from ocnn_cli.lab.bench.precision_recall import OpenSetScores

MAIN = "ocnn-clcr"
BASELINES = (MAIN, "disloc", "netvlad", "posenet", "pixels")
# The seven variants with one identical budget; CLCR's copy at that budget is
# `ocnn-clcr-ablation` (the default `ocnn-clcr` was trained longer, see models/weights/).
ABLATION = (*(f"ocnn-{v}" for v in ("l", "lc", "lcr", "cl", "clc", "clr")), "ocnn-clcr-ablation")
NAVIGATORS = (MAIN, "netvlad")
SLOW = ("disloc", "posenet")  # the methods whose jobs take longest (SIFT; a model per map)
PAPER_FILE = Path(__file__).with_name("paper.json")


def paper_numbers() -> dict:
    """The paper's reference numbers: mean recall-tolerance (%), navigation, ms/query."""
    return json.loads(PAPER_FILE.read_text())


@dataclass(frozen=True)
class SuiteSettings:
    """How much of the evaluation split a run uses."""

    split: TestSplit = EVAL_SPLIT  # the evaluation split (each one cached on its own)
    # Navigation episodes per scene: 180 paired episodes a method. At the last full run's
    # discordance (102 episodes: O-CNN minus NetVLAD +5.9 [-1.0, +11.8] points, half-width
    # 6.4), the paired interval's half-width falls to about 5 points at 170 episodes: enough
    # to tell apart a 5-point difference in success.
    episodes: int = 60
    method_options: tuple[tuple[str, tuple[tuple[str, object], ...]], ...] = ()


FULL = SuiteSettings()
QUICK = SuiteSettings(split=QUICK_SPLIT, episodes=1,
                      method_options=(("posenet", (("iterations", 150),)),))


@dataclass
class SuiteResult:
    data: str
    settings: SuiteSettings
    recall: list[MethodResult]  # as mapped
    navigation: list[NavigationResult]
    precision_recall: dict | None = None  # "not in the map" (bench/precision_recall.py)
    rearranged: list[MethodResult] | None = None  # the same queries, furniture rearranged
    open_set: list[OpenSetScores] | None = None  # the rows precision_recall is computed from

    def conditions(self) -> dict[Condition, list[MethodResult]]:
        """The recall results of each condition run (as mapped first)."""
        both = {Condition.as_mapped: self.recall, Condition.rearranged: self.rearranged}
        return {c: rs for c, rs in both.items() if rs}

    def by_name(self) -> dict[str, MethodResult]:
        return {r.name: r for r in self.recall}

    @property
    def reference(self) -> str:
        return reference_method([r.name for r in self.recall])

    def speed(self) -> list[SpeedResult]:
        """Each method's warm per-query time in the recall run, with its ratio to the
        reference method's."""
        return with_ratios([speed_of(r.name, r.seconds) for r in self.recall], self.reference)

    def reference_navigation(self) -> NavigationResult | None:
        """The navigation result the others are compared with (same rule as for recall)."""
        if not self.navigation:
            return None
        name = reference_method([n.name for n in self.navigation])
        return next(n for n in self.navigation if n.name == name)

    def to_dict(self) -> dict:
        reference = self.by_name()[self.reference]
        navigator = self.reference_navigation()
        return {
            "version": __version__,
            "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            "data": self.data,
            "settings": {"split": self.settings.split.to_dict(),
                         "episodes_per_scene": self.settings.episodes},
            "reference": self.reference,
            "conditions": [c.value for c in self.conditions()],
            "recall": [r.to_dict(reference, rows=False) for r in self.recall],
            "recall_rearranged": _with_reference(self.rearranged, self.reference),
            "navigation": [n.to_dict(navigator) for n in self.navigation],
            "speed": [s.to_dict() for s in self.speed()],
            "precision_recall": self.precision_recall,
            "paper": paper_numbers(),
        }


def _with_reference(results: list[MethodResult] | None, reference: str) -> list[dict] | None:
    if not results:
        return None
    ref = next(r for r in results if r.name == reference)
    return [r.to_dict(ref, rows=False) for r in results]


def suite_methods() -> list[str]:
    """Every method of the run, baselines first, each once."""
    return list(dict.fromkeys([*BASELINES, *ABLATION]))


def _recall_job(name: str, options: dict, data: Path, conditions: list[Condition],
                progress: Callable[[int, int], None] | None = None
                ) -> dict[Condition, MethodResult]:
    if name == "posenet":  # it trains a model per map: the one recall run with progress
        options = {**options, "progress": progress}
    return evaluate_conditions(make_method(name, **options), data, conditions)


def _navigation_job(name: str, episodes: int,
                    progress: Callable[[int, int], None] | None = None) -> NavigationResult:
    return run_navigation(name, make_method(name).navigator(), episodes=episodes,
                          progress=progress)


def _open_set_job(name: str, data: Path,
                  progress: Callable[[int, int], None] | None = None) -> OpenSetScores:
    from ocnn_cli.lab.bench.precision_recall import score_method

    return score_method(make_method(name), data, progress)


Job = tuple[str, Callable, tuple]  # (stage, function, arguments before ``progress``)


def _run_jobs(jobs: list[Job], workers: int, on_stage: Callable[[str], None] | None,
              progress: Callable[[int, int], None] | None) -> list:
    """Each job's result, in order: one after another with each job's own progress, or over
    ``workers`` processes (`in_processes`: stopped at once by Ctrl-C or SIGTERM), a stage
    line and a step of ``progress`` (jobs done of all) as each job ends."""
    if workers <= 1:
        results = []
        for number, (stage, function, args) in enumerate(jobs, start=1):
            if on_stage:
                on_stage(f"[{number}/{len(jobs)}] {stage}")
            results.append(function(*args, progress=progress))
        return results
    if on_stage:
        on_stage(f"{len(jobs)} jobs in {workers} processes: "
                 + "; ".join(stage for stage, _, _ in jobs))
    if progress:
        progress(0, len(jobs))
    start, results = time.monotonic(), [None] * len(jobs)
    work = [(function, *args) for _, function, args in jobs]
    for done, (index, result) in enumerate(in_processes(_call, work, workers), start=1):
        results[index] = result
        if on_stage:
            on_stage(f"[{done}/{len(jobs)}] done after {time.monotonic() - start:.0f} s: "
                     f"{jobs[index][0]}")
        if progress:
            progress(done, len(jobs))
    return results


def _call(function: Callable, *args):
    return function(*args)


def run_suite(
    settings: SuiteSettings = FULL,
    data: Path | None = None,
    methods: list[str] | None = None,
    on_stage: Callable[[str], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    conditions: list[Condition] | None = None,
    workers: int = 1,
) -> SuiteResult:
    """Precision-recall (as mapped) of the baselines with a score, recall for every method
    under each of ``conditions`` (None: as mapped), and navigation (as mapped) for the
    navigators among them, as jobs in ``workers`` processes."""
    from ocnn_cli.lab.bench.precision_recall import LEFT_OUT

    names = methods or suite_methods()
    data = ensure_test_split(data, settings.split, progress=progress)
    options = {name: dict(opts) for name, opts in settings.method_options}
    conditions = [Condition(c) for c in conditions or [Condition.as_mapped]]
    navigators = [n for n in NAVIGATORS if n in names]
    scored = [n for n in names if n in BASELINES and n not in LEFT_OUT]
    what = ", ".join(c.value for c in conditions)
    # (kind, method) -> job; the longest (DisLoc's, PoseNet's) first, so that the pool's
    # processes end together
    jobs: dict[tuple[str, str], Job] = {}
    for name in sorted(names, key=lambda n: n not in SLOW):
        if name in scored:
            jobs["precision-recall", name] = (f"precision-recall: {name}", _open_set_job,
                                              (name, data))
        jobs["recall", name] = (f"recall: {name} ({what})", _recall_job,
                                (name, options.get(name, {}), data, conditions))
    for name in navigators:
        jobs["navigation", name] = (f"navigation: {name}", _navigation_job,
                                    (name, settings.episodes))
    results = dict(zip(jobs, _run_jobs(list(jobs.values()), workers, on_stage, progress)))
    precision_recall = None
    open_set = [results["precision-recall", n] for n in scored]
    if scored:
        from ocnn_cli.lab.bench.precision_recall import report

        precision_recall = report(open_set, data, names, main=reference_method(names))
    by_method = [results["recall", n] for n in names]
    navigation = [results["navigation", n] for n in navigators]
    recall = {c: [r[c] for r in by_method] for c in conditions}
    return SuiteResult(str(data), settings, recall.get(Condition.as_mapped, []), navigation,
                       precision_recall, recall.get(Condition.rearranged), open_set)


def write_suite(result: SuiteResult, out: Path) -> list[Path]:
    """results.json, summary.md, the per-query rows (rows.npz, bench/rows.py) and the
    figures; returns the files written."""
    from ocnn_cli.lab.bench import figures, report  # matplotlib: only when figures are drawn
    from ocnn_cli.lab.navigation.drawing import draw_episode

    out.mkdir(parents=True, exist_ok=True)
    payload = result.to_dict()
    written = [out / "results.json", out / "summary.md"]
    written[0].write_text(json.dumps(payload, indent=2) + "\n")
    written[1].write_text(report.markdown_summary(payload))
    written.append(save_rows(out / ROWS_FILE, result.conditions(), result.open_set or []))
    for condition, recall in result.conditions().items():
        by_name = {r.name: r for r in recall}
        baselines = [by_name[n] for n in BASELINES if n in by_name]
        ablation = [by_name[n] for n in ABLATION if n in by_name]
        for kind in figures.KINDS:
            written.append(figures.plot_recall_panels(
                baselines, ablation, out / figures.recall_filename(kind, condition.value), kind,
                condition.value))
    written.append(figures.plot_speed(result.speed(), out / "speed.png"))
    if result.precision_recall:
        from ocnn_cli.lab.bench.precision_recall_report import plot_precision_recall

        written.append(plot_precision_recall(result.precision_recall,
                                             out / "precision_recall.png"))
    if result.navigation:
        written.append(figures.plot_navigation_table(result.navigation, payload["paper"],
                                                     out / "navigation.png"))
        main = result.navigation[0]
        if main.episodes:
            episode = next((e for e in main.episodes if e.success), main.episodes[0])
            draw_episode(episode).savefig(out / "navigation_episode.png")
            written.append(out / "navigation_episode.png")
    return written
