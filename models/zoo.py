"""Checkpoints of every kind of model: safetensors weights with a JSON card beside them.

`NAME.safetensors` holds the tensors (float32, or float16 to halve the size), `NAME.onnx` the
network exported for inference (embedders only: what the query path runs, models/runtime.py)
and `NAME.json` says what they are: the card's ``format`` names the kind of model (O-CNN,
NetVLAD, PoseNet), then the architecture (enough to rebuild the network), how it was trained,
and the sha256 of the weights file and of the exported graph. Loading never unpickles, and
refuses (CheckpointError, naming the file) weights or graphs that do not match their card.
`load_model("ocnn-clcr")` looks in models/weights/; a path loads that file.

Kinds register themselves (timm-style): a card module defines a `Card` subclass with its
``FORMAT`` and `build_model`, and calls `register(CardClass)`; the model class names its card
as ``CARD``. The card modules of the embedders are `CARD_MODULES` (no torch: cards and graphs
load without it); the zoo imports them when it first needs to know the kinds. Reading a card
or a graph needs no torch; building, loading or saving a network imports it.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import importlib
import importlib.metadata
import json
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file

if TYPE_CHECKING:
    import torch

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
# Modules that register a kind of checkpoint when imported (PoseNet's, models/posenet.py, is
# registered by importing it: only the bench and its training use PoseNet).
CARD_MODULES = ("ocnn_cli.models.ocnn_card", "ocnn_cli.models.netvlad_card")


class CheckpointError(Exception):
    """A checkpoint that cannot be found, read, or trusted."""


def package_version() -> str:
    try:
        return importlib.metadata.version("ocnn")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


@dataclass
class Card:
    """What a checkpoint is and where it came from: the fields every kind's card has.

    A kind's subclass sets ``FORMAT``, the type of ``config``, its own fields, and how the
    card reads and writes its JSON (the layouts of shipped cards are kept as they are).
    """

    FORMAT: ClassVar[str] = ""
    EXPORTED: ClassVar[bool] = False  # an embedder: its network ships as NAME.onnx too

    config: Any
    command: str = ""  # the exact training command line
    recipe: str = ""  # the named recipe it was trained with (models/recipes.py), if any
    data_fingerprint: str = ""
    date: str = ""
    code_version: str = ""
    dtype: str = "float32"
    sha256: str = ""
    onnx_sha256: str = ""  # of NAME.onnx, for the kinds that are EXPORTED

    @classmethod
    def for_model(cls, model: torch.nn.Module, **values: Any) -> Card:
        """A card for a trained model: its config, and the given fields."""
        return cls(config=model.config, **values)

    @classmethod
    def default_code_version(cls) -> str:
        return package_version()

    def build_model(self) -> torch.nn.Module:
        """A fresh, untrained model of the card's architecture (ValueError if it has none)."""
        raise NotImplementedError

    def fields_json(self) -> dict:
        """The card's own fields (not the config) as JSON values."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "config"}

    @classmethod
    def fields_from_json(cls, data: dict) -> dict:
        """The card's own fields present in ``data``."""
        own = {f.name for f in fields(cls)} - {"config"}
        return {k: data[k] for k in own if k in data}

    def to_json(self) -> dict:
        raise NotImplementedError

    @classmethod
    def from_json(cls, data: dict) -> Card:
        raise NotImplementedError


# format -> card class (filled by `register`).
_CARDS: dict[str, type[Card]] = {}


def register(card: type[Card]) -> None:
    """Make a kind of checkpoint known: cards of ``card.FORMAT`` parse as ``card``."""
    _CARDS[card.FORMAT] = card


def _kinds() -> dict[str, type[Card]]:
    for module in CARD_MODULES:
        importlib.import_module(module)
    return _CARDS


def card_class(model: torch.nn.Module) -> type[Card]:
    card = getattr(type(model), "CARD", None)
    if card is None:
        raise TypeError(f"no checkpoint kind is registered for {type(model).__name__}")
    return card


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def card_path(weights: Path) -> Path:
    return Path(weights).with_suffix(".json")


def graph_path(weights: Path) -> Path:
    return Path(weights).with_suffix(".onnx")


def write_weights(model: torch.nn.Module, path: str | Path, fp16: bool = False) -> Path:
    """PATH.safetensors from a module's state dict, atomically (float16 if asked)."""
    import torch
    from safetensors.torch import save_file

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
    path = card_path(weights)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(card, indent=2) + "\n")
    os.replace(tmp, path)


def check_sha256(path: Path, sha256: str, what: str) -> None:
    """CheckpointError unless ``path`` exists and its sha256 is the card's."""
    if not path.exists():
        raise CheckpointError(f"{path}: {what} missing")
    digest = sha256_of(path)
    if digest != sha256:
        raise CheckpointError(
            f"{path}: sha256 {digest[:12]}... does not match its card's {str(sha256)[:12]}..."
            " (file changed or replaced)"
        )


def read_weights(weights: Path, sha256: str) -> dict[str, np.ndarray]:
    """The tensors of a weights file whose sha256 is the card's; CheckpointError otherwise."""
    check_sha256(weights, sha256, "weights file")
    try:
        return load_file(str(weights))
    except SafetensorError as exc:
        raise CheckpointError(f"{weights}: unreadable safetensors: {exc}") from exc


def read_graph(weights: Path, card: Card) -> Path:
    """The exported graph beside ``weights``, checked against the card (CheckpointError)."""
    graph = graph_path(weights)
    if not card.onnx_sha256:
        raise CheckpointError(f"{card_path(weights)}: no exported network in the card "
                              f"(export it: ocnn train export {weights})")
    check_sha256(graph, card.onnx_sha256, "exported network")
    return graph


def load_weights_into(model: torch.nn.Module, tensors: dict[str, np.ndarray],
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
    import torch

    # Copies into the model's own dtype.
    model.load_state_dict({k: torch.from_numpy(v) for k, v in tensors.items()}, strict=True)


def save_checkpoint(model: torch.nn.Module, path: str | Path, *, fp16: bool = False,
                    **values: Any) -> Card:
    """Write PATH.safetensors, PATH.onnx (an embedder's) and PATH.json, each atomically;
    return the card.

    ``values`` are the card's fields (command, data_fingerprint, ...) for the model's kind;
    the date, dtype, sha256s and (unless given) code version are filled in here.
    """
    cls = card_class(model)
    card = cls.for_model(model, **values)
    weights = write_weights(model, path, fp16)
    card = dataclasses.replace(
        card,
        date=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        code_version=card.code_version or cls.default_code_version(),
        dtype="float16" if fp16 else "float32",
        sha256=sha256_of(weights),
    )
    if cls.EXPORTED:  # the network as the runtime will run it: the weights as loaded
        loaded, _ = _loaded(weights, card)
        card = dataclasses.replace(card, onnx_sha256=_export(loaded, weights))
    write_card(weights, card.to_json())
    return card


def _export(model: torch.nn.Module, weights: Path) -> str:
    from ocnn_cli.models.export import export_onnx

    return sha256_of(export_onnx(model, graph_path(weights)))


def export_checkpoint(name_or_path: str | Path) -> Card:
    """(Re-)export a checkpoint's network to NAME.onnx beside it and record it in its card."""
    weights = resolve(name_or_path)
    model, card = load_model(weights)
    if not card.EXPORTED:
        raise CheckpointError(f"{weights}: a {card.FORMAT} checkpoint is not an embedder; "
                              "only embedders are exported")
    card = dataclasses.replace(card, onnx_sha256=_export(model, weights))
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


def load_card(name_or_path: str | Path) -> Card:
    """Read and parse a checkpoint's card, as the class its ``format`` names."""
    path = card_path(resolve(name_or_path))
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"{path}: model card missing") from exc
    except (ValueError, OSError) as exc:
        raise CheckpointError(f"{path}: unreadable model card: {exc}") from exc
    kinds = _kinds()
    found = data.get("format") if isinstance(data, dict) else None
    if found not in kinds:
        raise CheckpointError(
            f"{path}: unknown card format {found!r} (known: {', '.join(sorted(kinds))})"
        )
    try:
        return kinds[found].from_json(data)
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: bad model card: {exc}") from exc


def load_model(name_or_path: str | Path,
               data_fingerprint: str | None = None) -> tuple[torch.nn.Module, Card]:
    """The network (eval mode, float32) and its card; refuses weights unlike their card and,
    when ``data_fingerprint`` is given, a model trained on other data."""
    weights = resolve(name_or_path)
    card = load_card(weights)
    if data_fingerprint is not None and card.data_fingerprint != data_fingerprint:
        raise CheckpointError(
            f"{card_path(weights)}: trained on data {card.data_fingerprint!r}, "
            f"not {data_fingerprint!r}"
        )
    return _loaded(weights, card)


def _loaded(weights: Path, card: Card) -> tuple[torch.nn.Module, Card]:
    tensors = read_weights(weights, card.sha256)
    try:
        model = card.build_model()
    except ValueError as exc:
        raise CheckpointError(f"{card_path(weights)}: {exc}") from exc
    load_weights_into(model, tensors, weights)
    return model.eval(), card


def _loadable_card(weights: Path) -> bool:
    try:
        load_card(weights)
    except CheckpointError:
        return False
    return True


def list_models(directory: str | Path | None = None) -> list[str]:
    """Names of the checkpoints `load_model` can load in a directory, default the shipped."""
    folder = WEIGHTS_DIR if directory is None else Path(directory)
    return sorted(p.stem for p in folder.glob("*.safetensors") if _loadable_card(p))
