"""How deep the roll-band shortlist must be for a store's answers to equal the exhaustive search.

    .venv/bin/python benchmarks/band_shortlist.py --data ocnn-data/VALIDATION_SPLIT \
        [--settings 2:10 5:20 10:50]

For every scene of a split (its dense mapping path as the map, the queries of both
conditions), the model embeds the map and the queries (ONNX Runtime; cached in ``--cache``,
as benchmarks/agreement.py caches them); each query is then searched exhaustively
(``db.hits.rescore`` over every exemplar at all rolls) and through the band
(``db.roll_band``): each roll's PER_ROLL nearest bands, merged, the SHORTLIST nearest
re-scored at all rolls (``shortlist_sizes`` at the open-set rule's k = 32). Reported, over
all queries, for each ``--settings`` PER_ROLL:SHORTLIST and for a `MapStore` of the map
(what the `Localizer` runs, its own depths): the share of queries whose best exemplar, whose
answer's rows (the default top 5: ids and distances), whose 32 rows that the open-set rule
reads, and whose rule outputs (``in_map`` and ``confidence``) equal the exhaustive search's;
and the CPU a query the store's search took against FAISS over every roll of the same exact
index.

Settings are chosen on the validation split, then measured once on the evaluation split.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from ocnn_cli.db.hits import Hit, rescore
from ocnn_cli.db.index import new_flat, search_rolls
from ocnn_cli.db.roll_band import band_frequencies, merge_rolls, roll_band, shortlist_sizes
from ocnn_cli.db.store import MapStore
from ocnn_cli.models.images import load_panorama
from ocnn_cli.models.openset import TOP_K, decide
from ocnn_cli.models.poses import read_poses
from ocnn_cli.models.rolls import roll_branches

from ocnn_cli.commands.common import progress_bar
from ocnn_cli.defaults import DEFAULT_TOP_K
from ocnn_cli.descriptors import DEFAULT_MODEL, Embedder, load_embedder
from ocnn_cli.lab.world.protocol import REARRANGED
from ocnn_cli.threads import DEFAULT_THREADS, limit_threads

CONDITIONS = ("localization", REARRANGED)
OUTPUTS = ("best", f"top {DEFAULT_TOP_K}", f"top {TOP_K}", "in_map", "confidence")


def embedded(embedders: dict[str, Embedder], folder: Path,
             cache: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per backend, (N, w, d) descriptors and (N, 2) positions of the panoramas in ``folder``,
    cached in ``cache/<backend>/<folder>.npz``; each panorama is read once for all backends."""
    files = {b: cache / b / f"{folder.name}.npz" for b in embedders}
    out = {}
    for backend, file in files.items():
        if file.exists():
            with np.load(file) as saved:
                out[backend] = saved["z"], saved["xy"]
    missing = [b for b in embedders if b not in out]
    if missing:
        poses = read_poses(folder / "poses.csv")
        xy = np.array([[p.x, p.y] for p in poses.values()], np.float64)
        z: dict[str, list[np.ndarray]] = {b: [] for b in missing}
        names = list(poses)
        with progress_bar(f"{folder.parent.name}/{folder.name}", len(names)) as update:
            for start in range(0, len(names), 256):
                images = [load_panorama(folder / n) for n in names[start : start + 256]]
                for backend in missing:
                    z[backend].append(embedders[backend].embed(images))
                update(start + len(images), len(names))
        for backend in missing:
            out[backend] = np.concatenate(z[backend]), xy
            files[backend].parent.mkdir(parents=True, exist_ok=True)
            np.savez(files[backend], z=out[backend][0], xy=xy)
    return out


def band_shortlist(map_bands: np.ndarray, rolls: np.ndarray, frequencies: int, per_roll: int,
                   depth: int) -> np.ndarray:
    """One query's candidates (its rolls (R, dim)): each roll's ``per_roll`` nearest bands
    (exact, float32, as a flat FAISS index), merged, the ``depth`` nearest."""
    bands = roll_band(rolls.reshape(len(rolls), len(rolls), -1), frequencies)
    squared = ((bands * bands).sum(1)[:, None] + (map_bands * map_bands).sum(1)[None]
               - 2 * bands @ map_bands.T)  # (R, N)
    nearest = np.argsort(squared, axis=1, kind="stable")[:, :per_roll]
    return merge_rolls(np.take_along_axis(squared, nearest, 1), nearest, depth)


def _setting(text: str) -> tuple[int, int]:
    per_roll, _, shortlist = text.partition(":")
    if not (per_roll.isdigit() and shortlist.isdigit()):
        raise argparse.ArgumentTypeError(f"{text!r}: not PER_ROLL:SHORTLIST")
    return int(per_roll), int(shortlist)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="a rendered split's folder")
    parser.add_argument("--model", default=DEFAULT_MODEL)
    parser.add_argument("--settings", type=_setting, nargs="+",
                        default=[(1, 5), (2, 10), (5, 20), (10, 50)])
    parser.add_argument("--cache", type=Path, default=Path(".cache/embedded"))
    args = parser.parse_args()
    limit_threads(DEFAULT_THREADS)
    embedder = load_embedder(args.model, backend="onnx")
    same = {s: np.zeros(len(OUTPUTS), np.int64) for s in args.settings}
    same_store = np.zeros(len(OUTPUTS), np.int64)
    timing = {"band": 0.0, "rolls": 0.0}
    total = 0
    start = time.perf_counter()
    tmp = tempfile.mkdtemp(prefix="ocnn-band-shortlist-")
    frequencies = band_frequencies(embedder.w, embedder.d)
    for scene in sorted(d for d in args.data.iterdir() if (d / "mapping").is_dir()):
        cache = args.cache / args.data.name / args.model / scene.name
        z_map, xy_map = embedded({"onnx": embedder}, scene / "mapping", cache)["onnx"]
        vectors = z_map.reshape(len(z_map), -1)
        ids = np.arange(len(vectors), dtype=np.int64)
        map_bands = roll_band(z_map, frequencies)
        for condition in CONDITIONS:
            if not (scene / condition).is_dir():
                continue
            z_q, _ = embedded({"onnx": embedder}, scene / condition, cache)["onnx"]
            queries = roll_branches(z_q)
            stored, cpu = store_answers(z_map, queries, Path(tmp))
            for name in ("band", "rolls"):
                timing[name] += cpu[name]
            for rolls, hits in zip(queries, stored, strict=True):
                want = _outputs(embedder, rescore(rolls, ids, vectors, TOP_K), xy_map)
                same_store += [g == w for g, w in zip(_outputs(embedder, hits, xy_map), want,
                                                      strict=True)]
                for setting in args.settings:
                    per_roll, depth = shortlist_sizes(TOP_K, *setting)
                    found = band_shortlist(map_bands, rolls, frequencies, per_roll, depth)
                    got = _outputs(embedder, rescore(rolls, found, vectors[found], TOP_K), xy_map)
                    same[setting] += [g == w for g, w in zip(got, want, strict=True)]
                total += 1
            print(f"{scene.name} {condition}: {len(z_q)} queries, {len(ids)} exemplars",
                  flush=True)
    print(f"\n{args.model} on {args.data.name}: {total} queries, "
          f"{time.perf_counter() - start:.0f} s, load average {os.getloadavg()[0]:.1f}")
    print(f"equal to the exhaustive search (of {total} queries; k = {TOP_K}):")
    print("  per roll:shortlist " + " ".join(f"{name:>10}" for name in OUTPUTS))
    for (per_roll, shortlist), counts in same.items():
        shares = " ".join(f"{100 * c / total:10.3f}" for c in counts)
        print(f"  {f'{per_roll}:{shortlist}':>18} {shares}")
    shares = " ".join(f"{100 * c / total:10.3f}" for c in same_store)
    print(f"  {'store':>18} {shares}   (MapStore.search_batch: {shortlist_sizes(TOP_K)})")
    print(f"search CPU a query (one at a time, k = {TOP_K}): the store's band shortlist "
          f"{1000 * timing['band'] / total:.2f} ms, FAISS over every roll "
          f"{1000 * timing['rolls'] / total:.2f} ms")
    shutil.rmtree(tmp)


def store_answers(z_map: np.ndarray, queries: np.ndarray,
                  tmp: Path) -> tuple[list[list[Hit]], dict[str, float]]:
    """A map store of ``z_map`` searched for each query (rolls) one at a time, as the
    `Localizer` searches (the band shortlist), and the CPU seconds that took against FAISS
    over every roll of the same exact index (`search_rolls`)."""
    n, w, d = z_map.shape
    vectors = z_map.reshape(n, -1)
    with MapStore.create(tmp / f"map-{time.monotonic_ns()}", {"w": w, "d": d}, w * d) as store:
        store.add([{"name": str(i)} for i in range(n)], vectors)
        store.search(queries[0], TOP_K)  # computes the bands
        start = time.process_time()
        hits = [store.search(rolls, TOP_K) for rolls in queries]
        band = time.process_time() - start
    index = new_flat(w * d)
    index.add_with_ids(vectors, np.arange(n, dtype=np.int64))
    start = time.process_time()
    for rolls in queries:
        search_rolls(index, rolls[None], TOP_K, None)
    return hits, {"band": band, "rolls": time.process_time() - start}


def _outputs(embedder: Embedder, hits: list, xy: np.ndarray) -> tuple:
    """What a query answers (`OUTPUTS`)."""
    ids = [h.id for h in hits]
    distances = np.array([h.distance for h in hits])
    in_map, confidence = decide(embedder.openset, embedder.calibration, distances, xy[ids])
    rows = list(zip(ids, distances.tolist(), strict=True))
    return ids[0], rows[:DEFAULT_TOP_K], rows, in_map, confidence


if __name__ == "__main__":
    main()
