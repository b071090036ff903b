"""Choosing the second stage's settings (ocnn_cli/rerank.py) on a validation split.

    .venv/bin/python benchmarks/rerank_choice.py --data VALIDATION_SPLIT [--models ocnn-clcr
        netvlad] [--queries 150] [--cache DIR]

Each scene's exemplars and (a sample of ``--queries`` a room's worth, per condition) queries
are embedded once with their fine maps (cached in ``--cache``); the coarse shortlist is the
exact min-over-rolls ranking the map's search gives, and every setting of the grid is then
applied with the product's own `reorder`. Printed per model and condition: exact recall
(e = 0), mean recall-tolerance, recall at 0.5 m in each distance bin, and the
median rotation error of the answers within 1 m, for the single stage and each setting;
the chosen one (the best e = 0 among the settings whose mean is not below the single stage's
and whose distance bins each lose at most 0.5 point, on both conditions) last. With
``--pool`` the models are seeds of one recipe, and the rule chooses once more on their
average.
Never run it on the evaluation split: its settings would then be fitted to what they score.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
from ocnn_cli.db.store import Hit
from ocnn_cli.models.images import load_panorama
from ocnn_cli.models.poses import read_poses
from ocnn_cli.models.rolls import feature_distance, roll_distances, rotation_from_roll_distances

from ocnn_cli.descriptors import load_embedder
from ocnn_cli.lab.bench.metrics import (
    DISTANCE_BINS,
    TOLERANCES,
    angle_error_deg,
    correct_within,
    distance_bin,
    ground_truth_places,
)
from ocnn_cli.lab.bench.recall import QUERY_FOLDERS, Condition, split_conditions
from ocnn_cli.rerank import RerankSettings, encode, reorder, settings_for

SHORTLIST = 32


def _embed(embedder, folder: Path, names: list[str], cache: Path) -> tuple[np.ndarray, ...]:
    if cache.exists():
        stored = np.load(cache)
        return stored["z"], stored["fine"]
    z, fine = [], []
    for start in range(0, len(names), 64):
        images = [load_panorama(folder / n, False, embedder.input_size)
                  for n in names[start : start + 64]]
        a, b = embedder.embed_with_fine(images)
        z.append(a)
        fine.append(b.astype(np.float16))
        print(f"  {folder}: {start + len(images)}/{len(names)}", flush=True)
    z, fine = np.concatenate(z), np.concatenate(fine)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, z=z, fine=fine)
    return z, fine


def _projection(model: str):
    """The fine maps' cells through the O-CNN's own projection, renormalised."""
    from ocnn_cli.models.zoo import load_model

    weight = load_model(model)[0].project.weight.detach().numpy().astype(np.float32)

    def project(fine: np.ndarray) -> np.ndarray:
        n, w, values = fine.shape
        cells = fine.astype(np.float32).reshape(n, w, -1, weight.shape[1]) @ weight.T
        cells /= np.linalg.norm(cells, axis=3, keepdims=True).clip(1e-12)
        return (cells / np.sqrt(w * cells.shape[2])).reshape(n, w, -1)

    return project


def _sample(names: list[str], poses, per_room: int, seed: int = 0) -> list[str]:
    rng = np.random.default_rng(seed)
    rooms: dict[str, list[str]] = {}
    for n in names:
        rooms.setdefault(poses[n].room, []).append(n)
    picked = [n for room in sorted(rooms) for n in
              rng.permutation(rooms[room])[:per_room].tolist()]
    return sorted(picked)


def _shortlists(embedder, zq: np.ndarray, ze: np.ndarray) -> list[list[Hit]]:
    out = []
    for q in zq:
        if embedder.roll:
            rolls = roll_distances(q[None], ze)[0]  # (N, w)
            best = rolls.min(axis=1)
        else:
            best = feature_distance(q[None], ze, roll=False)[0]
            rolls = best[:, None]
        top = np.lexsort((np.arange(len(best)), best))[:SHORTLIST]
        out.append([Hit(int(i), float(best[i]), int(rolls[i].argmin()), rolls[i])
                    for i in top])
    return out


def _score(answers: np.ndarray, q_xy, m_xy, truth, rotations, q_yaw, m_yaw) -> dict:
    error = np.linalg.norm(m_xy[answers] - m_xy[truth], axis=1)
    near = np.linalg.norm(q_xy - m_xy[truth], axis=1)
    correct = correct_within(error, TOLERANCES)
    bins = distance_bin(near, DISTANCE_BINS)
    ok = correct_within(error, (0.5,))[:, 0]
    judged = near <= 1.0
    rotation_error = angle_error_deg(rotations[judged], (m_yaw[answers] - q_yaw)[judged]) \
        if rotations is not None else np.array([np.nan])
    return {"e0": correct[:, 0].mean() * 100, "mean": correct.mean() * 100,
            "bins": [ok[bins == b].mean() * 100 for b in range(len(DISTANCE_BINS))],
            "rotation": float(np.nanmedian(rotation_error))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--models", nargs="+", default=["ocnn-clcr", "netvlad"])
    parser.add_argument("--queries", type=int, default=100, help="queries a room")
    parser.add_argument("--cache", type=Path, default=Path("runs/rerank-choice"))
    parser.add_argument("--product", action="store_true",
                        help="score only the product's settings for each model (settings_for)")
    parser.add_argument("--pool", action="store_true",
                        help="the models are seeds of one recipe: the rule also chooses on "
                        "their average (every figure averaged over the models)")
    parser.add_argument("--project", action="store_true",
                        help="O-CNN only: compare the cells through the model's own 1x1 "
                        "projection (C -> d / rows channels), a map 2.5x smaller")
    args = parser.parse_args()
    conditions = split_conditions(args.data)
    scenes = sorted(s for s in args.data.iterdir() if (s / "mapping" / "poses.csv").exists())
    grid = [RerankSettings(depth, weight, radius, tolerance) for depth, weight, radius, tolerance
            in itertools.product((5, 10, 20), (0.5, 1.0, 2.0, None), (None, 0.3, 0.5), (0, 1))]
    pooled: list[dict] = []
    for model in args.models:
        embedder = load_embedder(model)
        settings_grid = [settings_for(embedder.meta.get("variant"))] if args.product else grid
        compress = _projection(model) if args.project else None
        results: dict[tuple, dict[Condition, dict]] = {}
        for condition in conditions:
            parts: dict = {"single": []} | {s: [] for s in settings_grid}
            maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
            for scene in scenes:
                m_poses = read_poses(scene / "mapping" / "poses.csv")
                m_names = list(m_poses)
                folder = scene / QUERY_FOLDERS[condition]
                q_poses = read_poses(folder / "poses.csv")
                q_names = _sample(list(q_poses), q_poses, args.queries)
                cache = args.cache / model / scene.name
                ze, fe = _embed(embedder, scene / "mapping", m_names, cache / "mapping.npz")
                zq, fq = _embed(embedder, folder, q_names, cache / f"{condition.value}.npz")
                if compress is not None:
                    fe, fq = compress(fe), compress(fq)
                fe = encode(fe).reshape(fe.shape)  # as the map keeps them
                m_xy = np.array([[m_poses[n].x, m_poses[n].y] for n in m_names])
                q_xy = np.array([[q_poses[n].x, q_poses[n].y] for n in q_names])
                m_yaw = np.array([m_poses[n].yaw_deg for n in m_names])
                q_yaw = np.array([q_poses[n].yaw_deg for n in q_names])
                truth = ground_truth_places(q_xy, m_xy)
                lists = _shortlists(embedder, zq, ze)
                single = np.array([h[0].id for h in lists])
                rot = (np.array([rotation_from_roll_distances(h[0].roll_distances)
                                 for h in lists]) if embedder.roll else None)
                parts["single"].append((single, rot, q_xy, truth, q_yaw))
                for settings in settings_grid:
                    answers, rotations = [], []
                    for hits, qf in zip(lists, fq):
                        ids = [h.id for h in hits]
                        n = min(settings.depth, len(hits))
                        done = reorder(hits, m_xy[ids], qf, fe[ids[:n]], settings)
                        answers.append(ids[done.order[0]])
                        rotations.append(done.rotation_deg(int(done.order[0])))
                    parts[settings].append((np.array(answers), np.array(rotations, float),
                                            q_xy, truth, q_yaw))
                maps[scene.name] = (m_xy, m_yaw)
            for key, chunks in parts.items():
                merged = [
                    _score(a, qx, *maps[s.name][:1], t, r, qy, maps[s.name][1])
                    for (a, r, qx, t, qy), s in zip(chunks, scenes)]
                weights = np.array([len(c[0]) for c in chunks], float)
                results.setdefault(key, {})[condition] = {
                    k: (np.average([m[k] for m in merged], axis=0, weights=weights)
                        if k != "rotation" else float(np.median([m[k] for m in merged])))
                    for k in merged[0]}
        _report(model, results, conditions)
        pooled.append(results)
    if args.pool:
        _report(f"average of {len(pooled)}", _average(pooled), conditions)


def _average(runs: list[dict]) -> dict:
    """Each setting's figures averaged over the runs (the rotation: the medians' mean)."""
    return {key: {c: {k: np.mean([r[key][c][k] for r in runs], axis=0)
                      for k in runs[0][key][c]} for c in runs[0][key]}
            for key in runs[0]}


def _report(model: str, results: dict, conditions: list[Condition]) -> None:
    single = results["single"]

    def line(key, row) -> str:
        cells = " | ".join(
            f"{row[c]['e0']:5.1f} {row[c]['mean']:5.1f} "
            + "/".join(f"{b:.1f}" for b in row[c]["bins"])
            + f" rot {row[c]['rotation']:.2f}" for c in conditions)
        return f"{model} {key}: {cells}"

    print(line("single", single))
    keep = []
    for key, row in results.items():
        if key == "single":
            continue
        print(line(key, row))
        safe = all(row[c]["mean"] >= single[c]["mean"] and all(
            b >= s - 0.5 for b, s in zip(row[c]["bins"],
                                        single[c]["bins"])) for c in conditions)
        if safe:
            keep.append((min(row[c]["e0"] for c in conditions), key))
    if keep:
        print(f"{model} chosen: {max(keep, key=lambda k: k[0])[1]}")
    else:
        print(f"{model} chosen: none (no setting keeps the mean and the near bins)")


if __name__ == "__main__":
    main()
