"""The track's filter step against the query it rides on, frame by frame, side by side.

    .venv/bin/python benchmarks/tracking.py [--model ocnn-clcr] [--frames 150] [--load 2]

A map of home-11 (its mapping path, an exemplar every 0.1 m, through the product's
`build_map`) and one robot walk of ``--frames`` frames (lab/world/walks.py, with noisy
odometry) are rendered at the model's input size. Each frame goes through
`Tracking.frame` (the query: decode, embed, search, answer) and `Tracking.step` (the filter);
the service's extra cost a frame, the state's round trip through bytes, is timed too, and
the two together (what a service's frame adds to its query). Then the same again with
``--load`` more busy processes beside it. Medians on this machine, in one run, with the
load average at the end of each pass.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from ocnn_cli.models.tracking import Odometry, TrackState

from ocnn_cli.descriptors import DEFAULT_MODEL, load_embedder
from ocnn_cli.lab.world.datasets import mapping_samples
from ocnn_cli.lab.world.render import Appearance, render_panoramas
from ocnn_cli.lab.world.scenes import load_scene
from ocnn_cli.lab.world.walks import noisy_odometry, random_walk
from ocnn_cli.localize import Localizer
from ocnn_cli.mapping import build_map
from ocnn_cli.tracking import Tracking


def _busy(stop: multiprocessing.Event) -> None:
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def _pass(tracking: Tracking, frames: np.ndarray, odometry: np.ndarray) -> dict[str, list]:
    state = TrackState()
    times: dict[str, list] = {"query": [], "filter": [], "state round trip": []}
    for k, image in enumerate(frames):
        start = time.perf_counter()
        frame = tracking.frame(image, 0.2 * k)
        queried = time.perf_counter()
        tracking.step(state, frame, Odometry(*map(float, odometry[k])) if k else None, 5)
        stepped = time.perf_counter()
        state = TrackState.from_bytes(state.to_bytes())
        done = time.perf_counter()
        times["query"].append(queried - start)
        times["filter"].append(stepped - queried)
        times["state round trip"].append(done - stepped)
    return times


def _report(label: str, times: dict[str, list]) -> None:
    query = np.median(times["query"][5:])  # the first frames warm caches
    times["filter + round trip"] = list(np.add(times["filter"], times["state round trip"]))
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"{label} (load average {load})")
    for name, samples in times.items():
        a = np.asarray(samples[5:]) * 1000
        p10, p90 = np.percentile(a, [10, 90])
        print(f"  {name:17s} {np.median(a):8.3f} ms (p10 {p10:.3f}, p90 {p90:.3f}); "
              f"{np.median(a) / (query * 1000):6.3f} x the query")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=DEFAULT_MODEL)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--load", type=int, default=2, help="busy processes for the 2nd pass")
    args = parser.parse_args()

    embedder = load_embedder(args.model)
    scene = load_scene("home-11")
    rng = np.random.default_rng(0)
    mapping = mapping_samples(scene, 0.1)
    walk = random_walk(scene, rng, args.frames)
    odometry = noisy_odometry(walk, rng)
    frames = render_panoramas(scene, walk.poses, embedder.input_size, Appearance.random(rng))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "panos"
        folder.mkdir()
        import cv2

        rows = ["name,x,y,yaw_deg"]
        poses = np.array([[s.x, s.y, s.yaw_deg] for s in mapping])
        for i, image in enumerate(render_panoramas(scene, poses, embedder.input_size)):
            cv2.imwrite(str(folder / f"{i:05d}.png"), image[..., ::-1])
            rows.append(f"{i:05d}.png,{poses[i, 0]},{poses[i, 1]},{poses[i, 2]}")
        (folder / "poses.csv").write_text("\n".join(rows) + "\n")
        build_map(folder, Path(tmp) / "map", embedder)
        with Localizer.open(Path(tmp) / "map", embedder) as localizer:
            tracking = Tracking(localizer)
            print(f"model {embedder.name}, {len(mapping)} exemplars, {args.frames} frames, "
                  f"torch threads {torch.get_num_threads()}")
            _report("the machine as it is", _pass(tracking, frames, odometry))
            stop = multiprocessing.Event()
            busy = [multiprocessing.Process(target=_busy, args=(stop,))
                    for _ in range(args.load)]
            for process in busy:
                process.start()
            try:
                _report(f"with {args.load} busy processes", _pass(tracking, frames, odometry))
            finally:
                stop.set()
                for process in busy:
                    process.join()


if __name__ == "__main__":
    main()
