"""The evaluation splits on disk: generated once, then reused by every bench run.

A split's folder is named after every setting that decides it (`TestSplit.name`), so a
changed protocol never silently reuses an old split.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from ocnn_cli.lab.workers import default_workers
from ocnn_cli.lab.world.datasets import generate_test_set
from ocnn_cli.lab.world.protocol import SPARSE_SPACING, TestSplit
from ocnn_cli.lab.world.scenes import TEST_SCENES

DATA_DIR = Path("ocnn-data")
COMPLETE = ".complete"
# The paper's protocol, both conditions (`ocnn bench`'s default).
EVAL_SPLIT = TestSplit(rearranged=True)
# `bench --metric all --quick`: a small split of its own, sparse lanes, 8 queries a room
# (152 in all, as many as the 50 a scene it had before), views cut from the panoramas (a
# smoke run, not the results).
QUICK_SPLIT = TestSplit(spacing=SPARSE_SPACING, queries_per_room=8, nfov_size=0,
                        rearranged=True)


# `ocnn bench --split val`, where settings are chosen: the validation scenes (held out of
# training) in the evaluation split's layout, both conditions, without NFoV views (no choice
# made there reads them; `ocnn world generate OUT --split val --rearranged` writes it).
VALIDATION_SPLIT = replace(EVAL_SPLIT, nfov_size=0)


def default_test_dir(split: TestSplit = EVAL_SPLIT,
                     scenes: Sequence[str] = TEST_SCENES) -> Path:
    if tuple(scenes) == TEST_SCENES:
        return DATA_DIR / split.name
    return DATA_DIR / f"val-{'-'.join(scenes)}-{split.name}"


def ensure_test_split(
    data: Path | None,
    split: TestSplit = EVAL_SPLIT,
    progress: Callable[[int, int], None] | None = None,
    on_stage: Callable[[str], None] | None = None,
    scenes: Sequence[str] = TEST_SCENES,
) -> Path:
    """``data`` as given, or ``split`` of ``scenes`` rendered into place atomically if missing
    (in one render process a core; ``on_stage`` is told first, since it takes minutes)."""
    if data is not None:
        if not Path(data).is_dir():
            raise FileNotFoundError(f"{data}: no such evaluation folder")
        return Path(data)
    target = default_test_dir(split, scenes)
    if (target / COMPLETE).exists():
        return target
    staging = target.with_name(target.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    if on_stage is not None:
        on_stage(f"rendering the evaluation split once into {target} "
                 f"({default_workers()} process(es))")
    try:
        generate_test_set(staging, split, tuple(scenes), progress=progress,
                          workers=default_workers())
    except BaseException:  # Ctrl-C, SIGTERM: no half-rendered folder left behind
        shutil.rmtree(staging, ignore_errors=True)
        raise
    (staging / COMPLETE).touch()
    shutil.rmtree(target, ignore_errors=True)
    staging.rename(target)
    return target
