"""CPU a query outside the network, with OpenCV's thread pool at 1 and 2 threads, in 1 and 2
processes at once (one `ocnn serve` worker, or two).

    .venv/bin/python benchmarks/opencv_threads.py [--queries 200]

Each process decodes a 1920x960 JPEG (at 1/8 scale) and resizes it to the model's input, as
`Localizer.query` does before the network (`ocnn_cli.panorama`), ``--queries`` times; its
CPU seconds (user + system, all its threads) and wall time a query are reported. OpenCV's
pool defaults to one thread a core and its threads wait actively; `ocnn --threads`
(OPENCV_FOR_THREADS_NUM) sets it.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time

import numpy as np


def work(threads: int, queries: int, start: multiprocessing.Event, out) -> None:
    os.environ["OPENCV_FOR_THREADS_NUM"] = str(threads)
    import cv2
    from ocnn_cli.models.images import decode_image, resize

    rng = np.random.default_rng(0)
    image = cv2.resize(rng.integers(0, 255, (120, 240, 3), np.uint8), (1920, 960))
    data = cv2.imencode(".jpg", image)[1].tobytes()
    resize(decode_image(data, "query.jpg", at_least=(80, 160)), (80, 160))  # warm
    start.wait()
    cpu, wall = time.process_time(), time.perf_counter()
    for _ in range(queries):
        resize(decode_image(data, "query.jpg", at_least=(80, 160)), (80, 160))
    out.put(((time.process_time() - cpu) / queries, (time.perf_counter() - wall) / queries))


def run(threads: int, processes: int, queries: int) -> tuple[float, float]:
    context = multiprocessing.get_context("spawn")
    start, out = context.Event(), context.Queue()
    workers = [context.Process(target=work, args=(threads, queries, start, out))
               for _ in range(processes)]
    for worker in workers:
        worker.start()
    time.sleep(3)  # every process imported and warm
    start.set()
    results = [out.get(timeout=600) for _ in workers]
    for worker in workers:
        worker.join()
    return (float(np.mean([r[0] for r in results])) * 1000,
            float(np.mean([r[1] for r in results])) * 1000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=200)
    args = parser.parse_args()
    print("| OpenCV threads | processes at once | CPU a query | wall a query |\n|---|---|---|---|")
    for _ in range(2):  # twice, interleaved: the machine's load changes
        for processes in (1, 2):
            for threads in (1, 2):
                cpu, wall = run(threads, processes, args.queries)
                print(f"| {threads} | {processes} | {cpu:.2f} ms | {wall:.2f} ms |", flush=True)
    print(f"\nload average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs at the end")


if __name__ == "__main__":
    main()
