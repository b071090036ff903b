"""Checkpoints: safetensors weights with a JSON model card beside them; the shipped defaults.

`NAME.safetensors` holds the tensors (float32, or float16 to halve the size) and `NAME.json`
says what they are: the architecture (enough to rebuild the network), how it was trained,
a feature-distance-to-metres calibration, and the sha256 of the weights file. Loading never
unpickles, and refuses (CheckpointError, naming the file) weights that do not match their
card. `load_model("ocnn-clcr")` looks in models/weights/; a path loads that file.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import importlib.metadata
import json
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from models.ocnn import OCNN, VARIANTS, ModelConfig
from models.openset import check_rule

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
CARD_FORMAT = "ocnn-model-card/1"


class CheckpointError(Exception):
    """A checkpoint that cannot be found, read, or trusted."""


@dataclass
class ModelCard:
    """What a checkpoint is and where it came from (the JSON beside the weights)."""

    config: ModelConfig
    command: str = ""  # the exact training command line
    data_fingerprint: str = ""
    iterations: int = 0
    final_loss: float | None = None
    date: str = ""
    code_version: str = ""
    # Monotone piecewise-linear map: feature distance knots -> metres knots.
    calibration: dict[str, list[float]] = field(default_factory=dict)
    # The "not in the map" rule (models/openset.py), fitted on training data; None: no rule.
    openset: dict | None = None
    dtype: str = "float32"
    sha256: str = ""

    def to_json(self) -> dict:
        out = {"format": CARD_FORMAT, **self.config.as_dict()}
        out["switches"] = asdict(VARIANTS[self.config.variant])
        out.update({f.name: getattr(self, f.name) for f in fields(self) if f.name != "config"})
        return out

    @classmethod
    def from_json(cls, data: dict) -> ModelCard:
        if data.get("format") != CARD_FORMAT:
            raise ValueError(f"not an {CARD_FORMAT} card (format {data.get('format')!r})")
        config_keys = {f.name for f in fields(ModelConfig)}
        config = {k: data[k] for k in config_keys if k in data}
        config["input_size"] = tuple(config["input_size"])
        card = cls(
            config=ModelConfig(**config),
            **{k: data[k] for k in {f.name for f in fields(cls)} - {"config"} if k in data},
        )
        card.openset = check_rule(card.openset)
        if "switches" in data and data["switches"] != card.to_json()["switches"]:
            raise ValueError(
                f"switches {data['switches']} do not match variant {card.config.variant}"
            )
        return card


def _check_calibration(calibration: dict[str, list[float]]) -> dict[str, list[float]]:
    if not calibration:
        return {}
    feature = np.asarray(calibration["feature"], float)
    metres = np.asarray(calibration["metres"], float)
    if feature.shape != metres.shape or feature.ndim != 1 or len(feature) < 2:
        raise ValueError("calibration needs equal-length 'feature' and 'metres' lists (>= 2)")
    if np.any(np.diff(feature) < 0) or np.any(np.diff(metres) < 0):
        raise ValueError("calibration must be non-decreasing in both feature and metres")
    return {"feature": feature.tolist(), "metres": metres.tolist()}


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _card_path(weights: Path) -> Path:
    return weights.with_suffix(".json")


def write_weights(model: torch.nn.Module, path: str | Path, fp16: bool = False) -> Path:
    """PATH.safetensors from a module's state dict, atomically (float16 if asked)."""
    weights = Path(path).with_suffix(".safetensors")
    weights.parent.mkdir(parents=True, exist_ok=True)
    dtype = torch.float16 if fp16 else torch.float32
    tensors = {
        name: (t.to(dtype) if t.is_floating_point() else t).detach().cpu().contiguous()
        for name, t in model.state_dict().items()
    }
    tmp = weights.with_suffix(".safetensors.tmp")
    save_file(tensors, str(tmp))
    os.replace(tmp, weights)
    return weights


def write_card(weights: Path, card: dict) -> None:
    """The JSON card beside a weights file, atomically."""
    card_path = _card_path(weights)
    tmp = card_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(card, indent=2) + "\n")
    os.replace(tmp, card_path)


def read_weights(weights: Path, sha256: str) -> dict[str, torch.Tensor]:
    """The tensors of a weights file whose sha256 is the card's; CheckpointError otherwise."""
    if not weights.exists():
        raise CheckpointError(f"{weights}: weights file missing")
    digest = _sha256(weights)
    if digest != sha256:
        raise CheckpointError(
            f"{weights}: sha256 {digest[:12]}... does not match its card's {str(sha256)[:12]}..."
            " (file changed or replaced)"
        )
    try:
        return load_file(str(weights))
    except SafetensorError as exc:
        raise CheckpointError(f"{weights}: unreadable safetensors: {exc}") from exc


def load_weights_into(model: torch.nn.Module, tensors: dict[str, torch.Tensor],
                      weights: Path) -> None:
    """Copy tensors into a freshly built model, refusing names or shapes it does not have."""
    expected = model.state_dict()
    missing, extra = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
    if missing or extra:
        raise CheckpointError(
            f"{weights}: tensors do not match the card's architecture: "
            f"missing {missing[:5]}, unexpected {extra[:5]}"
        )
    wrong = [k for k in expected if tuple(tensors[k].shape) != tuple(expected[k].shape)]
    if wrong:
        k = wrong[0]
        raise CheckpointError(
            f"{weights}: {len(wrong)} tensor shape(s) differ from the card's architecture, "
            f"e.g. {k}: {tuple(tensors[k].shape)} vs {tuple(expected[k].shape)}"
        )
    model.load_state_dict(tensors, strict=True)  # copies into the model's own dtype


def save_checkpoint(
    model: OCNN,
    path: str | Path,
    *,
    command: str,
    data_fingerprint: str,
    iterations: int,
    final_loss: float | None,
    calibration: dict[str, list[float]] | None = None,
    openset: dict | None = None,
    fp16: bool = False,
    code_version: str | None = None,
) -> ModelCard:
    """Write PATH.safetensors and PATH.json (both atomically); return the card."""
    weights = write_weights(model, path, fp16)
    card = ModelCard(
        config=model.config,
        command=command,
        data_fingerprint=data_fingerprint,
        iterations=int(iterations),
        final_loss=None if final_loss is None else float(final_loss),
        date=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        code_version=code_version or importlib.metadata.version("ocnn"),
        calibration=_check_calibration(calibration or {}),
        openset=check_rule(openset),
        dtype="float16" if fp16 else "float32",
        sha256=_sha256(weights),
    )
    write_card(weights, card.to_json())
    return card


def resolve(name_or_path: str | Path) -> Path:
    """The weights file for a shipped name ("ocnn-clcr") or a path (.safetensors or .json)."""
    path = Path(name_or_path)
    if path.suffix in (".safetensors", ".json") or path.exists() or len(path.parts) > 1:
        return path.with_suffix(".safetensors")
    weights = WEIGHTS_DIR / f"{name_or_path}.safetensors"
    if not weights.exists():
        shipped = ", ".join(list_models()) or "none"
        raise CheckpointError(f"no shipped model {name_or_path!r} (shipped: {shipped})")
    return weights


def load_card(name_or_path: str | Path) -> ModelCard:
    """Read and parse a checkpoint's model card."""
    weights = resolve(name_or_path)
    card_path = _card_path(weights)
    try:
        return ModelCard.from_json(json.loads(card_path.read_text()))
    except FileNotFoundError as exc:
        raise CheckpointError(f"{card_path}: model card missing") from exc
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{card_path}: bad model card: {exc}") from exc


def load_model(name_or_path: str | Path) -> tuple[OCNN, ModelCard]:
    """The network (eval mode, float32) and its card; refuses weights unlike their card."""
    weights = resolve(name_or_path)
    card = load_card(weights)
    tensors = read_weights(weights, card.sha256)
    try:
        model = OCNN(card.config, pretrained=False)
    except ValueError as exc:
        raise CheckpointError(f"{_card_path(weights)}: {exc}") from exc
    load_weights_into(model, tensors, weights)
    return model.eval(), card


def list_models(directory: str | Path | None = None) -> list[str]:
    """Names of the checkpoints (weights with a card) in a directory, default the shipped."""
    folder = WEIGHTS_DIR if directory is None else Path(directory)
    return sorted(p.stem for p in folder.glob("*.safetensors") if _card_path(p).exists())
