"""The evaluation split on disk: generated once, then reused by every bench run."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

from ocnn_cli.world.datasets import generate_test_set

EVAL_SIZE = (128, 256)  # the world default; models resize to their own input size
EVAL_QUERIES = 400  # localization queries per scene
COMPLETE = ".complete"


def default_test_dir(size=EVAL_SIZE, seed: int = 0, queries: int = EVAL_QUERIES) -> Path:
    return Path("ocnn-data") / f"test-{size[0]}x{size[1]}-seed{seed}-q{queries}"


def ensure_test_split(
    data: Path | None,
    size: tuple[int, int] = EVAL_SIZE,
    seed: int = 0,
    queries: int = EVAL_QUERIES,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """``data`` as given, or the default split, rendered into place atomically if missing."""
    if data is not None:
        if not Path(data).is_dir():
            raise FileNotFoundError(f"{data}: no such evaluation folder")
        return Path(data)
    target = default_test_dir(size, seed, queries)
    if (target / COMPLETE).exists():
        return target
    staging = target.with_name(target.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    generate_test_set(staging, size=size, seed=seed, queries=queries, progress=progress)
    (staging / COMPLETE).touch()
    shutil.rmtree(target, ignore_errors=True)
    staging.rename(target)
    return target
