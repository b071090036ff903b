"""Search latency and recall@1 of the map store, flat (the roll band) vs IVF, synthetic data.

Data, `--data`:
- `path` (default, the realistic one): one room per 50 exemplars, taken along a path through
  it. A room has a random (w, d) appearance B; the place at step t of the path looks like
  B + 0.5 G_t with G_t an AR(1) process over t (correlation 0.9), so neighbours on the path
  look alike; the camera faces one of two headings (the path turns once). A query is taken
  between two neighbouring places (appearance interpolated) with extra noise 0.25 G' and a
  random heading.
- `rooms`: the same rooms, but exemplars are independent draws B + 0.5 G at random headings
  (no path), and a query re-observes one of them with noise 0.25 G'.
- `uniform`: independent random unit vectors; queries are noisy copies (worst case for IVF).
Every descriptor is rolled to its heading and L2-normalised as a whole (CONVENTIONS.md).

Latency is one `MapStore.search` call (all w rolls of one query, ``--k`` answers: 32 by
default, as the `Localizer` asks for the open-set rule; one FAISS thread by default: on a
shared machine extra OpenMP threads only add waiting): median and 90th percentile over the
queries. A flat map searches the roll band's shortlist (db/band_index.py), an IVF map FAISS
over every roll with nprobe lists (db/index.py). Recall@1 is the share of queries whose top-1
is the exhaustive one (FAISS over every roll of an exact index, `search_rolls`: exact by
construction). Example:

    .venv/bin/python benchmarks/search.py --sizes 10000 100000 1000000
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import faiss
import numpy as np
from ocnn_cli.db.index import new_flat, search_rolls
from ocnn_cli.db.store import MapStore
from ocnn_cli.models.openset import TOP_K

PLACES = 50  # exemplars a room
RHO = 0.9  # correlation of neighbouring places' appearance along a path
SPREAD = 0.5  # how far a place's appearance departs from its room's
QUERY_NOISE = 0.25  # a query's own deviation
ROOMS_A_CHUNK = 1000


def _roll_rows(z: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """Roll each (w, d) descriptor z[i] left by shifts[i] columns."""
    w = z.shape[1]
    columns = (np.arange(w)[None, :] + shifts[:, None]) % w
    return z[np.arange(len(z))[:, None], columns]


def _normalise(z: np.ndarray) -> np.ndarray:
    return z / np.linalg.norm(z, axis=(1, 2), keepdims=True)


def _places(rng: np.random.Generator, rooms: int, w: int, d: int, kind: str) -> np.ndarray:
    """Appearance (rooms, PLACES, w, d) of every place, before rolling and normalising."""
    noise = rng.standard_normal((rooms, PLACES, w, d), dtype=np.float32)
    if kind == "uniform":
        return noise
    if kind == "path":
        for t in range(1, PLACES):
            noise[:, t] = RHO * noise[:, t - 1] + np.sqrt(1 - RHO**2) * noise[:, t]
    base = rng.standard_normal((rooms, 1, w, d), dtype=np.float32)
    return base + SPREAD * noise


def _headings(rng: np.random.Generator, rooms: int, w: int, kind: str) -> np.ndarray:
    """Heading bin (rooms, PLACES) of every exemplar."""
    if kind != "path":
        return rng.integers(0, w, (rooms, PLACES))
    two = rng.integers(0, w, (rooms, 2))
    turn = rng.integers(1, PLACES, (rooms, 1))
    return np.where(np.arange(PLACES)[None, :] < turn, two[:, :1], two[:, 1:])


def make_data(
    n: int, queries: int, w: int, d: int, kind: str, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(n, w*d) exemplar vectors and (queries, w, d) query descriptors, float32."""
    rng = np.random.default_rng(seed)
    rooms = -(-n // PLACES)
    exemplars = np.empty((rooms * PLACES, w * d), dtype=np.float32)
    q_room = rng.integers(0, max(1, n // PLACES), queries)
    q_step = rng.integers(0, PLACES - 1, queries)
    q_mix = rng.random((queries, 1, 1), dtype=np.float32) if kind == "path" else 0
    q_raw = np.empty((queries, w, d), dtype=np.float32)
    for r0 in range(0, rooms, ROOMS_A_CHUNK):
        r1 = min(rooms, r0 + ROOMS_A_CHUNK)
        raw = _places(rng, r1 - r0, w, d, kind)
        rolled = _roll_rows(raw.reshape(-1, w, d), _headings(rng, r1 - r0, w, kind).reshape(-1))
        exemplars[r0 * PLACES : r1 * PLACES] = _normalise(rolled).reshape(-1, w * d)
        mine = (q_room >= r0) & (q_room < r1)
        here, step = q_room[mine] - r0, q_step[mine]
        mix = q_mix[mine] if kind == "path" else 0
        q_raw[mine] = (1 - mix) * raw[here, step] + mix * raw[here, step + 1]
    q_raw += QUERY_NOISE * rng.standard_normal(q_raw.shape, dtype=np.float32)
    return exemplars[:n], _normalise(_roll_rows(q_raw, rng.integers(0, w, queries)))


def query_rolls(q: np.ndarray) -> np.ndarray:
    """(B, w, d) descriptors -> (B, w, w*d): the w rolls np.roll(q, -k, axis=0) of each."""
    w = q.shape[1]
    return np.stack([_roll_rows(q, np.full(len(q), k)) for k in range(w)], axis=1).reshape(
        len(q), w, -1
    )


def latency_ms(
    store: MapStore, rolls: np.ndarray, repeats: int, threads: int, k: int
) -> tuple[float, float]:
    """Median and 90th percentile of single-query search time in milliseconds."""
    default = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(threads or default)
    try:
        store.search(rolls[0], k)
        times = []
        for i in range(min(repeats, len(rolls))):
            start = time.perf_counter()
            store.search(rolls[i], k)
            times.append((time.perf_counter() - start) * 1e3)
    finally:
        faiss.omp_set_num_threads(default)
    return round(float(np.median(times)), 2), round(float(np.percentile(times, 90)), 2)


def bench(n: int, args: argparse.Namespace, root: Path) -> dict:
    """Build both maps of n exemplars, time and compare their searches."""
    exemplars, queries = make_data(n, args.queries, args.w, args.d, args.data)
    rolls = query_rolls(queries)
    names = [{"name": f"e{i}"} for i in range(n)]
    meta = {"w": args.w, "d": args.d, "benchmark": args.data}
    row: dict = {"n": n, "dim": exemplars.shape[1], "data": args.data}
    everything = new_flat(exemplars.shape[1])
    everything.add_with_ids(exemplars, np.arange(n, dtype=np.int64))
    exact = [hits[0].id for hits in search_rolls(everything, rolls, 1, None)]
    del everything

    with MapStore.create(root / f"flat{n}", meta, exemplars.shape[1]) as flat:
        start = time.perf_counter()
        flat.add(names, exemplars)
        row["flat_build_s"] = round(time.perf_counter() - start, 1)
        found = [hits[0].id for hits in flat.search_batch(rolls, args.k)]
        row["flat_ms_median"], row["flat_ms_p90"] = latency_ms(
            flat, rolls, args.flat_repeats, args.threads, args.k
        )
    row["flat_recall_at_1"] = round(float(np.mean(np.array(found) == np.array(exact))), 4)

    with MapStore.create(root / f"ivf{n}", meta, exemplars.shape[1], index_type="ivf") as ivf:
        start = time.perf_counter()
        ivf.add(names, exemplars)
        row["ivf_build_s"] = round(time.perf_counter() - start, 1)
        info = ivf.info()
        row["index"], row["nprobe"] = info["index"], info.get("nprobe")
        found = [hits[0].id for hits in ivf.search_batch(rolls, args.k)]
        row["ivf_ms_median"], row["ivf_ms_p90"] = latency_ms(ivf, rolls, args.queries,
                                                             args.threads, args.k)
    row["ivf_recall_at_1"] = round(float(np.mean(np.array(found) == np.array(exact))), 4)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--w", type=int, default=20)
    parser.add_argument("--d", type=int, default=32)
    parser.add_argument("--queries", type=int, default=300)
    parser.add_argument("--k", type=int, default=TOP_K, help="answers a search")
    parser.add_argument("--flat-repeats", type=int, default=30)
    parser.add_argument("--data", choices=["path", "rooms", "uniform"], default="path")
    parser.add_argument("--json", type=Path, help="also write the rows to this file")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="FAISS threads while timing single queries (0: all; building always uses all)",
    )
    args = parser.parse_args()
    print(
        f"faiss {faiss.__version__}, {faiss.omp_get_max_threads()} threads to build, "
        f"{args.threads or 'all'} to time; data={args.data}"
    )
    rows = []
    with tempfile.TemporaryDirectory(prefix="ocnn-bench-") as tmp:
        for n in args.sizes:
            rows.append(bench(n, args, Path(tmp)))
            print(json.dumps(rows[-1]), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
