"""hloc's retrieval on `ocnn export hloc`'s roll key against ocnn's own search (`ocnn export
pairs`), on one rendered evaluation scene.

For each query of SCENE/localization: ocnn's best exemplar (min over all rolls, through the
Localizer: the first pair `export pairs` writes) and hloc's first (the exported global
descriptors ranked by their inner product, as hloc/pairs_from_retrieval.py does). Prints the
share of queries whose ocnn best lies in the key's top k (k = 1, 10, 50), and each first
answer's recall within 0.5 m of the true closest exemplar, with the paired 95% bootstrap
interval of the difference (ocnn minus key). Example (3.5 CPU-minutes after the render):

    .venv/bin/ocnn world generate split --split test --scene home-11 --queries 300 \\
        --spacing 0.1 --nfov-size 0
    .venv/bin/python benchmarks/hloc_key.py split/home-11
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import h5py
import numpy as np
from ocnn_cli.models.poses import read_pose_rows, read_poses

from ocnn_cli.descriptors import DEFAULT_MODEL, load_embedder
from ocnn_cli.hloc import DESCRIPTOR, export_global_features, export_pairs
from ocnn_cli.lab.bench.intervals import paired_difference
from ocnn_cli.mapping import build_map

PREFIXES = ("mapping/", "localization/")
TOLERANCE_M = 0.5
DEPTHS = (1, 10, 50)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", type=Path, help="A scene folder of an evaluation split.")
    parser.add_argument("--model", default=DEFAULT_MODEL)
    args = parser.parse_args()
    mapping, localization = args.scene / "mapping", args.scene / "localization"
    with tempfile.TemporaryDirectory() as tmp:
        map_path, features, pairs = Path(tmp) / "map", Path(tmp) / "g.h5", Path(tmp) / "p.txt"
        build_map(mapping, map_path, load_embedder(args.model))
        export_global_features(map_path, features, [localization], prefixes=PREFIXES)
        export_pairs(map_path, [localization], pairs, 1, prefixes=PREFIXES)
        ocnn_best = dict(line.split() for line in pairs.read_text().splitlines())
        with h5py.File(features, "r") as fd:
            names = sorted(ocnn_best)
            db = sorted(f"{PREFIXES[0]}{n}" for n in read_poses(mapping / "poses.csv"))
            q = np.stack([fd[n][DESCRIPTOR][()] for n in names]).astype(np.float32)
            d = np.stack([fd[n][DESCRIPTOR][()] for n in db]).astype(np.float32)
    order = np.argsort(-(q @ d.T), axis=1)
    found = {k: float(np.mean([ocnn_best[n] in {db[j] for j in order[i, :k]}
                               for i, n in enumerate(names)])) for k in DEPTHS}
    exemplars = read_poses(mapping / "poses.csv")
    truth = {PREFIXES[1] + row["name"]: row["nearest"]
             for row in read_pose_rows(localization / "poses.csv")}

    def within(name: str, answer: str) -> float:
        a, b = exemplars[answer.removeprefix(PREFIXES[0])], exemplars[truth[name]]
        return float(np.hypot(a.x - b.x, a.y - b.y) <= TOLERANCE_M)

    ocnn = np.array([within(n, ocnn_best[n]) for n in names])
    key = np.array([within(n, db[order[i, 0]]) for i, n in enumerate(names)])
    difference = paired_difference(ocnn, key, np.zeros(len(names)))[0]
    print(json.dumps({
        "queries": len(names), "exemplars": len(db), "model": args.model,
        "ocnn_best_in_key_top_k": found,
        f"recall_{TOLERANCE_M}m": {"ocnn": float(ocnn.mean()), "key": float(key.mean())},
        "ocnn_minus_key": difference.to_dict(),
    }, indent=1))


if __name__ == "__main__":
    main()
