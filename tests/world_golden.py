"""Fingerprints of the virtual world, checked in as tests/golden/world.json.

Scene generation depends on the order of random calls: a silent change to it moves every
wall, chair and training pose, and so invalidates the shipped weights and docs/RESULTS.md.
`test_world_golden.py` compares these fingerprints with the checked-in ones.

    python tests/world_golden.py --print    # the current fingerprints as JSON
    python tests/world_golden.py --write    # record them (only for a change that is meant)

A scene's geometry is a sha256 of its rooms, doors and boxes rounded to 0.1 mm (plus readable
counts); its render is one 32x64 panorama at its first mapping exemplar, kept as a sha256 of
the bytes and as 4x4-pixel block means (row-major, RGB), which a test compares with a
tolerance (float rounding differs a little across machines, a moved box does not). The
datasets' poses are a sha256 of every row (appearance included) plus the first rows, readable.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

GOLDEN = Path(__file__).resolve().parent / "golden" / "world.json"
RENDER_SIZE = (32, 64)
BLOCK = 4  # render block means over BLOCK x BLOCK pixels
FIRST_ROWS = 3


def _sha(payload: object) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def _round(values) -> list:
    return np.round(np.asarray(values, np.float64), 4).tolist()


def geometry(scene) -> dict:
    """Counts and a sha256 of everything a scene is made of, rounded to 0.1 mm."""
    from ocnn_cli.lab.world.scenes import BOX_KINDS

    rooms = [{"index": r.index, "name": r.name, "kind": r.kind, "rect": _round(r.rect),
              "wall": r.wall, "floor": r.floor,
              "lights": [[_round(li.position), _round(li.colour)] for li in r.lights]}
             for r in scene.rooms]
    doors = [{"rooms": list(d.rooms), "axis": d.axis, "at": _round(d.at),
              "span": _round(d.span)} for d in scene.doors]
    boxes = {"boxes": _round(scene.boxes), "face_tex": scene.face_tex.tolist(),
             "face_uv": _round(scene.face_uv), "box_kind": scene.box_kind.tolist(),
             "box_room": scene.box_room.tolist()}
    counts = {kind: int((scene.box_kind == i).sum()) for i, kind in enumerate(BOX_KINDS)}
    return {"rooms": len(scene.rooms), "doors": len(scene.doors), "boxes": counts,
            "area_m2": round(scene.total_area, 2),
            "sha256": _sha({"rooms": rooms, "doors": doors, **boxes})}


def render(scene) -> dict:
    """One small canonical panorama at the scene's first (sparse) mapping exemplar."""
    from ocnn_cli.lab.world.datasets import mapping_samples
    from ocnn_cli.lab.world.render import render_panoramas

    first = mapping_samples(scene, spacing=0.5)[0]
    image = render_panoramas(scene, [[first.x, first.y, first.yaw_deg]], RENDER_SIZE)[0]
    h, w = RENDER_SIZE
    blocks = image.reshape(h // BLOCK, BLOCK, w // BLOCK, BLOCK, 3).mean(axis=(1, 3))
    return {"pose": [first.x, first.y, first.yaw_deg],
            "sha256": hashlib.sha256(image.tobytes()).hexdigest(),
            "mean_rgb": np.round(image.reshape(-1, 3).mean(axis=0), 3).tolist(),
            "block_means": np.round(blocks, 2).reshape(-1).tolist()}


def samples_digest(samples) -> dict:
    """A sha256 of every sample (pose, labels and look) and the first rows, readable."""
    rows = [{**s.row(), "appearance": None if s.appearance is None else asdict(s.appearance)}
            for s in samples]
    first = json.loads(json.dumps(rows[:FIRST_ROWS]))  # as the JSON file reads back
    return {"count": len(rows), "sha256": _sha(rows), "first": first}


def scenes_fingerprint() -> dict:
    """Geometry and one render of every scene (fast: what the cross-process test compares)."""
    import torch

    from ocnn_cli.lab.world.scenes import SCENE_IDS, load_scene

    torch.set_num_threads(1)
    return {s: {"geometry": geometry(load_scene(s)), "render": render(load_scene(s))}
            for s in SCENE_IDS}


def splits_fingerprint() -> dict:
    """The default training split, and per test scene the sparse split (`--spacing 0.5
    --queries 400`, the split the shipped results were measured on)."""
    from ocnn_cli.lab.world import datasets
    from ocnn_cli.lab.world.scenes import TEST_SCENES, TRAIN_SCENES_BEFORE_HOLDOUT, load_scene

    train, first = [], 0
    for scene_id in TRAIN_SCENES_BEFORE_HOLDOUT:  # the golden predates the hold-out
        train += datasets.training_samples(load_scene(scene_id), first_place=first)
        first = 1 + dict(train[-1].extra)["place"]
    out = {"train": samples_digest(train)}
    for scene_id in TEST_SCENES:
        scene = load_scene(scene_id)
        mapping = datasets.mapping_samples(scene, spacing=0.5)
        out[f"{scene_id}/sparse-mapping"] = samples_digest(mapping)
        out[f"{scene_id}/sparse-localization"] = samples_digest(
            datasets.localization_samples(scene, mapping, 400))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description="Fingerprints of the virtual world.")
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--print", action="store_true", help="print the scene fingerprints")
    what.add_argument("--write", action="store_true", help=f"record everything in {GOLDEN}")
    args = parser.parse_args()
    if args.print:
        json.dump(scenes_fingerprint(), sys.stdout, sort_keys=True)
        return
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    golden = {"scenes": scenes_fingerprint(), "splits": splits_fingerprint()}
    text = json.dumps(golden, indent=1, sort_keys=True)
    # lists of numbers on one line each
    text = re.sub(r"\[[-\d.,\s]*\]", lambda m: " ".join(m.group(0).split()), text)
    GOLDEN.write_text(text + "\n")
    print(f"wrote {GOLDEN}")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    main()
