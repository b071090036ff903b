"""The runtime's answers against torch's, on the dense evaluation maps.

    .venv/bin/python benchmarks/agreement.py [--data SPLIT_FOLDER] [--model ocnn-clcr]
        [--queries-per-room 40]

(from the repository root.) ``--data`` names a rendered split (the whole evaluation split:
``ocnn-data/test-128x256-seed0-s0.1-l4-r500-d3-nfov256-rearranged``); without it,
`benchmarks/query.py`'s `LATENCY_SPLIT` (or --queries-per-room) is rendered into
./ocnn-data/ if missing. For every scene (a map with an exemplar every 0.1 m) and query
condition (as mapped, rearranged: whichever the split has), each backend embeds the map
and the queries (cached as benchmarks/band_shortlist.py caches them); reported: the share of
queries whose best exemplar is the same, the largest descriptor difference, the largest
difference in the best feature distance and the rotation, and each backend's
recall-tolerance (the bench's metric: the best exemplar within e of the true closest place,
e = 0 .. 1 m) with the largest difference between the two in points.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np
from band_shortlist import CONDITIONS, embedded
from ocnn_cli.models.rolls import feature_distance, relative_rotation_deg
from query import LATENCY_SPLIT

from ocnn_cli.descriptors import DEFAULT_MODEL, load_embedder
from ocnn_cli.lab.bench.evalset import ensure_test_split
from ocnn_cli.lab.bench.metrics import TOLERANCES, ground_truth_places, recall_tolerance
from ocnn_cli.threads import DEFAULT_THREADS, limit_threads

BACKENDS = ("onnx", "torch")


def nearest(zq: np.ndarray, ze: np.ndarray, roll: bool) -> tuple[np.ndarray, np.ndarray]:
    """Each query's best exemplar and its feature distance, 256 queries at a time."""
    best, distance = [], []
    for start in range(0, len(zq), 256):
        d = feature_distance(zq[start : start + 256], ze, roll=roll)
        best.append(d.argmin(axis=1))
        distance.append(d[np.arange(len(d)), best[-1]])
    return np.concatenate(best), np.concatenate(distance)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="a rendered split's folder")
    parser.add_argument("--model", default=DEFAULT_MODEL)
    parser.add_argument("--queries-per-room", type=int, default=LATENCY_SPLIT.queries_per_room)
    parser.add_argument("--cache", type=Path, default=Path(".cache/embedded"))
    parser.add_argument("--scenes", nargs="+", help="only these scenes of the split (all)")
    args = parser.parse_args()
    limit_threads(DEFAULT_THREADS)
    if args.data is None:
        split = dataclasses.replace(LATENCY_SPLIT, queries_per_room=args.queries_per_room)
        data = ensure_test_split(None, split)
    else:
        data = ensure_test_split(args.data)
    embedders = {b: load_embedder(args.model, backend=b) for b in BACKENDS}
    roll = embedders["onnx"].roll
    same = total = 0
    gaps = {"descriptor": 0.0, "best feature distance": 0.0, "rotation (deg)": 0.0}
    # condition -> backend -> queries correct at each tolerance; condition -> queries
    correct: dict[str, dict[str, np.ndarray]] = {}
    counts: dict[str, int] = {}
    start = time.perf_counter()
    for scene in sorted(d for d in data.iterdir() if (d / "mapping").is_dir()
                        and (args.scenes is None or d.name in args.scenes)):
        cache = args.cache / data.name / args.model / scene.name
        exemplars = embedded(embedders, scene / "mapping", cache)
        for condition in (c for c in CONDITIONS if (scene / c).is_dir()):
            queries = embedded(embedders, scene / condition, cache)
            truth = ground_truth_places(queries["onnx"][1], exemplars["onnx"][1])
            best, best_d = {}, {}
            for backend in BACKENDS:
                best[backend], best_d[backend] = nearest(queries[backend][0],
                                                         exemplars[backend][0], roll)
                xy = exemplars[backend][1]
                here = correct.setdefault(condition, {})
                here[backend] = here.get(backend, 0) + recall_tolerance(
                    xy[best[backend]], xy[truth]) * len(truth)
            counts[condition] = counts.get(condition, 0) + len(truth)
            gaps["best feature distance"] = max(gaps["best feature distance"], float(
                np.abs(best_d["onnx"] - best_d["torch"]).max()))
            for group in (exemplars, queries):
                gaps["descriptor"] = max(gaps["descriptor"], float(
                    np.abs(group["onnx"][0] - group["torch"][0]).max()))
            agree = best["onnx"] == best["torch"]
            if roll:
                picked = exemplars["torch"][0][best["torch"][agree]]
                turns = [np.diagonal(relative_rotation_deg(queries[b][0][agree], picked))
                         for b in BACKENDS]
                diff = np.abs(turns[0] - turns[1])
                diff = np.minimum(diff, 360 - diff)
                gaps["rotation (deg)"] = max(gaps["rotation (deg)"], float(diff.max(initial=0)))
            same += int(agree.sum())
            total += len(agree)
            print(f"{scene.name} {condition}: {int(agree.sum())}/{len(agree)} queries with the "
                  f"same best exemplar ({len(exemplars['onnx'][0])} exemplars)", flush=True)
    print(f"\n{args.model} on {data.name}: same best exemplar for {same}/{total} queries "
          f"({100 * same / total:.3f}%); in {time.perf_counter() - start:.0f} s, load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    for name, gap in gaps.items():
        print(f"  largest {name} difference: {gap:.2e}")
    print("\nrecall-tolerance (%), e = " + " ".join(f"{e:g}" for e in TOLERANCES) + " m; mean")
    for condition, by_backend in correct.items():
        shares = {b: 100 * by_backend[b] / counts[condition] for b in BACKENDS}
        for backend, share in shares.items():
            print(f"  {condition:24s} {backend:5s} " + " ".join(f"{v:5.1f}" for v in share)
                  + f"; {share.mean():.2f}")
        moved = np.abs(shares["onnx"] - shares["torch"])
        print(f"  {condition:24s} moved by at most {moved.max():.3f} points (the mean by "
              f"{abs(shares['onnx'].mean() - shares['torch'].mean()):.3f})")


if __name__ == "__main__":
    main()
