"""The bench's methods by name (O-CNN variants, baselines, checkpoint paths).

O-CNN variants and ``pixels`` run through the product's own map and query path
(`build_map`, `Localizer.query`), so the bench measures what a user gets. Each row is the
paper's single stage (``rerank="none"``) but the ``-rerank`` rows, which add the second stage
(ocnn_cli/rerank.py) as the product runs it by default; the ablation variants stay
single-stage.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ocnn_cli.descriptors import Embedder, load_embedder
from ocnn_cli.lab.bench.disloc_method import DislocMethod
from ocnn_cli.lab.bench.method import Method, Predictions
from ocnn_cli.lab.bench.posenet_method import PoseNetMethod
from ocnn_cli.lab.navigation.field import EmbedderField
from ocnn_cli.lab.navigation.policy import DistanceField
from ocnn_cli.localize import Localizer
from ocnn_cli.mapping import build_map
from ocnn_cli.models.posenet import PoseNetConfig
from ocnn_cli.models.poses import read_poses
from ocnn_cli.models.zoo import list_models


class EmbeddingMethod(Method):
    """A descriptor (O-CNN checkpoint or pixels) searched through a real map."""

    has_distance = True

    def __init__(self, name: str, embedder: Embedder, rerank: str | int = "none") -> None:
        self.name = name
        self.embedder = embedder
        self.rerank = rerank
        self.has_rotation = embedder.roll

    def navigator(self) -> DistanceField:
        return EmbedderField(self.embedder)

    def localize(self, mapping_dir: Path, queries_dir: Path) -> Predictions:
        return self.localize_each(mapping_dir, [queries_dir])[0]

    def localize_each(self, mapping_dir: Path, queries_dirs: list[Path]) -> list[Predictions]:
        """One map of ``mapping_dir``, searched by every query folder in turn."""
        with tempfile.TemporaryDirectory(prefix="ocnn-bench-") as tmp:
            map_path = Path(tmp) / "map"
            build_map(mapping_dir, map_path, self.embedder)
            with Localizer.open(map_path, self.embedder) as localizer:
                return [self._search(localizer, Path(q)) for q in queries_dirs]

    def _search(self, localizer: Localizer, queries_dir: Path) -> Predictions:
        names = list(read_poses(queries_dir / "poses.csv"))
        exemplar, rotation, distance, metres, seconds = [], [], [], [], []
        start = time.perf_counter()
        for name in names:
            result = localizer.query(queries_dir / name, top_k=1, rerank=self.rerank)
            now = time.perf_counter()
            seconds.append(now - start)
            start = now
            exemplar.append(result.best.name)
            rotation.append(result.best.rotation_deg if self.has_rotation else np.nan)
            distance.append(result.best.feature_distance)
            metres.append(np.nan if result.metres is None else result.metres)
        return Predictions(
            exemplar=exemplar,
            rotation_deg=np.asarray(rotation) if self.has_rotation else None,
            feature_distance=np.asarray(distance),
            metres=np.asarray(metres),
            seconds_per_query=seconds,
        )


def _ocnn(variant: str) -> Callable[[], Method]:
    return lambda: EmbeddingMethod(f"ocnn-{variant}", load_embedder(f"ocnn-{variant}"))


def _reranked(model: str) -> Callable[[], Method]:
    """The model with its second stage as the product runs it (`rerank="auto"`)."""
    return lambda: EmbeddingMethod(f"{model}-rerank", load_embedder(model), "auto")


def _posenet(progress: Callable[[int, int], None] | None = None, **settings) -> Method:
    """PoseNet with its default PoseNetConfig, or these settings changed (e.g. iterations);
    ``progress(step, total)`` follows its per-map training."""
    return PoseNetMethod(config=dataclasses.replace(PoseNetConfig(), **settings),
                         progress=progress)


METHODS: dict[str, Callable[..., Method]] = {
    **{f"ocnn-{v}": _ocnn(v) for v in ("clcr", "l", "lc", "lcr", "cl", "clc", "clr")},
    "ocnn-clcr-rerank": _reranked("ocnn-clcr"),
    "ocnn-clcr-ablation": _ocnn("clcr-ablation"),
    "pixels": lambda: EmbeddingMethod("pixels", load_embedder("pixels")),
    "disloc": DislocMethod,
    "netvlad": lambda: EmbeddingMethod("netvlad", load_embedder("netvlad")),
    "netvlad-rerank": _reranked("netvlad"),
    "posenet": _posenet,
}


def check_method_name(name: str) -> None:
    """ValueError unless ``name`` is a bench method, a shipped checkpoint or a path."""
    if name not in METHODS and name not in list_models() and not Path(name).exists():
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)} or a path")


def make_method(name: str, **options) -> Method:
    """A method by bench name (with its constructor's options), or a checkpoint path."""
    check_method_name(name)
    if name in METHODS:
        return METHODS[name](**options)
    return EmbeddingMethod(Path(name).stem, load_embedder(name))
