"""`ocnn --threads N query` on idle cores and on busy ones, side by side in one run.

    .venv/bin/python benchmarks/threads.py [--images 60] [--rounds 3] [--model ocnn-clcr]

One `ocnn query DIR --json` process over ``--images`` 1024x512 JPEG panoramas (the world's
photographs side by side, shifted) against a map of half as many, for each thread setting,
timed from start to exit (model loading included). Busy: one busy-loop process per core
(`os.cpu_count()` of them, `while True: pass`) runs during every timed run. Within a round
the settings run one after the other; each is reported as the median of the rounds, as a
ratio to one thread's median under the same load, and as its ratio to one thread in each
round (the runs next to each other, under the same outside load). "spinning" is how OpenMP
threads waited before `ocnn` set OMP_WAIT_POLICY=PASSIVE: GNU OpenMP's default of 300,000
spins (GOMP_SPINCOUNT=300000 restores it).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "ocnn_cli" / "lab" / "world" / "assets"
SIZE = (512, 1024)
# (label, threads, extra environment)
SETTINGS = (
    ("1 thread", 1, {}),
    ("2 threads", 2, {}),
    ("2 threads, spinning (before)", 2, {"GOMP_SPINCOUNT": "300000"}),
)


def panoramas(folder: Path, count: int, offset: int) -> None:
    """``count`` distinct 2:1 JPEGs: four photographs side by side, rolled per index."""
    photos = [cv2.imread(str(p)) for p in sorted(ASSETS.glob("*.jpg"))]
    height, width = SIZE
    folder.mkdir(parents=True)
    for i in range(offset, offset + count):
        tiles = [cv2.resize(photos[(i + k) % len(photos)], (width // 4, height),
                            interpolation=cv2.INTER_AREA) for k in range(4)]
        image = np.roll(np.concatenate(tiles, axis=1), i * 13, axis=1)
        cv2.imwrite(str(folder / f"q{i:03d}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 90])


def _env(extra: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS", "OCNN_THREADS")}
    return {**env, **extra}


def ocnn(*args: str, extra: dict[str, str] | None = None) -> float:
    """Seconds for one `ocnn` process, start to exit; it must succeed."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "ocnn_cli", *args], capture_output=True,
                          text=True, env=_env(extra or {}), cwd=ROOT)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"ocnn {' '.join(args)} failed: {done.stderr.strip()}")
    return elapsed


@contextmanager
def busy_cores(on: bool):
    """One busy-loop process per core while the block runs (none when not ``on``)."""
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
             for _ in range(os.cpu_count() or 1)] if on else []
    try:
        time.sleep(0.5 if on else 0)
        yield
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--model", default="ocnn-clcr")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        exemplars, queries, map_path = Path(tmp, "exemplars"), Path(tmp, "queries"), Path(tmp,
                                                                                          "map")
        panoramas(exemplars, max(args.images // 2, 1), 0)
        panoramas(queries, args.images, 1000)
        ocnn("--threads", "1", "map", "build", str(exemplars), "--map", str(map_path),
             "--model", args.model, "-q")
        times: dict[tuple[bool, str], list[float]] = {}
        for round_ in range(args.rounds):
            for busy in (False, True):
                for label, threads, extra in SETTINGS:
                    with busy_cores(busy):
                        seconds = ocnn("--threads", str(threads), "query", str(queries),
                                       "--map", str(map_path), "--json", extra=extra)
                    times.setdefault((busy, label), []).append(seconds)
                    print(f"round {round_ + 1} {'busy' if busy else 'idle'} {label}: "
                          f"{seconds:.1f} s", file=sys.stderr, flush=True)

    print(f"\n`ocnn query` over {args.images} {SIZE[1]}x{SIZE[0]} JPEGs, model {args.model}, "
          f"{os.cpu_count()} CPUs; median of {args.rounds} rounds (start to exit)")
    print(f"{'cores':<6} {'setting':<30} {'seconds':>8} {'vs 1 thread':>12} "
          f"{'per round':>24}")
    for busy in (False, True):
        one = times[(busy, SETTINGS[0][0])]
        for label, _, _ in SETTINGS:
            median = float(np.median(times[(busy, label)]))
            paired = np.array(times[(busy, label)]) / np.array(one)  # the same round's 1 thread
            rounds = ", ".join(f"{r:.2f}" for r in paired)
            print(f"{'busy' if busy else 'idle':<6} {label:<30} {median:8.2f} "
                  f"{median / float(np.median(one)):11.2f}x {rounds:>24}")
    print(f"busy: {os.cpu_count()} busy-loop processes beside each run; load average "
          f"{os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
