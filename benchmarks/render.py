"""Panoramas per second of the world renderer, single and batched, at two sizes.

    .venv/bin/python benchmarks/render.py                 # home-11, batch 1 and 81
    .venv/bin/python benchmarks/render.py --scene office-03 --reps 5 --nfov

Each figure is the best of `reps` runs (this machine's cores are shared, and the minimum is
the least noisy estimate). `wall` runs on all torch threads; `cpu/1t` is process CPU time on
one thread, which other load on the machine barely changes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ocnn_cli.lab.world.render import Appearance, render_nfov, render_panoramas
from ocnn_cli.lab.world.scenes import SCENE_IDS, load_scene


def best_of(reps: int, fn) -> tuple[float, float]:
    """(wall seconds, process CPU seconds) of the fastest of `reps` calls."""
    wall = cpu = float("inf")
    for _ in range(reps):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = min(wall, time.perf_counter() - w), min(cpu, time.process_time() - c)
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="home-11", choices=SCENE_IDS)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--nfov", action="store_true", help="also time the four NFoV views")
    args = parser.parse_args()
    scene = load_scene(args.scene)
    rng = np.random.default_rng(0)
    poses = np.c_[scene.sample_free(rng, 81), rng.uniform(0, 360, 81)]
    looks = [Appearance.random(rng) for _ in range(81)]
    render_panoramas(scene, poses[:1], (32, 64))  # build textures and tables once
    threads = torch.get_num_threads()
    print(f"{args.scene}, torch threads {threads}, best of {args.reps}")
    print(f"{'size':>9} {'batch':>5} {'look':>9} {'wall pano/s':>12} {'cpu/1t pano/s':>14}")
    for size in ((128, 256), (256, 512)):
        for batch in (1, 81):
            for name, look in (("canonical", None), ("changed", looks[:batch])):
                def run(batch=batch, size=size, look=look):
                    render_panoramas(scene, poses[:batch], size, look)

                wall, _ = best_of(args.reps, run)
                torch.set_num_threads(1)
                _, cpu = best_of(args.reps, run)
                torch.set_num_threads(threads)
                print(f"{size[0]}x{size[1]:<5} {batch:>5} {name:>9} {batch / wall:>12.1f} "
                      f"{batch / cpu:>14.1f}")
    if args.nfov:
        wall, _ = best_of(args.reps, lambda: render_nfov(scene, poses[:16], 256))
        print(f"NFoV 4 x 256x256, batch 16: {16 / wall:.1f} poses/s (wall)")


if __name__ == "__main__":
    main()
