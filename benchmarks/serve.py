"""`ocnn serve` under a real HTTP client, beside the in-process `Localizer.query`, in one run.

    .venv/bin/python benchmarks/serve.py [--model ocnn-clcr] [--exemplars 1000] [--queries 200]
        [--workers 1 2] [--backends onnx torch]

A map of world exemplars (the mapping paths of the world's scenes, rendered once at the
evaluation split's 128x256 into ./ocnn-data/serve-bench-<N>-128x256/), queried with 1920x960
JPEG panoramas (exemplars turned a quarter and upscaled, as a 360 camera's frames would be).
Reports:

- in-process `Localizer.query(jpeg_bytes)` p50/p99 (decode, embed, search, answer);
- for each ``--workers`` count, one `ocnn serve` process on 127.0.0.1 (a free port), one
  httpx client: p50/p99 latency; throughput with 1, 2 and 4 concurrent clients (each its
  own connection); the server's CPU a query at each of those (all its processes, /proc);
- the cold time of one `ocnn query img.jpg` process (start to answer) and of `ocnn --help`.

The backends (models/runtime.py: ONNX Runtime, torch) side by side on the same map and
JPEGs: in process query by query in turn, and one server each, asked in turn ``--rounds``
times for every figure (the median rate), so that a load that comes and goes on a shared
machine is shared alike. The cold runs alternate too (median of 3).
"""

# ruff: noqa: E402  (the thread count is set before the libraries that read it load)
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from ocnn_cli.threads import DEFAULT_THREADS, limit_threads

# As `ocnn` does, for the in-process figures: numpy's OpenBLAS reads its thread count when it
# loads (imported after this, it would run 2 threads on 2 cores, and wait by spinning).
limit_threads(DEFAULT_THREADS)

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
QUERY_SIZE = (960, 1920)


def world_exemplars(count: int, size: tuple[int, int]) -> Path:
    """``count`` mapping-path panoramas of the world's scenes, rendered once and cached."""
    from ocnn_cli.lab.world.datasets import mapping_samples, write_dataset
    from ocnn_cli.lab.world.scenes import SCENE_IDS, load_scene

    folder = ROOT / "ocnn-data" / f"serve-bench-{count}-{size[0]}x{size[1]}"
    if (folder / "poses.csv").exists():
        return folder
    samples = []
    for scene_id in SCENE_IDS:
        scene_samples = mapping_samples(load_scene(scene_id), spacing=0.25)
        samples += [dataclasses.replace(s, name=f"{scene_id}-{s.name}") for s in scene_samples]
    if len(samples) < count:
        raise SystemExit(f"the world's mapping paths hold {len(samples)} panoramas, not {count}")
    picked = [samples[i] for i in np.linspace(0, len(samples) - 1, count).round().astype(int)]
    staging = folder.with_name(folder.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    print(f"rendering {count} exemplars into {folder} (once)", flush=True)
    write_dataset(staging, picked, size)
    staging.rename(folder)
    return folder


def query_jpegs(folder: Path, n: int) -> list[bytes]:
    """``n`` exemplars of the map, each upscaled to 1920x960 and re-encoded as JPEG (q 90),
    turned a quarter so that the query is not the stored image."""
    from ocnn_cli.panorama import folder_images, roll_yaw

    files = folder_images(folder).files
    jpegs = []
    for path in files[:: max(1, len(files) // n)][:n]:
        image = cv2.imread(str(path))
        big = cv2.resize(roll_yaw(image, 90.0), QUERY_SIZE[::-1], interpolation=cv2.INTER_CUBIC)
        jpegs.append(cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return jpegs


def _ms(samples: list[float]) -> tuple[float, float]:
    a = np.asarray(samples) * 1000
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def open_localizers(stack: contextlib.ExitStack, map_path: Path, model: str,
                    backends: list[str], jpegs: list[bytes]) -> dict[str, Any]:
    """One warm `Localizer` a backend on the map, open side by side until ``stack`` closes."""
    from ocnn_cli.descriptors import load_embedder
    from ocnn_cli.localize import Localizer

    localizers = {}
    for b in backends:
        localizers[b] = stack.enter_context(Localizer.open(map_path,
                                                           load_embedder(model, backend=b)))
        for data in jpegs[:3]:
            localizers[b].query(data)  # warm-up
    return localizers


def in_process(localizers: dict[str, Any], jpegs: list[bytes], queries: int
               ) -> dict[str, tuple[list[float], float]]:
    """Each backend's wall times of ``queries`` `Localizer.query` calls and its CPU seconds a
    query, the backends asked in turn query by query (a load that comes and goes is shared
    alike)."""
    times = {b: [] for b in localizers}
    cpu = dict.fromkeys(localizers, 0.0)
    for k in range(queries):
        for backend, localizer in localizers.items():
            start, started = time.perf_counter(), time.process_time()
            localizer.query(jpegs[k % len(jpegs)])
            times[backend].append(time.perf_counter() - start)
            cpu[backend] += time.process_time() - started
    return {b: (times[b], cpu[b] / queries) for b in localizers}


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds so far of a process and its children (its uvicorn workers),
    from Linux /proc."""
    total = 0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if stat.parent.name == str(pid) or fields[1] == str(pid):
            total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def _env(backend: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OCNN_BACKEND": backend}


def start_server(map_path: Path, workers: int, backend: str) -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    process = subprocess.Popen(
        [sys.executable, "-m", "ocnn_cli", "serve", "--map", str(map_path), "--port", str(port),
         "--workers", str(workers)], env=_env(backend),
        stderr=subprocess.DEVNULL)  # its request log (written, not shown)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit("the server exited")
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return process, url
        except httpx.TransportError:
            time.sleep(0.2)
    process.kill()
    raise SystemExit("the server did not start")


def _post(client: httpx.Client, data: bytes) -> None:
    response = client.post("/v1/query", content=data, headers={"Content-Type": "image/jpeg"})
    response.raise_for_status()


def one_client(url: str, jpegs: list[bytes], queries: int) -> list[float]:
    times = []
    with httpx.Client(base_url=url, timeout=60) as client:
        for data in jpegs[:3]:
            _post(client, data)
        for k in range(queries):
            start = time.perf_counter()
            _post(client, jpegs[k % len(jpegs)])
            times.append(time.perf_counter() - start)
    return times


def throughput(url: str, jpegs: list[bytes], clients: int, per_client: int) -> float:
    """Queries a second with ``clients`` threads, each its own connection, all at once."""
    barrier = threading.Barrier(clients + 1)

    def run(offset: int) -> None:
        with httpx.Client(base_url=url, timeout=60) as client:
            _post(client, jpegs[offset % len(jpegs)])  # connect and warm
            barrier.wait()
            for k in range(per_client):
                _post(client, jpegs[(offset + k) % len(jpegs)])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    barrier.wait()
    start = time.perf_counter()
    for thread in threads:
        thread.join()
    return clients * per_client / (time.perf_counter() - start)


def cold(command: list[str], backend: str) -> float:
    """Wall time of a fresh process running ``command`` on ``backend`` (it must succeed)."""
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, env=_env(backend))
    return time.perf_counter() - start


def paired_speedup(slow: np.ndarray, fast: np.ndarray, rate: bool) -> str:
    """The first backend's speed-up over the second from paired samples (queries asked in
    turn, or rounds): the ratio of their medians, with a 95% bootstrap interval over the
    pairs. ``rate``: samples are queries a second (higher is faster), else times."""
    rng = np.random.default_rng(0)
    a, b = np.asarray(fast, float), np.asarray(slow, float)
    ratio = (lambda x, y: np.median(x) / np.median(y)) if rate else (
        lambda x, y: np.median(y) / np.median(x))
    picks = rng.integers(0, len(a), size=(2000, len(a)))
    boot = [ratio(a[i], b[i]) for i in picks]
    low, high = np.percentile(boot, [2.5, 97.5])
    return f"{ratio(a, b):.2f}x (95% interval {low:.2f}-{high:.2f}, {len(a)} pairs)"


def measure(localizers: dict[str, Any], map_path: Path, image: Path, jpegs: list[bytes],
            args: argparse.Namespace) -> tuple[dict[str, list[tuple[str, str]]],
                                               list[tuple[str, str]]]:
    """Every figure of each backend (one open `Localizer` each): (measure, value) rows;
    and, for two backends, the first's paired speed-up over the second (measure, speed-up).
    The backends are measured side by side: in process query by query, and for each
    ``--workers`` one server each, all started at once (an idle server sleeps), each figure
    taken from every server in turn ``--rounds`` times (the median rate; CPU over all
    rounds). The HTTP overhead is the HTTP client's median against the in-process median of
    queries asked just before it in each round."""
    backends = list(localizers)
    local = in_process(localizers, jpegs, args.queries)
    paired = len(backends) == 2
    speedups = [("Localizer.query in process, p50", paired_speedup(
        local[backends[1]][0], local[backends[0]][0], rate=False))] if paired else []
    rows = {b: [("Localizer.query in process, p50 / p99",
                 "{:.1f} / {:.1f} ms".format(*_ms(local[b][0]))),
                ("CPU a query in process", f"{local[b][1] * 1000:.1f} ms")] for b in backends}
    per_client = max(25, args.queries // 2)
    for workers in args.workers:
        servers = {b: start_server(map_path, workers, b) for b in backends}
        try:
            http, beside = {b: [] for b in backends}, {b: [] for b in backends}
            cpu = dict.fromkeys(backends, 0.0)
            rates = {(b, n): [] for b in backends for n in (1, 2, 4)}
            cpus = {(b, n): 0.0 for b in backends for n in (1, 2, 4)}
            for _ in range(args.rounds):
                for b, (process, url) in servers.items():
                    beside[b] += in_process({b: localizers[b]}, jpegs,
                                            args.queries // args.rounds)[b][0]
                    before = cpu_seconds(process.pid)
                    http[b] += one_client(url, jpegs, args.queries // args.rounds)
                    cpu[b] += cpu_seconds(process.pid) - before
            for n in (1, 2, 4):
                for _ in range(args.rounds):
                    for b, (process, url) in servers.items():
                        before = cpu_seconds(process.pid)
                        rates[b, n].append(throughput(url, jpegs, n, per_client))
                        cpus[b, n] += cpu_seconds(process.pid) - before
        finally:
            for process, _ in servers.values():
                process.send_signal(signal.SIGTERM)
            for process, _ in servers.values():
                process.wait(30)
        served = f"--workers {workers}"
        if paired:
            speedups += [(f"{served}: throughput, {n} client{'s' * (n > 1)}", paired_speedup(
                rates[backends[1], n], rates[backends[0], n], rate=True)) for n in (1, 2, 4)]
        for b in backends:
            latency = _ms(http[b])
            asked = args.rounds * (args.queries // args.rounds + 3)  # + warm-ups
            rows[b] += [
                (f"{served}: HTTP, 1 client, p50 / p99", f"{latency[0]:.1f} / {latency[1]:.1f} ms"),
                (f"{served}: HTTP overhead at p50", f"{latency[0] - _ms(beside[b])[0]:+.1f} ms"),
                (f"{served}: server CPU a query (1 client)", f"{cpu[b] / asked * 1000:.1f} ms"),
                *((f"{served}: throughput, {n} client{'s' * (n > 1)} (server CPU a query)",
                   f"{np.median(rates[b, n]):.1f} queries/s "
                   f"({cpus[b, n] / (args.rounds * n * (per_client + 1)) * 1000:.1f} ms)")
                  for n in (1, 2, 4)),
            ]
    ocnn = [sys.executable, "-m", "ocnn_cli"]
    colds = {(b, name): [] for b in backends for name in ("query", "help")}
    for _ in range(3):
        for b in backends:
            colds[b, "query"].append(cold([*ocnn, "query", str(image), "--map", str(map_path),
                                           "--json"], b))
            colds[b, "help"].append(cold([*ocnn, "--help"], b))
    for b in backends:
        rows[b] += [
            ("cold `ocnn query img.jpg` (process start to answer)",
             f"{np.median(colds[b, 'query']):.2f} s"),
            ("cold `ocnn --help`", f"{np.median(colds[b, 'help']):.2f} s"),
        ]
    return rows, speedups


def main() -> None:
    from ocnn_cli.models.runtime import BACKENDS

    from ocnn_cli.descriptors import DEFAULT_MODEL, load_embedder
    from ocnn_cli.lab.world.protocol import PANORAMA_SIZE
    from ocnn_cli.mapping import build_map

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=DEFAULT_MODEL)
    parser.add_argument("--exemplars", type=int, default=1000)
    parser.add_argument("--queries", type=int, default=200, help="per latency measurement")
    parser.add_argument("--workers", type=int, nargs="+", default=[1],
                        help="ocnn serve --workers: each in turn")
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument("--rounds", type=int, default=3,
                        help="times each server figure is taken, the backends in turn")
    args = parser.parse_args()

    embedder = load_embedder(args.model)
    folder = world_exemplars(args.exemplars, PANORAMA_SIZE)
    jpegs = query_jpegs(folder, 16)
    with tempfile.TemporaryDirectory(prefix="ocnn-serve-bench-") as tmp:
        map_path = Path(tmp) / "map"
        build_map(folder, map_path, embedder)
        image = Path(tmp) / "img.jpg"
        image.write_bytes(jpegs[0])
        print(f"map: {args.exemplars} world exemplars, model {embedder.name} "
              f"({embedder.input_size[0]}x{embedder.input_size[1]} input); queries: 1920x960 "
              f"JPEG, {len(jpegs[0]) // 1024} KB; {os.cpu_count()} CPUs", flush=True)
        with contextlib.ExitStack() as stack:
            localizers = open_localizers(stack, map_path, args.model, args.backends, jpegs)
            results, speedups = measure(localizers, map_path, image, jpegs, args)

    load = os.getloadavg()[0]
    print(f"\nload average {load:.1f} on {os.cpu_count()} CPUs at the end (wall times grow "
          "with it; CPU times do not)")
    print("\n| measure | "
          + " | ".join(f"--backend {b}" for b in results) + " |")
    print("|---|" + "---|" * len(results))
    for k, (name, _) in enumerate(next(iter(results.values()))):
        print(f"| {name} | " + " | ".join(rows[k][1] for rows in results.values()) + " |")
    if speedups:
        print(f"\n--backend {args.backends[0]}'s speed-up over --backend {args.backends[1]}, "
              "paired (queries asked in turn, rounds):")
        for name, speedup in speedups:
            print(f"speed-up | {name} | {speedup}")


if __name__ == "__main__":
    main()
