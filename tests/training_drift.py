"""How far this machine's golden losses lie from the recorded ones, and how far a 1% change of
the learning rate moves them: the two numbers each recipe's tolerance in
`test_training_golden.py` lies between.

    python tests/training_drift.py                         # every recipe, 3 and 50 steps
    python tests/training_drift.py --recipes netvlad --steps 50

For each recipe and step count it prints (JSON, one line each) the largest relative
difference of a step's loss from the recorded one (``drift``; 0 where this machine recorded
it) and from this machine's own run with the learning rate 1% higher (``sensitivity``). One
thread, like the recording.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch
from test_training_golden import GOLDEN, RECIPES, build_training_set


def largest_relative_difference(a: list[float], b: list[float]) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b) / np.abs(b)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipes", nargs="+", default=sorted(RECIPES), choices=sorted(RECIPES))
    parser.add_argument("--steps", nargs="+", type=int, default=[3, 50])
    parser.add_argument("--lr-factor", type=float, default=1.01)
    args = parser.parse_args()
    torch.set_num_threads(1)
    golden = json.loads(GOLDEN.read_text())
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        folders = {}
        for fixture, samples in (("train_dir", 3), ("default_dir", 4)):
            (root / fixture).mkdir()
            folders[fixture] = build_training_set(root / fixture, samples)
        for recipe in args.recipes:
            losses_of, fixture = RECIPES[recipe]
            for steps in args.steps:
                here = losses_of(folders[fixture], root / f"{recipe}-{steps}", steps)
                moved = losses_of(folders[fixture], root / f"{recipe}-{steps}-lr", steps,
                                  args.lr_factor)
                recorded = golden.get(f"{recipe}/{steps}")
                print(json.dumps({
                    "recipe": recipe, "steps": steps,
                    "drift": None if recorded is None
                    else largest_relative_difference(here, recorded),
                    "sensitivity": largest_relative_difference(moved, here),
                    "lr_factor": args.lr_factor,
                }), flush=True)


if __name__ == "__main__":
    main()
