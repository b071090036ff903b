"""One map for a fleet: the PostgreSQL + pgvector store (db/pg_store.py) beside the embedded
FAISS stores, side by side in one run. Four stages (each prints one JSON line a result):

- ``embed SPLIT OUT.npz``: the default model's descriptors of a rendered split's scenes
  (mapping/, and a random ``--queries`` of each of localization/ and
  localization-rearranged/), cached for the other stages.
- ``depth OUT.npz --settings 10:50``: how deep the database map's first stage must reach
  (db/pg_store.py: the bands each roll shortlists, and the candidates re-scored). Per scene,
  the map is its mapping descriptors and the queries both localization conditions; the
  exhaustive answer is every roll against every exemplar. Prints the share of queries whose
  answer through a Postgres map equals it: the best at k = 1, the first 5 at the service's
  k = 32.
- ``scale OUT.npz --sizes 10000 50000``: synthetic maps drawn like real ones (real exemplar
  descriptors of the split, each rolled to a random heading, perturbed by Gaussian noise of
  ``--noise`` times the descriptor's own RMS, normalised), queried by the real queries: build
  time, recall@1 against the exhaustive answer, p50/p99 latency of one query (all its
  rolls), and the memory it holds, for FAISS flat searched at every roll (the exhaustive
  answer), the embedded store's default (flat, shortlisted by the roll band), FAISS IVF (the
  store's ``index_type="ivf"``) and pgvector (the roll band) at each ``--settings``.
- ``serve SPLIT``: three ``ocnn serve`` processes on one Postgres map of a scene's mapping
  panoramas, four clients querying its localization panoramas for ``--seconds`` while one
  of them adds panoramas (new names) through the API: queries a second, errors, and whether
  every add is found (its own image answers with its name) afterwards, through each server.

A throwaway Postgres (``ocnn_cli/lab/postgres.py``) is started in a temporary directory
unless ``--pg URI`` names a database with pgvector. Example (nice'd, one thread):

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/fleet.py embed \\
        ocnn-data/val-home-01-office-01-test-128x256-seed0-s0.1-l4-r500-d3-nfov0-rearranged \\
        val.npz
    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/fleet.py depth val.npz
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path

import numpy as np
from ocnn_cli.db.index import search_rolls
from ocnn_cli.db.pg_store import PER_ROLL, PROBES, SHORTLIST, PgStore
from ocnn_cli.db.store import MapStore
from ocnn_cli.models.images import load_panorama

from ocnn_cli.commands.common import progress_bar
from ocnn_cli.descriptors import DEFAULT_MODEL, load_embedder
from ocnn_cli.panorama import folder_images
from ocnn_cli.ranking import query_rolls
from ocnn_cli.signals import sigterm_raises

CONDITIONS = ("mapping", "localization", "localization-rearranged")
SERVICE_K = 32  # the rows a service query reads (the open-set rule's)
STORE_SETTING = (PER_ROLL, SHORTLIST, PROBES)  # the database map's first stage
BATCH = 32
ADD_BATCH = 1000


# ------------------------------------------------------------------------------ embed


def embed(split: Path, out: Path, model: str, queries: int) -> None:
    embedder = load_embedder(model)
    arrays: dict[str, np.ndarray] = {}
    rng = np.random.default_rng(0)
    for scene in sorted(p for p in split.iterdir() if (p / "mapping").is_dir()):
        for condition in (c for c in CONDITIONS if (scene / c).is_dir()):
            files = folder_images(scene / condition).files
            if condition != "mapping" and len(files) > queries:  # a random sample of them
                files = [files[i] for i in sorted(rng.choice(len(files), queries, False))]
            z = []
            with progress_bar(f"{scene.name}/{condition}", len(files)) as update:
                for start in range(0, len(files), BATCH):
                    images = [load_panorama(f, at_least=embedder.input_size)
                              for f in files[start:start + BATCH]]
                    z.append(embedder.embed(images))
                    update(start + len(images), len(files))
            arrays[f"{scene.name}/{condition}"] = np.concatenate(z).astype(np.float32)
    np.savez(out, model=embedder.name, roll=embedder.roll, **arrays)


def _load(path: Path) -> dict[str, dict[str, np.ndarray]]:
    data = np.load(path)
    scenes: dict[str, dict[str, np.ndarray]] = {}
    for key in data.files:
        if "/" in key:
            scene, condition = key.split("/")
            scenes.setdefault(scene, {})[condition] = data[key]
    return scenes


# ----------------------------------------------------------------------------- stores


@contextmanager
def database(uri: str | None) -> Iterator[str]:
    """A database URI with pgvector (a throwaway server unless one is given)."""
    if uri:
        yield uri
        return
    from ocnn_cli.lab.postgres import throwaway

    with throwaway("ocnn-fleet-pg-") as cluster:
        yield cluster.new_database("fleet")


def _meta(z: np.ndarray) -> dict:
    return {"w": int(z.shape[1]), "d": int(z.shape[2])}


def _exhaustive(map_z: np.ndarray, rolls: np.ndarray, folder: Path, k: int = 1) -> np.ndarray:
    """(Q, k) the k best exemplars (min over rolls) of every query: exact, every roll against
    every exemplar (`search_rolls` on the flat index; the store's own search shortlists)."""
    with MapStore.create(folder, _meta(map_z), map_z[0].size) as store:
        store.add([{"name": str(i)} for i in range(len(map_z))], map_z.reshape(len(map_z), -1))
        return np.array([[h.id for h in hits] for hits in
                         search_rolls(store._index, rolls, k, None)])


def _pg_store(uri: str, name: str, map_z: np.ndarray, quiet: bool = True) -> PgStore:
    """A database map of ``map_z`` built as `map build` builds one (rows in batches, the
    band index when the writer closes), open read-only."""
    with PgStore.create(f"{uri}?map={name}", _meta(map_z), map_z[0].size) as store:
        flat = map_z.reshape(len(map_z), -1)
        with progress_bar(f"pgvector {name}", len(flat), quiet) as update:
            for start in range(0, len(flat), ADD_BATCH):
                part = flat[start:start + ADD_BATCH]
                store.add([{"name": str(i)} for i in range(start, start + len(part))], part)
                update(start + len(part), len(flat))
    store = PgStore.open(f"{uri}?map={name}")
    store._conn.execute("analyze ocnn_exemplars")
    return store


# ------------------------------------------------------------------------------ depth


def depth(descriptors: Path, settings: list[tuple[int, int, int]], pg: str | None) -> None:
    """Per scene (its mapping descriptors the map, both localization conditions the queries):
    the share of queries whose answer through a Postgres map equals the exhaustive one, at
    k = 1 (the best) and at the service's k = 32 (its first 5), for each (per roll,
    shortlist) setting."""
    scenes = _load(descriptors)
    with database(pg) as uri, tempfile.TemporaryDirectory() as tmp:
        totals = {s: [0, 0] for s in settings}
        count = 0
        for scene, parts in scenes.items():
            map_z = parts["mapping"]
            queries = np.concatenate([parts[c] for c in CONDITIONS[1:] if c in parts])
            rolls = query_rolls(queries, True)
            truth = _exhaustive(map_z, rolls, Path(tmp) / scene, SERVICE_K)
            store = _pg_store(uri, scene.replace("-", "_"), map_z)
            try:
                for setting in settings:
                    store.per_roll, store.shortlist, store.probes = setting
                    best = np.array([h[0].id for h in store.search_batch(rolls, 1)])
                    top = np.array([[h.id for h in hits[:5]]
                                    for hits in store.search_batch(rolls, SERVICE_K)])
                    equal = (best == truth[:, 0], (top == truth[:, :5]).all(axis=1))
                    totals[setting][0] += int(equal[0].sum())
                    totals[setting][1] += int(equal[1].sum())
                    print(json.dumps({"scene": scene, "exemplars": len(map_z),
                                      "queries": len(queries), "per_roll": setting[0],
                                      "shortlist": setting[1], "probes": setting[2],
                                      "best_equal": float(np.mean(equal[0])),
                                      "top5_at_k32_equal": float(np.mean(equal[1]))}),
                          flush=True)
            finally:
                store.close()
            count += len(queries)
        for (per_roll, shortlist, probes), (best, top) in totals.items():
            print(json.dumps({"scene": "all", "queries": count, "per_roll": per_roll,
                              "shortlist": shortlist, "probes": probes, "best_equal": best / count,
                              "top5_at_k32_equal": top / count}), flush=True)


# ------------------------------------------------------------------------------ scale


def synthetic(real: np.ndarray, n: int, noise: float, seed: int = 0) -> np.ndarray:
    """``n`` descriptors drawn like ``real`` (N, w, d) ones: a real one rolled to a random
    heading plus Gaussian noise of ``noise`` times its RMS, unit-normalised (float32)."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, *real.shape[1:]), np.float32)
    w = real.shape[1]
    for start in range(0, n, 10_000):
        size = min(10_000, n - start)
        base = real[rng.integers(0, len(real), size)]
        shifts = rng.integers(0, w, size)
        columns = (np.arange(w)[None] + shifts[:, None]) % w
        z = base[np.arange(size)[:, None], columns]
        rms = np.sqrt((z ** 2).mean(axis=(1, 2), keepdims=True))
        z = z + noise * rms * rng.standard_normal(z.shape, dtype=np.float32)
        out[start:start + size] = z / np.linalg.norm(z, axis=(1, 2), keepdims=True)
    return out


def _every_roll(index, rolls: np.ndarray) -> list:
    """One query's hits, every roll against every exemplar (the exhaustive answer)."""
    return search_rolls(index, rolls[None], 1, None)[0]


def _latencies(search, rolls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The best exemplar of each query (its rolls) by ``search`` (rolls -> hits), and the
    milliseconds each took."""
    ids, times = [], []
    for q in rolls:
        start = time.perf_counter()
        ids.append(search(q)[0].id)
        times.append(time.perf_counter() - start)
    return np.array(ids), np.array(times) * 1000


def _row(kind: str, n: int, build_s: float, ids: np.ndarray, truth: np.ndarray,
         ms: np.ndarray, memory: int, **extra) -> dict:
    return {"store": kind, "exemplars": n, "build_s": round(build_s, 1),
            "recall_at_1": float(np.mean(ids == truth)), "p50_ms": round(float(np.median(ms)), 2),
            "p99_ms": round(float(np.percentile(ms, 99)), 2), "memory_mb": round(memory / 2**20),
            **extra}


def _pg_bytes(store: PgStore) -> int:
    return int(store._conn.execute(
        "select pg_total_relation_size('ocnn_exemplars')").fetchone()[0])


def _real_and_queries(descriptors: Path, queries_n: int) -> tuple[np.ndarray, np.ndarray]:
    """The split's mapping descriptors (what synthetic maps are drawn from) and a seeded
    sample of ``queries_n`` of its queries, both conditions."""
    scenes = _load(descriptors)
    real = np.concatenate([p["mapping"] for p in scenes.values()])
    queries = np.concatenate([p[c] for p in scenes.values() for c in CONDITIONS[1:] if c in p])
    rng = np.random.default_rng(1)
    return real, queries[rng.choice(len(queries), min(queries_n, len(queries)), replace=False)]


def scale(descriptors: Path, sizes: list[int], queries_n: int, noise: float,
          settings: list[tuple[int, int, int]], pg: str | None) -> None:
    """At each size: FAISS flat searched at every roll (the exhaustive answer), the embedded
    store's default search (its flat index, shortlisted by the roll band), FAISS IVF, and
    pgvector (the roll band) at each (per roll, shortlist) setting."""
    real, queries = _real_and_queries(descriptors, queries_n)
    rolls = query_rolls(queries, True)
    with database(pg) as uri, tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            z = synthetic(real, n, noise)
            flat_z = z.reshape(n, -1)
            records = [{"name": str(i)} for i in range(n)]
            for kind in ("flat", "ivf"):  # the flat store shortlists by band
                start = time.perf_counter()
                with MapStore.create(Path(tmp) / f"{kind}-{n}", _meta(z), flat_z.shape[1],
                                     kind) as store:
                    store.add(records, flat_z)
                    build = time.perf_counter() - start
                    size = os.path.getsize(Path(tmp) / f"{kind}-{n}" / "index.faiss")
                    if kind == "flat":
                        truth, ms = _latencies(partial(_every_roll, store._index), rolls)
                        print(json.dumps(_row("faiss-flat, every roll", n, build, truth, truth,
                                              ms, size)), flush=True)
                        store.search(rolls[0], 1)  # the bands are built at the first search
                        kind = "flat, roll-band shortlist (the default)"
                    ids, ms = _latencies(partial(store.search, k=1), rolls)
                    info = store.info()
                print(json.dumps(_row(f"faiss-{kind}", n, build, ids, truth, ms, size,
                                      index=info["index"], nprobe=info.get("nprobe"))),
                      flush=True)
            if not settings:  # the embedded stores alone
                continue
            start = time.perf_counter()
            store = _pg_store(uri, f"s{n}", z, quiet=False)
            build = time.perf_counter() - start
            try:
                for per_roll, shortlist, probes in settings:
                    store.per_roll, store.shortlist, store.probes = per_roll, shortlist, probes
                    ids, ms = _latencies(partial(store.search, k=1), rolls)
                    print(json.dumps(_row("pgvector, roll band", n, build, ids, truth, ms,
                                          _pg_bytes(store), per_roll=per_roll,
                                          shortlist=shortlist, probes=probes)), flush=True)
            finally:
                store._conn.execute("delete from ocnn_maps where id = %s", [store._map_id])
                store.close()
            print(json.dumps({"exemplars": n, "client_max_rss_mb": round(
                resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}), flush=True)


# ------------------------------------------------------------------------------ serve


def serve(split: Path, seconds: float, pg: str | None, model: str) -> None:
    import httpx

    from ocnn_cli.mapping import build_map

    scene = sorted(p for p in split.iterdir() if (p / "mapping").is_dir())[0]
    queries = folder_images(scene / "localization").files
    with database(pg) as uri:
        map_uri = f"{uri}?map=served"
        build_map(scene / "mapping", map_uri, load_embedder(model))
        servers = [_server(map_uri) for _ in range(3)]
        try:
            urls = [url for _, url in servers]
            stats = {"queries": 0, "errors": 0, "added": []}
            lock = threading.Lock()
            end = time.monotonic() + seconds

            def client(index: int) -> None:
                rng = np.random.default_rng(index)
                with httpx.Client(timeout=60) as http:
                    while time.monotonic() < end:
                        url = urls[int(rng.integers(len(urls)))]
                        path = queries[int(rng.integers(len(queries)))]
                        data = path.read_bytes()
                        if index == 0 and rng.random() < 0.2:  # the adding client
                            name = f"added-{len(stats['added'])}-{path.name}"
                            r = http.post(f"{url}/v1/exemplars", params={"name": name},
                                          content=data, headers={"Content-Type": "image/png"})
                            ok = r.status_code in (200, 201)
                            with lock:
                                if r.status_code == 201:
                                    stats["added"].append((name, path))
                        else:
                            r = http.post(f"{url}/v1/query", content=data,
                                          headers={"Content-Type": "image/png"})
                            ok = r.status_code == 200
                        with lock:
                            stats["queries"] += 1
                            stats["errors"] += 0 if ok else 1

            start = time.monotonic()
            threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            elapsed = time.monotonic() - start
            found = 0
            with httpx.Client(timeout=60) as http:
                for name, path in stats["added"]:
                    answers = [http.post(f"{u}/v1/query", content=path.read_bytes(),
                                         headers={"Content-Type": "image/png"}).json()
                               for u in urls]
                    found += all(a.get("exemplar") == name for a in answers)
            print(json.dumps({"servers": 3, "clients": 4, "seconds": round(elapsed, 1),
                              "requests_per_s": round(stats["queries"] / elapsed, 2),
                              "errors": stats["errors"], "adds": len(stats["added"]),
                              "adds_found_by_every_server": found}), flush=True)
        finally:
            for process, _ in servers:
                process.send_signal(signal.SIGTERM)
                process.wait(30)


def _server(map_uri: str) -> tuple[subprocess.Popen, str]:
    process = subprocess.Popen(
        [sys.executable, "-m", "ocnn_cli", "serve", "--map", map_uri, "--port", "0", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    first = process.stdout.readline()
    url = first.split(" on ")[1].split()[0]
    return process, url


def _setting(text: str) -> tuple[int, int, int]:
    parts = text.split(":")
    if len(parts) == 2:
        parts.append(str(PROBES))
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"{text!r}: not PER_ROLL:SHORTLIST[:PROBES]")
    return int(parts[0]), int(parts[1]), int(parts[2])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    stages = parser.add_subparsers(dest="stage", required=True)
    p = stages.add_parser("embed")
    p.add_argument("split", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--model", default=DEFAULT_MODEL)
    p.add_argument("--queries", type=int, default=1000,
                   help="Queries a scene and condition at most (a random sample).")
    p = stages.add_parser("depth")
    p.add_argument("descriptors", type=Path)
    p.add_argument("--settings", type=_setting, nargs="+", default=[STORE_SETTING],
                   help="PER_ROLL:SHORTLIST[:PROBES] (default: the store's).")
    p.add_argument("--pg", help="A database URI with pgvector (default: a throwaway server).")
    p = stages.add_parser("scale")
    p.add_argument("descriptors", type=Path)
    p.add_argument("--sizes", type=int, nargs="+", default=[10_000, 50_000])
    p.add_argument("--queries", type=int, default=300)
    p.add_argument("--noise", type=float, default=0.12,
                   help="Perturbation, times the RMS: 0.12 puts copies as close as the dense "
                   "maps' neighbouring exemplars (median 0.16).")
    p.add_argument("--settings", type=_setting, nargs="+", default=[STORE_SETTING],
                   help="PER_ROLL:SHORTLIST[:PROBES] pgvector is measured at (default: "
                   "the store's).")
    p.add_argument("--no-pg", action="store_true", help="The embedded stores alone.")
    p.add_argument("--pg")
    p = stages.add_parser("serve")
    p.add_argument("split", type=Path)
    p.add_argument("--seconds", type=float, default=60)
    p.add_argument("--model", default=DEFAULT_MODEL)
    p.add_argument("--pg")
    args = parser.parse_args()
    with sigterm_raises():  # a killed run still stops its throwaway server
        if args.stage == "embed":
            embed(args.split, args.out, args.model, args.queries)
        elif args.stage == "depth":
            depth(args.descriptors, args.settings, args.pg)
        elif args.stage == "scale":
            scale(args.descriptors, args.sizes, args.queries, args.noise,
                  [] if args.no_pg else args.settings, args.pg)
        else:
            serve(args.split, args.seconds, args.pg, args.model)


if __name__ == "__main__":
    main()
