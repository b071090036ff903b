"""Fitting a checkpoint's "not in the map" rule on training scenes, weights unchanged.

The training scenes are rendered as the evaluation scenes are (`ocnn world generate DIR
--split train-maps`: a mapping path and localization queries a scene), and asked as the
benchmark asks the evaluation scenes (`ocnn_cli/lab/bench/precision_recall.py`): each room
left out of its scene's map in turn, with queries of the other scenes too, ranked as the
Localizer ranks (`ocnn_cli/ranking.py`), so the rule reads what it reads when shipped. The
rule fitted on those answers goes into the JSON card (O-CNN or NetVLAD); the weights and
their sha256 stay as they are.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ocnn_cli.descriptors import load_embedder
from ocnn_cli.lab.bench.methods import EmbeddingMethod
from ocnn_cli.lab.bench.precision_recall import embedding_scores, load_scenes, make_trials
from ocnn_cli.lab.world.scenes import TEST_SCENES
from ocnn_cli.models.openset import (
    RULE_FEATURES,
    TARGET_PRECISION,
    OpenSetError,
    OpenSetRule,
    fit_rule,
)
from ocnn_cli.models.zoo import resolve, write_card

OUTSIDERS = 400  # queries of other scenes asked of each reduced map (the bench: 2 x 200)


def fit_card_rule(model: str, maps_dirs: Path | list[Path],
                  target_precision: float = TARGET_PRECISION,
                  progress: Callable[[int, int], None] | None = None) -> OpenSetRule:
    """The rule for ``model`` (a shipped name or checkpoint path) from training-scene maps:
    one folder or several (the shipped rules pool a dense and a sparse layout, so that the
    threshold holds at either map density). Each folder's reduced maps are asked its own
    queries."""
    if model == "pixels":
        raise OpenSetError("pixels: has no model card to hold a rule")
    folders = [Path(maps_dirs)] if isinstance(maps_dirs, (str, Path)) else list(maps_dirs)
    layouts = []
    for folder in folders:
        scenes = load_scenes(folder)
        unseen = [s.name for s in scenes if s.name in TEST_SCENES]
        if unseen:
            raise OpenSetError(f"{folder}: holds evaluation scene(s) {', '.join(unseen)}; the "
                               "rule is fitted on training scenes only")
        if len(scenes) < 2:
            raise OpenSetError(f"{folder}: needs the maps of two or more training scenes")
        layouts.append((scenes, make_trials(scenes, per_other=OUTSIDERS // (len(scenes) - 1))))
    embedder = load_embedder(model)
    method = EmbeddingMethod(embedder.name, embedder)
    answers = [embedding_scores(method, scenes, trials, progress) for scenes, trials in layouts]
    features = {k: np.concatenate([a.features[k] for a in answers]) for k in RULE_FEATURES}
    return fit_rule(features, np.concatenate([a.correct for a in answers]),
                    np.concatenate([a.in_map for a in answers]), RULE_FEATURES,
                    target_precision,
                    fitted={"data": [str(f) for f in folders],
                            "scenes": sorted({s.name for scenes, _ in layouts for s in scenes}),
                            "maps": sum(len(trials) for _, trials in layouts)})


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
