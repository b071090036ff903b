"""Fitting a checkpoint's "not in the map" rule on a world training set, weights unchanged.

`ocnn train` fits the rule of a new O-CNN checkpoint itself; this refits the rule of an
existing card (O-CNN or NetVLAD), e.g. the shipped ones, rewriting the JSON card only: the
weights and their sha256 stay as they are.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from models.openset import TARGET_PRECISION, OpenSetError, OpenSetRule, fit_open_set_rule
from models.training import load_training_set
from models.zoo import resolve, write_card
from ocnn_cli.descriptors import load_embedder

BATCH = 64


def fit_card_rule(model: str, data_dir: Path, target_precision: float = TARGET_PRECISION,
                  progress: Callable[[int, int], None] | None = None) -> OpenSetRule:
    """The rule for ``model`` (a shipped name or checkpoint path) from a training set."""
    if model == "pixels":
        raise OpenSetError("pixels: has no model card to hold a rule")
    embedder = load_embedder(model)
    data = load_training_set(Path(data_dir), embedder.input_size)
    chunks = []
    for start in range(0, len(data), BATCH):
        chunks.append(embedder.embed(data.images[start:start + BATCH]))
        if progress:
            progress(min(start + BATCH, len(data)), len(data))
    rule = fit_open_set_rule(np.concatenate(chunks), data.scenes, data.rooms,
                             data.places, data.positions, embedder.roll, embedder.calibration,
                             target_precision=target_precision)
    if rule is None:
        raise OpenSetError(f"{data_dir}: too small to fit a rule (it needs several rooms, "
                           "with right and wrong answers among them)")
    rule.fitted = {"data": str(data_dir), "data_fingerprint": data.fingerprint, **rule.fitted}
    return rule


def write_card_rule(model: str, rule: OpenSetRule) -> Path:
    """Put ``rule`` in the checkpoint's card, right after its calibration (or its training
    settings), atomically; the weights are not touched. Returns the card's path."""
    weights = resolve(model)
    card_path = weights.with_suffix(".json")
    card = json.loads(card_path.read_text())
    anchor = "calibration" if "calibration" in card else "training"
    out = {}
    for key, value in card.items():
        if key != "openset":
            out[key] = value
        if key == anchor:
            out["openset"] = rule.to_json()
    out.setdefault("openset", rule.to_json())
    write_card(weights, out)
    return card_path

