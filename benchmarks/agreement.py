"""The runtime's answers against torch's, on the dense evaluation maps.

    .venv/bin/python benchmarks/agreement.py [--model ocnn-clcr] [--queries-per-room 40]

(from the repository root: the split renders into ./ocnn-data/, as for query.py)

For every scene of the evaluation split (maps with an exemplar every 0.1 m, the protocol's
localization queries; `benchmarks/query.py`'s `LATENCY_SPLIT` unless --queries-per-room
changes it), each backend embeds the map and the queries; reported: the share of queries
whose best exemplar is the same, the largest descriptor difference, and the largest
difference in the best feature distance and the rotation.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np
from ocnn_cli.models.images import load_panorama
from ocnn_cli.models.poses import read_poses
from ocnn_cli.models.rolls import feature_distance, relative_rotation_deg
from query import LATENCY_SPLIT

from ocnn_cli.descriptors import DEFAULT_MODEL, load_embedder
from ocnn_cli.lab.bench.evalset import ensure_test_split
from ocnn_cli.threads import DEFAULT_THREADS, limit_threads


def embed_folder(embedders: dict, folder) -> dict[str, np.ndarray]:
    names = list(read_poses(folder / "poses.csv"))
    images = [load_panorama(folder / name) for name in names]
    return {backend: e.embed(images) for backend, e in embedders.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=DEFAULT_MODEL)
    parser.add_argument("--queries-per-room", type=int, default=LATENCY_SPLIT.queries_per_room)
    args = parser.parse_args()
    limit_threads(DEFAULT_THREADS)
    split = dataclasses.replace(LATENCY_SPLIT, queries_per_room=args.queries_per_room)
    data = ensure_test_split(None, split)
    embedders = {b: load_embedder(args.model, backend=b) for b in ("onnx", "torch")}
    roll = embedders["onnx"].roll
    same = total = 0
    gaps = {"descriptor": 0.0, "best feature distance": 0.0, "rotation (deg)": 0.0}
    start = time.perf_counter()
    for scene in sorted(d for d in data.iterdir() if (d / "mapping").is_dir()):
        exemplars = embed_folder(embedders, scene / "mapping")
        queries = embed_folder(embedders, scene / "localization")
        best = {}
        for backend in embedders:
            distances = feature_distance(queries[backend], exemplars[backend], roll=roll)
            best[backend] = distances.argmin(axis=1)
            rows = np.arange(len(distances))
            best_d = distances[rows, best[backend]]
            if backend == "onnx":
                onnx_d = best_d
            else:
                gaps["best feature distance"] = max(gaps["best feature distance"],
                                                    float(np.abs(onnx_d - best_d).max()))
        for group in (exemplars, queries):
            gaps["descriptor"] = max(gaps["descriptor"],
                                     float(np.abs(group["onnx"] - group["torch"]).max()))
        agree = best["onnx"] == best["torch"]
        if roll:
            picked = exemplars["torch"][best["torch"][agree]]
            turns = [np.diagonal(relative_rotation_deg(queries[b][agree], picked))
                     for b in embedders]
            diff = np.abs(turns[0] - turns[1])
            diff = np.minimum(diff, 360 - diff)
            gaps["rotation (deg)"] = max(gaps["rotation (deg)"], float(diff.max(initial=0)))
        same += int(agree.sum())
        total += len(agree)
        print(f"{scene.name}: {int(agree.sum())}/{len(agree)} queries with the same best "
              f"exemplar ({len(exemplars['onnx'])} exemplars)", flush=True)
    print(f"\n{args.model}: same best exemplar for {same}/{total} queries "
          f"({100 * same / total:.2f}%); in {time.perf_counter() - start:.0f} s, load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    for name, gap in gaps.items():
        print(f"  largest {name} difference: {gap:.2e}")


if __name__ == "__main__":
    main()
