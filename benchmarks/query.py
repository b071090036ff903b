"""Query latency by stage, and `map build` throughput, with the shipped default model.

    .venv/bin/python benchmarks/query.py [--model ocnn-clcr] [--queries 200] [--search]
        [--backends onnx torch] [--rerank none auto] [--data SPLIT_FOLDER]

Warm per-query latency is measured through `Localizer.query` (what the CLI, the service and
the API run, with its lock and freshness check) and split into its stages: decode (read +
validate the file, at reduced size), prepare (resize, to an array), network (one forward
pass), search (the roll key's shortlist re-scored at all rolls, the rows read), rerank (the
second stage: the shortlist's fine descriptors read and compared, ocnn_cli/rerank.py) and
answer (rotation, "not in the map"), on a dense split's home-11 (``--data``, else
`LATENCY_SPLIT`, rendered into ./ocnn-data/ if missing);
each backend (models/runtime.py: ONNX Runtime, torch) and each ``--rerank`` value on the same
map and queries, interleaved query by query (back to back in one run, so that a load that
comes and goes is shared alike).
``--search`` then runs benchmarks/search.py for search latency and recall@1 at 10k-1M
synthetic descriptors.
All times are medians on this machine, measured in one run.
"""

# ruff: noqa: E402  (the thread count is set before the libraries that read it load)
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ocnn_cli.threads import DEFAULT_THREADS, limit_threads

limit_threads(DEFAULT_THREADS)  # as `ocnn` does, before FAISS's OpenMP loads and reads it

import numpy as np
from ocnn_cli.models.poses import read_poses
from ocnn_cli.models.runtime import BACKENDS

from ocnn_cli.descriptors import DEFAULT_MODEL, Embedder, load_embedder
from ocnn_cli.lab.bench.evalset import ensure_test_split
from ocnn_cli.lab.world.protocol import TestSplit
from ocnn_cli.localize import Localizer
from ocnn_cli.mapping import build_map
from ocnn_cli.panorama import folder_images
from ocnn_cli.timing import STAGES

# The protocol's dense maps (0.1 m), without the NFoV views and the rearranged condition that
# latency does not need: about a minute to render, where the whole evaluation split takes 20+.
LATENCY_SPLIT = TestSplit(queries_per_room=40, nfov_size=0)


def _ms(samples: list[float]) -> str:
    a = np.asarray(samples) * 1000
    p10, p90 = np.percentile(a, [10, 90])
    return f"{np.median(a):7.2f} ms (p10 {p10:.2f}, p90 {p90:.2f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=DEFAULT_MODEL)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--scene", default="home-11")
    parser.add_argument("--search", action="store_true", help="also run benchmarks/search.py")
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument("--data", type=Path, help="a rendered split's folder (every scene's "
                        "mapping path is built; --scene's is queried)", default=None)
    parser.add_argument("--rerank", nargs="+", default=["none", "auto"],
                        help="the second stage's settings to time side by side")
    args = parser.parse_args()

    data = ensure_test_split(args.data, LATENCY_SPLIT)
    measure({b: load_embedder(args.model, backend=b) for b in args.backends}, data, args.scene,
            args.queries, args.rerank)
    print(f"\nload average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs at the end")
    if args.search:
        here = Path(__file__).resolve().parent
        subprocess.run([sys.executable, str(here / "search.py"), "--sizes", "10000", "100000",
                        "1000000"], check=True)


def measure(embedders: dict[str, Embedder], data: Path, scene: str, queries: int,
            reranks: list[str]) -> None:
    """Each backend's map build throughput (one after the other), then its warm query
    latency by stage for each of ``reranks``: the backends' Localizers open side by side on
    one map, asked in turn query by query."""
    mapping_dir = data / scene / "mapping"
    queries_dir = data / scene / "localization"
    all_mapping = [d / "mapping" for d in sorted(data.iterdir()) if (d / "mapping").is_dir()]
    count = sum(len(folder_images(d).files) for d in all_mapping)
    with tempfile.TemporaryDirectory() as tmp:
        builds = {}
        for backend, embedder in embedders.items():
            start = time.perf_counter()
            for i, folder in enumerate(all_mapping):
                build_map(folder, Path(tmp) / f"build-{backend}-{i}", embedder)
            builds[backend] = time.perf_counter() - start
        map_path = Path(tmp) / "map"
        build_map(mapping_dir, map_path, next(iter(embedders.values())))
        names = list(read_poses(queries_dir / "poses.csv"))[:queries]
        keys = (*STAGES, "total")
        stages = {(b, r): {key: [] for key in keys} for b in embedders for r in reranks}
        decided = dict.fromkeys(stages, 0)
        localizers = {b: Localizer.open(map_path, e) for b, e in embedders.items()}
        try:
            for warm, name in enumerate(["warm-up"] * 5 + names):
                path = queries_dir / (names[0] if name == "warm-up" else name)
                for backend, localizer in localizers.items():
                    for rerank in reranks:
                        timings: dict[str, float] = {}
                        start = time.perf_counter()
                        answer = localizer.query(path, top_k=5, timings=timings, rerank=rerank)
                        timings["total"] = time.perf_counter() - start
                        if warm >= 5:
                            decided[backend, rerank] += answer.decided_by == "rerank"
                            for key, values in stages[backend, rerank].items():
                                values.append(timings[key])
            info = next(iter(localizers.values())).info()
        finally:
            for localizer in localizers.values():
                localizer.close()
    for backend, embedder in embedders.items():
        print(f"\nmodel {embedder.name} ({embedder.input_size[0]}x{embedder.input_size[1]} input, "
              f"{embedder.w}x{embedder.d} descriptor) on {type(embedder.network).__name__}, "
              f"{DEFAULT_THREADS} thread")
        print(f"map build: {count} panoramas in {builds[backend]:.1f} s = "
              f"{count / builds[backend]:.1f} panoramas/s (read, validate, embed, atomic adds)")
        print(f"warm per-query latency over {len(names)} queries (Localizer.query), map of "
              f"{info['exemplars']} exemplars ({info['index']}), the backends asked in turn:")
        for rerank in reranks:
            print(f" --rerank {rerank} (answers the re-rank decided: {decided[backend, rerank]}):")
            for key, values in stages[backend, rerank].items():
                print(f"  {key:<10} {_ms(values)}")
        if len(reranks) > 1:
            base = np.asarray(stages[backend, reranks[0]]["total"])
            for rerank in reranks[1:]:
                extra = (np.asarray(stages[backend, rerank]["total"]) - base) * 1000
                print(f" total, --rerank {rerank} minus --rerank {reranks[0]}, query by query: "
                      f"median {np.median(extra):+.2f} ms (p10 {np.percentile(extra, 10):+.2f}, "
                      f"p90 {np.percentile(extra, 90):+.2f})")


if __name__ == "__main__":
    main()
