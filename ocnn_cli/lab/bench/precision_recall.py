"""Precision and recall of "not in the map" (issue 13), for every method with a score.

On the evaluation scenes as mapped, each room is left out of its scene's map in turn (its
exemplars removed, its queries kept: their right answer is "not in the map"), and the map is
asked that scene's queries plus `PER_OTHER_SCENE` queries of each other evaluation scene (not
in the map either). A query is a true positive when it is accepted and its answer lies within
1 m of its true closest place (the exemplar of the reduced map nearest to it in position);
recall is over the queries whose true place is in the map.

Each method is swept over its own score. O-CNN, NetVLAD and pixels: the best feature
distance, each scene's map built as `ocnn map build` builds it and searched by the product's
ranking (`ocnn_cli/ranking.py`, the Localizer's), the left-out room's exemplars excluded by
id (exact: the search ranks as a map built without them). DisLoc: the summed score of the
place its four views vote for, its index rebuilt for every reduced map (its weights depend on
the map). Where a model card
has a "not in the map" rule (models/openset.py), its decisions are the shipped operating
point and its confidence is swept as a second curve. PoseNet is left out: it regresses poses
with a network trained on one map, so every reduced map would need its own training, and it
has no score to sweep.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ocnn_cli.db.store import MapStore
from ocnn_cli.descriptors import Embedder
from ocnn_cli.exemplars import BATCH
from ocnn_cli.lab.bench.intervals import RESAMPLES, resample_counts
from ocnn_cli.lab.bench.methods import EmbeddingMethod, Method
from ocnn_cli.lab.bench.recall import scene_dirs
from ocnn_cli.mapping import build_map
from ocnn_cli.models.images import load_panorama
from ocnn_cli.models.openset import NEAR_M, TOP_K, match_features
from ocnn_cli.models.poses import read_poses
from ocnn_cli.ranking import rank

PER_OTHER_SCENE = 200  # queries of each other evaluation scene asked of every reduced map
PRECISIONS = (0.99, 1.0)  # recall is reported at these precisions
LEFT_OUT = {"posenet": "it regresses poses with a network trained on one map, so every "
                       "reduced map would need its own training, and it has no score to sweep"}
FLOOR_TRIAL = ("home-11", "0")  # the floor: home-11 with room 0 left out


@dataclass
class Scene:
    """One evaluation scene: its map's exemplars and its queries, with positions and rooms."""

    name: str
    mapping_dir: Path
    queries_dir: Path
    map_names: list[str]
    map_xy: np.ndarray
    map_room: np.ndarray
    query_names: list[str]
    query_xy: np.ndarray
    query_room: np.ndarray


def load_scenes(data_dir: Path) -> list[Scene]:
    scenes = []
    for mapping_dir, queries_dir in scene_dirs(data_dir):
        m, q = read_poses(mapping_dir / "poses.csv"), read_poses(queries_dir / "poses.csv")
        scenes.append(Scene(
            name=mapping_dir.parent.name, mapping_dir=mapping_dir, queries_dir=queries_dir,
            map_names=list(m), map_xy=np.array([[p.x, p.y] for p in m.values()]),
            map_room=np.array([str(p.room) for p in m.values()]),
            query_names=list(q), query_xy=np.array([[p.x, p.y] for p in q.values()]),
            query_room=np.array([str(p.room) for p in q.values()]),
        ))
    return scenes


@dataclass
class Trial:
    """One reduced map (``scene`` without ``room``) and the queries asked of it."""

    scene: int
    room: str
    asked_scene: np.ndarray  # (N,) scene index of each asked query
    asked_query: np.ndarray  # (N,) its index among that scene's queries
    keep: np.ndarray  # (E,) exemplars of the scene's map that stay


def make_trials(scenes: list[Scene], per_other: int = PER_OTHER_SCENE,
                seed: int = 0) -> list[Trial]:
    """Every room of every scene left out in turn; the same other-scene queries each time."""
    rng = np.random.default_rng(seed)
    picks = [np.sort(rng.choice(len(s.query_names), min(per_other, len(s.query_names)),
                                replace=False)) for s in scenes]
    trials = []
    for i, scene in enumerate(scenes):
        own = np.arange(len(scene.query_names))
        others = [(j, picks[j]) for j in range(len(scenes)) if j != i]
        asked_scene = np.concatenate([np.full(len(own), i), *(np.full(len(p), j)
                                                              for j, p in others)])
        asked_query = np.concatenate([own, *(p for _, p in others)])
        for room in sorted(set(scene.map_room), key=_room_key):
            keep = scene.map_room != room
            if keep.any():
                trials.append(Trial(i, room, asked_scene, asked_query, keep))
    return trials


def _room_key(room: str) -> tuple:
    return (0, int(room), "") if room.isdigit() else (1, 0, room)


@dataclass
class OpenSetScores:
    """A method's answers over all trials, one row per (trial, asked query)."""

    name: str
    score_name: str
    score: np.ndarray  # higher is surer
    correct: np.ndarray  # accepted, it would be a true positive
    in_map: np.ndarray  # its true place is in the reduced map
    query: np.ndarray  # global query id (the bootstrap's unit)
    scene: np.ndarray  # the query's own scene (the bootstrap's stratum)
    trial: np.ndarray  # trial index
    own: np.ndarray  # asked of its own scene's reduced map (not one of the other scenes')
    confidence: np.ndarray | None = None  # the card's rule, where it has one
    accepted: np.ndarray | None = None
    features: dict[str, np.ndarray] | None = None  # what a rule reads (nearest-neighbour only)


def _truth(scenes: list[Scene], trial: Trial) -> tuple[np.ndarray, np.ndarray]:
    """Per asked query: whether its true place is in the reduced map, and where that is."""
    scene = scenes[trial.scene]
    own = trial.asked_scene == trial.scene
    q_xy = np.array([scenes[s].query_xy[q] for s, q in zip(trial.asked_scene,
                                                           trial.asked_query)])
    q_room = np.array([scenes[s].query_room[q] for s, q in zip(trial.asked_scene,
                                                               trial.asked_query)])
    map_xy = scene.map_xy[trial.keep]
    gap = np.linalg.norm(q_xy[:, None] - map_xy[None], axis=2)
    return own & (q_room != trial.room), map_xy[gap.argmin(axis=1)]


def _global_ids(scenes: list[Scene], trial: Trial) -> np.ndarray:
    offsets = np.cumsum([0, *(len(s.query_names) for s in scenes)])
    return offsets[trial.asked_scene] + trial.asked_query


def embedding_scores(method: EmbeddingMethod, scenes: list[Scene], trials: list[Trial],
                     progress: Callable[[int, int], None] | None = None) -> OpenSetScores:
    """Nearest-neighbour methods: a real map a scene (`build_map`), each query embedded once
    and ranked by the product's `rank`, the left-out room's rows excluded by id."""
    embedder = method.embedder
    total = sum(len(s.query_names) + len(s.map_names) for s in scenes)
    done = 0

    def advance(n: int) -> None:
        nonlocal done
        done += n
        if progress:
            progress(done, total)

    def embed(folder: Path, names: list[str]) -> np.ndarray:
        out = []
        for start in range(0, len(names), BATCH):
            batch = [load_panorama(folder / n, at_least=embedder.input_size)
                     for n in names[start:start + BATCH]]
            out.append(embedder.embed(batch))
            advance(len(batch))
        return np.concatenate(out)

    queries = np.concatenate([embed(s.queries_dir, s.query_names) for s in scenes])
    offsets = np.cumsum([0, *(len(s.query_names) for s in scenes)])
    rows: list[dict[str, np.ndarray]] = []
    with tempfile.TemporaryDirectory(prefix="ocnn-pr-") as tmp:
        stores = []
        for i, scene in enumerate(scenes):
            start = done
            build_map(scene.mapping_dir, Path(tmp) / str(i), embedder,
                      progress=lambda n, _, start=start: advance(start + n - done))
            stores.append(MapStore.open(Path(tmp) / str(i)))
        try:
            room_ids = [_ids_by_room(store) for store in stores]
            for t, trial in enumerate(trials):
                asked = offsets[trial.asked_scene] + trial.asked_query
                found = rank(stores[trial.scene], embedder, queries[asked], TOP_K,
                             exclude=room_ids[trial.scene][trial.room])
                top_d = np.stack([r.distances for r in found])
                top_xy = np.stack([r.positions for r in found])
                rows.append(_embedding_row(embedder, scenes, trial, t, asked, top_d, top_xy))
        finally:
            for store in stores:
                store.close()
    return _pooled(method.name, "-feature distance", rows)


def _ids_by_room(store: MapStore) -> dict[str, list[int]]:
    """The map's exemplar ids, by room."""
    out: dict[str, list[int]] = {}
    for row in store.list():
        out.setdefault(str(row["room"]), []).append(row["id"])
    return out


def _embedding_row(embedder: Embedder, scenes: list[Scene], trial: Trial, t: int,
                   asked: np.ndarray, top_d: np.ndarray, top_xy: np.ndarray
                   ) -> dict[str, np.ndarray]:
    """One trial's rows from its queries' ranked distances and positions (Q, K), (Q, K, 2)."""
    knows, truth = _truth(scenes, trial)
    row = {"score": -top_d[:, 0], "in_map": knows,
           "correct": knows & (np.linalg.norm(top_xy[:, 0] - truth, axis=1) <= NEAR_M),
           "query": asked, "scene": trial.asked_scene, "trial": np.full(len(asked), t),
           "own": trial.asked_scene == trial.scene}
    features = match_features(top_d, top_xy, embedder.calibration)
    if embedder.openset is not None:
        row["confidence"] = embedder.openset.confidence(features)
        row["accepted"] = embedder.openset.in_map(row["confidence"])
    return {**row, **{f"feature:{k}": v for k, v in features.items()}}


def disloc_scores(method: Method, scenes: list[Scene], trials: list[Trial],
                  progress: Callable[[int, int], None] | None = None) -> OpenSetScores:
    """DisLoc: its index rebuilt for every reduced map; each query's views computed once."""
    from ocnn_cli.models.disloc import DislocIndex, Words

    total = sum(len(s.query_names) + len(s.map_names) for s in scenes) + len(trials)
    done = 0

    def views(folder: Path, names: list[str]) -> list[list[np.ndarray]]:
        nonlocal done
        out = []
        for name in names:
            out.append(method.views(folder / name))
            done += 1
            if progress and done % 25 == 0:
                progress(done, total)
        return out

    query_views = [views(s.queries_dir, s.query_names) for s in scenes]
    map_views = [[Words.join(v) for v in views(s.mapping_dir, s.map_names)] for s in scenes]
    rows = []
    for t, trial in enumerate(trials):
        scene = scenes[trial.scene]
        keep = np.flatnonzero(trial.keep)
        index = DislocIndex(method.vocabulary, [map_views[trial.scene][j] for j in keep],
                            scene.map_xy[keep], method.settings)
        answers = [index.locate_scored(query_views[s][q])
                   for s, q in zip(trial.asked_scene, trial.asked_query)]
        answer_xy = scene.map_xy[keep][[a for a, _ in answers]]
        knows, truth = _truth(scenes, trial)
        rows.append({"score": np.array([s for _, s in answers]), "in_map": knows,
                     "correct": knows & (np.linalg.norm(answer_xy - truth, axis=1) <= NEAR_M),
                     "query": _global_ids(scenes, trial), "scene": trial.asked_scene,
                     "trial": np.full(len(answers), t),
                     "own": trial.asked_scene == trial.scene})
        done += 1
        if progress:
            progress(done, total)
    return _pooled(method.name, "summed view score", rows)


def _pooled(name: str, score_name: str, rows: list[dict[str, np.ndarray]]) -> OpenSetScores:
    pooled = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    features = {k.removeprefix("feature:"): pooled.pop(k) for k in list(pooled)
                if k.startswith("feature:")}
    return OpenSetScores(name=name, score_name=score_name, features=features or None, **pooled)


def method_scores(method: Method, scenes: list[Scene], trials: list[Trial],
                  progress: Callable[[int, int], None] | None = None) -> OpenSetScores:
    """The method's rows; ValueError for a method this benchmark cannot score."""
    if isinstance(method, EmbeddingMethod):
        return embedding_scores(method, scenes, trials, progress)
    if method.name == "disloc":
        return disloc_scores(method, scenes, trials, progress)
    reason = LEFT_OUT.get(method.name, "it has no score to sweep")
    raise ValueError(f"{method.name}: left out of precision-recall: {reason}")


# --- the curves ---------------------------------------------------------------------------


@dataclass
class Curve:
    """Precision and recall at every distinct threshold, loosest last."""

    precision: np.ndarray
    recall: np.ndarray
    threshold: np.ndarray


def pr_curve(score: np.ndarray, correct: np.ndarray, in_map: np.ndarray,
             weight: np.ndarray | None = None, order: np.ndarray | None = None) -> Curve:
    """Accept every row whose score is at least a threshold, for each distinct score.

    ``weight`` counts rows (the bootstrap's resampling); ``order`` is the rows sorted by
    decreasing score, if already known.
    """
    w = np.ones(len(score)) if weight is None else np.asarray(weight, np.float64)
    order = np.argsort(-score, kind="stable") if order is None else order
    s, ok, wo = score[order], correct[order], w[order]
    tp, accepted = np.cumsum(wo * ok), np.cumsum(wo)
    last = np.r_[s[1:] != s[:-1], True]  # a threshold takes a tie whole
    positives = float((w * in_map).sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(accepted[last] > 0, tp[last] / accepted[last], 1.0)
        recall = tp[last] / positives if positives else np.zeros(last.sum())
    return Curve(precision, recall, s[last])


def average_precision(curve: Curve) -> float:
    """Area under the precision-recall curve: precision summed over the steps in recall."""
    steps = np.diff(np.r_[0.0, curve.recall])
    return float((steps * curve.precision).sum())


def recall_at_precision(curve: Curve, target: float) -> float:
    """The most recall at which precision is still at least ``target`` (0 if never)."""
    ok = curve.precision >= target - 1e-12
    return float(curve.recall[ok].max()) if ok.any() else 0.0


def threshold_at_precision(curve: Curve, target: float) -> float | None:
    ok = np.flatnonzero(curve.precision >= target - 1e-12)
    return None if not len(ok) else float(curve.threshold[ok[curve.recall[ok].argmax()]])


def operating_point(accepted: np.ndarray, correct: np.ndarray, in_map: np.ndarray) -> dict:
    """Precision, recall and the share accepted of one fixed decision per row."""
    tp = int((accepted & correct).sum())
    return {"precision": tp / max(int(accepted.sum()), 1),
            "recall": tp / max(int(in_map.sum()), 1),
            "accepted": float(accepted.mean())}


def paired_bootstrap(a: OpenSetScores, b: OpenSetScores, stat: Callable[[Curve], float],
                     a_score: np.ndarray, b_score: np.ndarray, samples: int = RESAMPLES,
                     seed: int = 0) -> tuple[float, float, float]:
    """stat(a) - stat(b) over curves of the given scores, and its 95% interval: query images
    resampled with replacement within their scenes, a drawn query's rows counting once per
    draw in both methods."""
    if not np.array_equal(a.query, b.query):
        raise ValueError(f"{a.name} and {b.name} were not asked the same queries")
    order_a = np.argsort(-a_score, kind="stable")
    order_b = np.argsort(-b_score, kind="stable")
    ids, first, cluster = np.unique(a.query, return_index=True, return_inverse=True)
    counts = resample_counts(a.scene[first], samples, seed)

    def difference(weight: np.ndarray | None) -> float:
        return (stat(pr_curve(a_score, a.correct, a.in_map, weight, order_a))
                - stat(pr_curve(b_score, b.correct, b.in_map, weight, order_b)))

    draws = [difference(c[cluster].astype(np.float64)) for c in counts]
    low, high = np.percentile(draws, [2.5, 97.5])
    return difference(None), float(low), float(high)


# --- one run --------------------------------------------------------------------------------


@dataclass
class PRResult:
    """One curve's summary: a method's own score, or a card's rule confidence."""

    name: str
    score: str
    rows: int
    in_map: int
    average_precision: float
    recall_at: dict[str, float]
    threshold_at_99: float | None
    rule: dict | None = None  # the shipped rule's operating point, where there is one
    floor_trial: dict | None = None  # the rule (or the score at 99%) on home-11 minus room 0
    # recall at 99% precision of the main method's best curve (of a rule's own score) minus
    # this curve's, with its paired 95% interval
    versus_main: dict | None = None
    versus_score: dict | None = None
    curve: dict = field(default_factory=dict)  # precision and recall, for the figure

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def summarize(name: str, score_name: str, scores: OpenSetScores, score: np.ndarray,
              trials: list[Trial], scenes: list[Scene]) -> PRResult:
    curve = pr_curve(score, scores.correct, scores.in_map)
    step = max(1, len(curve.recall) // 400)
    result = PRResult(
        name=name, score=score_name, rows=len(score), in_map=int(scores.in_map.sum()),
        average_precision=average_precision(curve),
        recall_at={f"{100 * p:g}": recall_at_precision(curve, p) for p in PRECISIONS},
        threshold_at_99=threshold_at_precision(curve, 0.99),
        curve={"precision": curve.precision[::step].round(5).tolist(),
               "recall": curve.recall[::step].round(5).tolist()},
    )
    if scores.accepted is not None and score is scores.score:
        result.rule = operating_point(scores.accepted, scores.correct, scores.in_map)
    result.floor_trial = _floor(scores, score, result, trials, scenes)
    return result


def _floor(scores: OpenSetScores, score: np.ndarray, result: PRResult, trials: list[Trial],
           scenes: list[Scene]) -> dict | None:
    """On the issue's floor trial, with only that scene's queries: the share of the left-out
    room rejected, of the others accepted, and of those right, by the rule (for a method's
    own score with a rule) or by the score's threshold for 99% precision overall."""
    found = [t for t, trial in enumerate(trials)
             if (scenes[trial.scene].name, trial.room) == FLOOR_TRIAL]
    if not found:
        return None
    rows = (scores.trial == found[0]) & scores.own
    if result.rule is not None:
        accepted, by = scores.accepted, "rule"
    elif result.threshold_at_99 is not None:
        accepted, by = score >= result.threshold_at_99, "threshold at 99% precision"
    else:
        return None
    room, others = rows & ~scores.in_map, rows & scores.in_map
    kept = others & accepted
    return {"by": by, "room_rejected": float(1 - accepted[room].mean()),
            "others_accepted": float(accepted[others].mean()),
            "accepted_right": float(scores.correct[kept].mean()) if kept.any() else None}


def run_precision_recall(
    methods: list[Method], data_dir: Path, main: str = "ocnn-clcr",
    on_method: Callable[[str], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Every method's curves and summaries, with paired intervals against ``main``."""
    scored = []
    for method in methods:
        if method.name in LEFT_OUT:
            continue
        if on_method:
            on_method(method.name)
        scored.append(score_method(method, data_dir, progress))
    return report(scored, data_dir, [m.name for m in methods], main)


def score_method(method: Method, data_dir: Path,
                 progress: Callable[[int, int], None] | None = None) -> OpenSetScores:
    """One method's rows over every trial of the split (the trials are the same each call:
    the methods can be scored in separate processes and reported together)."""
    scenes = load_scenes(data_dir)
    return method_scores(method, scenes, make_trials(scenes), progress)


def report(scored: list[OpenSetScores], data_dir: Path, names: list[str],
           main: str = "ocnn-clcr") -> dict:
    """The curves and summaries of the scored methods (``names``: every method asked, so
    that those left out are listed with the reason), with paired intervals against ``main``."""
    scenes = load_scenes(data_dir)
    trials = make_trials(scenes)
    curves = []  # (summary, scores, the score swept)
    for s in scored:
        curves.append((summarize(s.name, s.score_name, s, s.score, trials, scenes), s, s.score))
        if s.confidence is not None:
            curves.append((summarize(f"{s.name} rule", "rule confidence", s, s.confidence,
                                     trials, scenes), s, s.confidence))
    _compare(curves, main)
    return {
        "data": str(data_dir),
        "protocol": {"trials": len(trials), "per_other_scene": PER_OTHER_SCENE,
                     "right_within_m": NEAR_M,
                     "rows": int(len(scored[0].score)) if scored else 0},
        "left_out": {n: LEFT_OUT[n] for n in names if n in LEFT_OUT},
        "methods": [r.to_dict() for r, _, _ in curves],
    }


def _compare(curves: list[tuple[PRResult, OpenSetScores, np.ndarray]], main: str) -> None:
    """Recall at 99% precision of the main method's better curve minus each other method's,
    and of each method's own score minus its rule's (does reading more than the score pay?),
    with paired bootstrap intervals."""

    def stat(curve: Curve) -> float:
        return recall_at_precision(curve, 0.99)

    for result, b, b_score in curves:
        if b_score is b.confidence:
            diff, low, high = paired_bootstrap(b, b, stat, b.score, b_score)
            result.versus_score = {"against": f"{b.name} ({b.score_name})",
                                   "difference": diff, "low": low, "high": high}
    mains = [c for c in curves if c[1].name == main]
    if not mains:
        return
    best, a, a_score = max(mains, key=lambda c: c[0].recall_at["99"])
    for result, b, b_score in curves:
        if b.name == main:
            continue
        diff, low, high = paired_bootstrap(a, b, stat, a_score, b_score)
        result.versus_main = {"against": best.name, "difference": diff, "low": low,
                              "high": high}
