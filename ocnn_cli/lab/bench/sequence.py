"""`ocnn bench --metric sequence`: robot walks, per-frame answers against the track's filter.

In each scene a map of the paper's kind (a serpentine mapping path, an exemplar every 0.1 m,
canonical look) is rendered with one room left out, so that walks through that room are
"off the map". Robot walks (`lab/world/walks.py`: 5 Hz along free space, through doors, a
share of them kidnapped once) are rendered with the localization's appearance change (one
look a walk), as mapped and with the furniture rearranged, with noisy odometry. Each method's
frames are searched against its map (the product's 32-exemplar shortlist, exact roll scores),
answered per frame (best match; confidence from the card's rule) and by the product's filter
(`ocnn_cli/models/tracking.py`), with the odometry and without.

The filter's settings are chosen per method on validation walks in training scenes (as many
walks a scene as the evaluation's, both conditions; a grid, by the sum of the filtered
answers' mean recall-tolerance, e = 0 and recall at 99% precision, with the odometry and
without), never on the evaluation scenes.
Intervals are percentile bootstraps over walks within scenes (frames of a walk are not
independent); differences are paired on the same walks.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ocnn_cli.descriptors import Embedder, load_embedder
from ocnn_cli.lab.bench.intervals import Interval, bootstrap_ratios, resample_counts
from ocnn_cli.lab.bench.metrics import TOLERANCES
from ocnn_cli.lab.bench.precision_recall import pr_curve, recall_at_precision
from ocnn_cli.lab.bench.sequence_cache import cache_key, load_frames, save_frames
from ocnn_cli.lab.world.datasets import mapping_samples
from ocnn_cli.lab.world.rearrange import rearranged_scene
from ocnn_cli.lab.world.render import Appearance, render_panoramas
from ocnn_cli.lab.world.scenes import TEST_SCENES, VALIDATION_SCENES, Scene, load_scene
from ocnn_cli.lab.world.walks import Walk, noisy_odometry, random_walk
from ocnn_cli.models.openset import NEAR_M, TOP_K, match_features
from ocnn_cli.models.rolls import rotation_from_roll_distances
from ocnn_cli.models.tracking import (
    Emission,
    Exemplars,
    FilterSettings,
    Observation,
    Odometry,
    TrackState,
    advance,
    emission_from_rule,
)

PRECISION = 0.99
STABLE = 5  # a recovery counts once this many answers in a row are right
RENDER_BATCH = 64
# The grid searched on the validation walks (the rest of FilterSettings as it is): the
# emission's tempering (frames are not independent), the step spread, the states kept.
GRID_KEYS = ("emission_scale", "sigma_m", "max_states")
GRID = tuple(dict(zip(GRID_KEYS, values)) for values in itertools.product(
    (0.25, 0.5, 1.0, 2.0), (0.05, 0.1, 0.5), (16, 32)))
KINDS = ("per-frame", "filtered", "filtered, no odometry")


@dataclass(frozen=True)
class SequenceSettings:
    """What decides the walks and maps (a run's size)."""

    walks: int = 20  # a scene
    frames: tuple[int, int] = (60, 150)  # a walk's length is drawn in this range
    kidnapped: float = 0.3  # the share of walks carried once to another room
    validation_walks: int = 20  # a validation scene
    spacing: float = 0.1  # the map's exemplar spacing
    seed: int = 0
    conditions: tuple[str, ...] = ("as-mapped", "rearranged")


@dataclass
class SceneWalks:
    """One scene's map (exemplar positions) and walks (true poses, odometry, looks)."""

    scene: str
    left_out: int  # the room without exemplars
    map_xy: np.ndarray
    map_yaw: np.ndarray
    map_poses: np.ndarray  # (M, 3) to render
    walks: list[Walk]
    odometry: list[np.ndarray]
    looks: list[Appearance]
    rooms: list[np.ndarray]  # per walk, each frame's room (doorways: the room before)


def scene_walks(scene: Scene, n: int, settings: SequenceSettings, rng: np.random.Generator
                ) -> SceneWalks:
    """The scene's map with one room left out, and ``n`` walks of it."""
    left_out = int(rng.integers(len(scene.rooms)))
    mapping = [s for s in mapping_samples(scene, settings.spacing) if s.room != left_out]
    poses = np.array([[s.x, s.y, s.yaw_deg] for s in mapping])
    walks, odometry, looks, rooms = [], [], [], []
    for i in range(n):
        length = int(rng.integers(settings.frames[0], settings.frames[1] + 1))
        kidnap = i < round(settings.kidnapped * n)
        walk = random_walk(scene, rng, length, kidnap=kidnap)
        room = scene.room_at(walk.poses[:, :2])
        for k in range(1, len(room)):  # a doorway belongs to the room the robot came from
            if room[k] < 0:
                room[k] = room[k - 1]
        walks.append(walk)
        odometry.append(noisy_odometry(walk, rng))
        looks.append(Appearance.random(rng))
        rooms.append(room)
    return SceneWalks(scene.id, left_out, poses[:, :2], poses[:, 2], poses, walks, odometry,
                      looks, rooms)


@dataclass
class Frames:
    """One method's answers to one scene's walks in one condition, frame by frame."""

    walk: np.ndarray  # (F,) walk index
    in_map: np.ndarray  # (F,) truth: the frame's room has exemplars
    truth: np.ndarray  # (F,) the nearest exemplar's index
    names: np.ndarray  # (F, K) shortlist, as exemplar indices
    distances: np.ndarray  # (F, K)
    rotations: np.ndarray  # (F, K); NaN without roll
    confidence: np.ndarray  # (F,) the rule's, per frame


def _embed(embedders: list[Embedder], scene: Scene, poses: np.ndarray,
           looks: list[Appearance | None], progress: Callable[[], None]) -> list[np.ndarray]:
    """Each embedder's descriptors of the panoramas at ``poses``, rendered once a size."""
    out: list[list[np.ndarray]] = [[] for _ in embedders]
    sizes = dict.fromkeys(tuple(e.input_size) for e in embedders)
    for start in range(0, len(poses), RENDER_BATCH):
        for size in sizes:
            images = render_panoramas(scene, poses[start:start + RENDER_BATCH], size,
                                      looks[start:start + RENDER_BATCH])
            for i, embedder in enumerate(embedders):
                if tuple(embedder.input_size) == size:
                    out[i].append(embedder.embed(images))
        progress()
    return [np.concatenate(parts) for parts in out]


def shortlists(z: np.ndarray, map_z: np.ndarray, roll: bool, k: int = TOP_K
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each frame's ``k`` nearest exemplars under min-over-rolls distance, best first: their
    indices, distances and rotations (degrees, refined below a bin; NaN without roll)."""
    parts = [_shortlists(z[i:i + 256], map_z, roll, k) for i in range(0, len(z), 256)]
    return tuple(np.concatenate([p[j] for p in parts]) for j in range(3))


def _shortlists(z: np.ndarray, map_z: np.ndarray, roll: bool, k: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = z.shape[1]
    flat = map_z.reshape(len(map_z), -1).astype(np.float64)
    shifts = range(w) if roll else range(1)
    dots = np.stack([np.roll(z, -s, axis=1).reshape(len(z), -1) @ flat.T for s in shifts],
                    axis=2)  # (F, M, R); unit descriptors: d^2 = 2 - 2 dot
    per_roll = np.sqrt(np.clip(2.0 - 2.0 * dots, 0.0, None))
    best = per_roll.min(axis=2)
    k = min(k, best.shape[1])
    top = np.argpartition(best, k - 1, axis=1)[:, :k]
    top = np.take_along_axis(top, np.take_along_axis(best, top, 1).argsort(1, kind="stable"), 1)
    distances = np.take_along_axis(best, top, 1)
    if not roll:
        return top, distances, np.full(top.shape, np.nan)
    rolls = np.take_along_axis(per_roll, top[:, :, None], 1)
    return top, distances, np.asarray(rotation_from_roll_distances(rolls), np.float64)


def method_frames(embedder: Embedder, data: SceneWalks, z: np.ndarray, map_z: np.ndarray
                  ) -> Frames:
    """One method's answers to every frame of the scene's walks, from their descriptors."""
    poses = np.concatenate([w.poses for w in data.walks])
    top, distances, rotations = shortlists(z, map_z, embedder.roll)
    rooms = np.concatenate(data.rooms)
    truth = np.linalg.norm(poses[:, None, :2] - data.map_xy[None], axis=2).argmin(axis=1)
    confidence = np.full(len(z), np.nan)
    if embedder.openset is not None:
        features = match_features(distances, data.map_xy[top], embedder.calibration)
        confidence = embedder.openset.confidence(features)
    walk = np.concatenate([np.full(len(w.poses), i) for i, w in enumerate(data.walks)])
    return Frames(walk, rooms != data.left_out, truth, top, distances, rotations, confidence)


@dataclass
class Answers:
    """One kind of answer per frame: the exemplar index and the confidence."""

    exemplar: np.ndarray
    confidence: np.ndarray


def per_frame(frames: Frames) -> Answers:
    return Answers(frames.names[:, 0], frames.confidence)


def filtered(frames: Frames, data: SceneWalks, emission: Emission, settings: FilterSettings,
             odometry: bool) -> Answers:
    """The product's filter over each walk's frames, its answer each frame."""
    exemplars = Exemplars(np.arange(len(data.map_xy)).astype(str), data.map_xy, data.map_yaw)
    exemplar = np.zeros(len(frames.walk), np.int64)
    confidence = np.zeros(len(frames.walk))
    for i, walk in enumerate(data.walks):
        rows = np.flatnonzero(frames.walk == i)
        state = TrackState()
        for k, row in enumerate(rows):
            moved = Odometry(*map(float, data.odometry[i][k])) if odometry and k else None
            observation = Observation(frames.names[row].astype(str), frames.distances[row],
                                      frames.rotations[row], float(frames.confidence[row]))
            update = advance(state, exemplars, observation, float(walk.times[k]),
                             (1, 2), moved, emission, settings)
            exemplar[row] = int(update.step.names[update.filtered.index])
            confidence[row] = update.filtered.confidence
    return Answers(exemplar, confidence)


# ---------------------------------------------------------------------------- scoring


@dataclass
class Scored:
    """Per-frame scores of one kind of answer: recall-tolerance hits (F, E) and whether the
    answer is right (within 1 m of the truth, in the map)."""

    hits: np.ndarray
    right: np.ndarray
    confidence: np.ndarray


def score(answers: Answers, frames: Frames, map_xy: np.ndarray) -> Scored:
    gap = np.linalg.norm(map_xy[answers.exemplar] - map_xy[frames.truth], axis=1)
    hits = gap[:, None] <= np.asarray(TOLERANCES)[None] + 1e-9
    return Scored(hits & frames.in_map[:, None], (gap <= NEAR_M) & frames.in_map,
                  answers.confidence)


def _per_walk(values: np.ndarray, walk: np.ndarray, n: int) -> np.ndarray:
    return np.stack([np.bincount(walk, weights=values[:, j], minlength=n)
                     for j in range(values.shape[1])], axis=1)


@dataclass
class Pool:
    """Every scene's frames of one condition, with walk ids made global and scenes as
    bootstrap strata (one per walk)."""

    walk: np.ndarray  # (F,)
    strata: np.ndarray  # (W,)
    in_map: np.ndarray  # (F,)
    kidnaps: list[tuple[np.ndarray, int]] = field(default_factory=list)  # (rows, frame)


def recall_intervals(pool: Pool, scored: Scored) -> dict[str, Interval]:
    """Mean recall-tolerance and recall at e = 0 over in-map frames, clustered by walk."""
    n = len(pool.strata)
    denominator = np.bincount(pool.walk, weights=pool.in_map.astype(float), minlength=n)
    mean = _per_walk(scored.hits.mean(axis=1, keepdims=True), pool.walk, n)[:, 0]
    exact = _per_walk(scored.hits[:, :1].astype(float), pool.walk, n)[:, 0]
    both = bootstrap_ratios(np.c_[mean, exact], np.c_[denominator, denominator], pool.strata)
    return {"mean": both[0], "e0": both[1]}


def paired_recall(pool: Pool, a: Scored, b: Scored) -> dict[str, Interval]:
    """a - b at the mean and at e = 0, paired on the same frames, clustered by walk."""
    n = len(pool.strata)
    denominator = np.bincount(pool.walk, weights=pool.in_map.astype(float), minlength=n)
    mean = _per_walk((a.hits.mean(axis=1) - b.hits.mean(axis=1))[:, None], pool.walk, n)[:, 0]
    exact = _per_walk((a.hits[:, 0].astype(float) - b.hits[:, 0])[:, None], pool.walk,
                      n)[:, 0]
    both = bootstrap_ratios(np.c_[mean, exact], np.c_[denominator, denominator], pool.strata)
    return {"mean": both[0], "e0": both[1]}


def _recall_at_precision(scored: Scored, in_map: np.ndarray,
                         weight: np.ndarray | None = None) -> float:
    if np.isnan(scored.confidence).all():
        return float("nan")
    curve = pr_curve(np.nan_to_num(scored.confidence, nan=-1.0), scored.right, in_map, weight)
    return recall_at_precision(curve, PRECISION)


def precision_intervals(pool: Pool, scored: list[Scored]) -> list[Interval]:
    """Recall at 99% precision of each, then of each minus the first, from the same walk
    resamples."""
    counts = resample_counts(pool.strata).astype(float)
    point = [_recall_at_precision(s, pool.in_map) for s in scored]
    draws = np.array([[_recall_at_precision(s, pool.in_map, c[pool.walk]) for s in scored]
                      for c in counts])
    out = []
    for j in range(len(scored)):
        low, high = np.nanpercentile(draws[:, j], [2.5, 97.5])
        out.append(Interval(point[j], float(low), float(high)))
    for j in range(1, len(scored)):
        d = draws[:, j] - draws[:, 0]
        low, high = np.nanpercentile(d, [2.5, 97.5])
        out.append(Interval(point[j] - point[0], float(low), float(high)))
    return out


def recovery(pool: Pool, scored: Scored) -> np.ndarray:
    """Frames from each kidnap until ``STABLE`` answers in a row are right (in the map);
    a walk that ends first counts its remaining frames (a lower bound)."""
    out = []
    for rows, at in pool.kidnaps:
        right = scored.right[rows[at:]] | ~pool.in_map[rows[at:]]
        run = np.convolve(right.astype(int), np.ones(STABLE, int), "valid") == STABLE
        out.append(int(np.argmax(run)) if run.any() else len(right))
    return np.asarray(out)


# ---------------------------------------------------------------------------- the run


def render_split(scenes: list[str], walks: int, settings: SequenceSettings,
                 ) -> list[SceneWalks]:
    rng = np.random.default_rng(settings.seed)
    return [scene_walks(load_scene(s), walks, settings, rng) for s in scenes]


def answer_split(embedders: list[Embedder], split: list[SceneWalks],
                 conditions: tuple[str, ...], seed: int, progress: Callable[[], None]
                 ) -> list[dict[str, list[Frames]]]:
    """Every method's frames, per condition: each scene's map and walks rendered once (as
    mapped, or rearranged) and embedded by every method."""
    out: list[dict[str, list[Frames]]] = [{c: [] for c in conditions} for _ in embedders]
    for data in split:
        scene = load_scene(data.scene)
        maps = _embed(embedders, scene, data.map_poses, [None] * len(data.map_poses), progress)
        poses = np.concatenate([w.poses for w in data.walks])
        looks = [look for walk, look in zip(data.walks, data.looks) for _ in walk.poses]
        for condition in conditions:
            seen = scene if condition == "as-mapped" else rearranged_scene(data.scene, seed)
            frames = _embed(embedders, seen, poses, looks, progress)
            for i, embedder in enumerate(embedders):
                out[i][condition].append(method_frames(embedder, data, frames[i], maps[i]))
    return out


def pool(split: list[SceneWalks], frames: list[Frames]) -> Pool:
    walk, strata, in_map, kidnaps = [], [], [], []
    offset, start = 0, 0
    for data, f in zip(split, frames):
        walk.append(f.walk + offset)
        strata += [data.scene] * len(data.walks)
        in_map.append(f.in_map)
        for i, w in enumerate(data.walks):
            if w.kidnap is not None:
                kidnaps.append((start + np.flatnonzero(f.walk == i), w.kidnap))
        offset += len(data.walks)
        start += len(f.walk)
    return Pool(np.concatenate(walk), np.asarray(strata), np.concatenate(in_map), kidnaps)


def run_kind(kind: str, split: list[SceneWalks], frames: list[Frames], emission: Emission,
             settings: FilterSettings) -> tuple[Scored, list[Answers]]:
    """One kind of answer over the split's scenes, scored and pooled."""
    answers = []
    for data, f in zip(split, frames):
        if kind == "per-frame":
            answers.append(per_frame(f))
        else:
            answers.append(filtered(f, data, emission, settings, kind == "filtered"))
    scored = [score(a, f, d.map_xy) for a, f, d in zip(answers, frames, split)]
    return Scored(np.concatenate([s.hits for s in scored]),
                  np.concatenate([s.right for s in scored]),
                  np.concatenate([s.confidence for s in scored])), answers


def validation_scores(split: list[SceneWalks], frames: list[Frames], kind: str,
                      emission: Emission, settings: FilterSettings) -> dict[str, float]:
    """One kind of answer's mean recall-tolerance, e = 0 and recall at 99% precision over
    the in-map frames of ``split`` (point estimates), and the sum the choice is made by."""
    scored, _ = run_kind(kind, split, frames, emission, settings)
    in_map = np.concatenate([f.in_map for f in frames])
    out = {"mean": float(scored.hits[in_map].mean()), "e0": float(scored.hits[in_map, 0].mean()),
           "recall_at_99": _recall_at_precision(scored, in_map)}
    out["score"] = out["mean"] + out["e0"] + np.nan_to_num(out["recall_at_99"])
    return out


def choose_settings(split: list[SceneWalks], frames: list[Frames], emission: Emission
                    ) -> tuple[FilterSettings, list[dict], dict[str, float]]:
    """The grid's best settings by the filtered answers' validation score (the sum of the
    mean recall-tolerance, e = 0 and recall at 99% precision, with the odometry and without:
    one setting serves both); every setting's scores, and the per-frame answers'."""
    tried = []
    for values in GRID:
        settings = dataclasses.replace(FilterSettings(), **values)
        kinds = {kind: validation_scores(split, frames, kind, emission, settings)
                 for kind in KINDS[1:]}
        tried.append({**values, **kinds, "score": sum(k["score"] for k in kinds.values())})
    best = max(tried, key=lambda t: t["score"])
    chosen = dataclasses.replace(FilterSettings(), **{k: best[k] for k in GRID_KEYS})
    return chosen, tried, validation_scores(split, frames, "per-frame", emission, chosen)


def load(name: str) -> tuple[Embedder, Emission]:
    embedder = load_embedder(name)
    emission = emission_from_rule(embedder.openset)
    if emission is None:
        raise ValueError(f"{name}: the model has no 'not in the map' rule to calibrate the "
                         "filter (ocnn train open-set)")
    return embedder, emission


@dataclass
class SequenceResult:
    """What `ocnn bench --metric sequence` reports: per method and condition, each kind's
    intervals; the settings chosen on validation; a walk's answers for the figure."""

    payload: dict
    figure: dict | None = None


def _condition_result(split: list[SceneWalks], frames: list[Frames], emission: Emission,
                      settings: FilterSettings) -> tuple[dict, dict[str, list[Answers]]]:
    p = pool(split, frames)
    scored, answers = {}, {}
    for kind in KINDS:
        scored[kind], answers[kind] = run_kind(kind, split, frames, emission, settings)
    precision = precision_intervals(p, [scored[k] for k in KINDS])
    out = {"frames": int(len(p.walk)), "in_map_frames": int(p.in_map.sum()),
           "walks": int(len(p.strata)), "kidnaps": len(p.kidnaps), "kinds": {}}
    for j, kind in enumerate(KINDS):
        frames_to_recover = recovery(p, scored[kind])
        entry = {k: v.to_dict() for k, v in recall_intervals(p, scored[kind]).items()}
        entry["recall_at_99"] = precision[j].to_dict()
        entry["recovery_frames"] = {
            "median": float(np.median(frames_to_recover)) if len(frames_to_recover) else None,
            "p90": float(np.percentile(frames_to_recover, 90)) if len(frames_to_recover)
            else None}
        if j:
            entry["minus_per_frame"] = {
                **{k: v.to_dict() for k, v in
                   paired_recall(p, scored[kind], scored["per-frame"]).items()},
                "recall_at_99": precision[len(KINDS) + j - 1].to_dict()}
        out["kinds"][kind] = entry
    return out, answers


def run_sequence(names: list[str], settings: SequenceSettings = SequenceSettings(),
                 on_stage: Callable[[str], None] | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 cache: Path | None = None) -> SequenceResult:
    """Validation walks in training scenes choose each method's filter settings; then the
    evaluation scenes' walks are answered per frame and filtered, in each condition. With
    ``cache``, the answered frames are kept there and read back on a later run with the same
    settings and models (`sequence_cache`)."""
    stage = on_stage or (lambda text: None)
    stage("walks and maps")
    validation = render_split(list(VALIDATION_SCENES), settings.validation_walks, settings)
    evaluation = render_split(list(TEST_SCENES), settings.walks,
                              dataclasses.replace(settings, seed=settings.seed + 1))
    batches = sum(-(-len(d.map_poses) // RENDER_BATCH) + len(settings.conditions) * -(-sum(
        len(w.poses) for w in d.walks) // RENDER_BATCH) for d in [*validation, *evaluation])
    done = [0]

    def tick() -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], batches)

    loaded = [load(name) for name in names]
    embedders = [embedder for embedder, _ in loaded]

    def answered(split: list[SceneWalks], label: str) -> list[dict[str, list[Frames]]]:
        key = cache_key(settings=dataclasses.asdict(settings), split=label,
                        scenes=[d.scene for d in split],
                        models=[(e.name, e.sha256) for e in embedders])
        path = None if cache is None else cache / f"sequence-{label}-{key}.npz"
        if path is not None and path.exists():
            stage(f"{label} walks: the kept frames ({path})")
            return load_frames(path, Frames, len(embedders), settings.conditions, len(split))
        stage(f"{label} walks ({', '.join(d.scene for d in split)})")
        out = answer_split(embedders, split, settings.conditions, settings.seed, tick)
        if path is not None:
            save_frames(path, out)
        return out

    valid = answered(validation, "validation")
    frames = answered(evaluation, "evaluation")
    stage("the filter's settings on validation, then the evaluation walks")
    return score_all(names, [e for _, e in loaded], settings, validation, evaluation, valid,
                     frames)


def score_all(names: list[str], emissions: list[Emission], settings: SequenceSettings,
              validation: list[SceneWalks], evaluation: list[SceneWalks],
              valid: list[dict[str, list[Frames]]], frames: list[dict[str, list[Frames]]]
              ) -> SequenceResult:
    """Each method's settings chosen on its validation frames, then its evaluation frames
    answered per frame and filtered, scored per condition."""
    payload: dict = {"settings": dataclasses.asdict(settings), "methods": {},
                     "validation_scenes": [d.scene for d in validation],
                     "evaluation_scenes": [d.scene for d in evaluation],
                     "left_out_rooms": {d.scene: d.left_out for d in evaluation}}
    figure = None
    for i, (name, emission) in enumerate(zip(names, emissions)):
        chosen, tried, own = choose_settings(
            [d for _ in settings.conditions for d in validation],
            [f for c in settings.conditions for f in valid[i][c]], emission)
        entry = {"emission": dataclasses.asdict(emission),
                 "filter_settings": dataclasses.asdict(chosen), "validation": tried,
                 "validation_per_frame": own,
                 "conditions": {}}
        for condition in settings.conditions:
            entry["conditions"][condition], answers = _condition_result(
                evaluation, frames[i][condition], emission, chosen)
            if figure is None:
                figure = _figure_walk(evaluation[0], frames[i][condition][0], answers, name,
                                      condition)
        payload["methods"][name] = entry
    return SequenceResult(payload, figure)


def _figure_walk(data: SceneWalks, frames: Frames, answers: dict[str, list[Answers]],
                 name: str, condition: str) -> dict:
    """The first kidnapped walk of the first scene (or its first walk), for the figure."""
    index = next((i for i, w in enumerate(data.walks) if w.kidnap is not None), 0)
    rows = np.flatnonzero(frames.walk == index)
    return {"scene": data.scene, "method": name, "condition": condition,
            "left_out": data.left_out, "truth": data.walks[index].poses[:, :2],
            "kidnap": data.walks[index].kidnap, "map_xy": data.map_xy,
            **{kind: data.map_xy[answers[kind][0].exemplar[rows]]
               for kind in ("per-frame", "filtered")}}
