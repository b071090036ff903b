"""An embedder's network exported to ONNX, the graph the query path runs (models/runtime.py).

The graph takes one panorama, (1, 3, H, W) float32 in [0, 1], and gives its descriptor
(1, w, d), or NetVLAD's (1, K * D), and its fine map (1, W', h, C) (models/fine.py), the
second output, which the re-rank compares. A static batch of 1: on the 2-core machine ONNX Runtime
ran it faster a panorama than a batch of 32 or a graph with a dynamic batch
(benchmarks/runtime.py), so `map build` runs it once a panorama too.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch
from torch import nn

INPUT, OUTPUTS = "images", ("descriptors", "fine")
OPSET = 17


class _WithFine(nn.Module):
    """The model as the runtime runs it: its descriptor and its fine map, one pass."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.forward_with_fine(images)


def export_onnx(model: nn.Module, path: str | Path) -> Path:
    """Write ``model`` (its eval form) to ``path`` as ONNX, atomically; return the path.

    The TorchScript exporter: it traces the circular padding's export form
    (models/padding.py) and needs no package beyond torch.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    example = torch.zeros(1, 3, *model.config.input_size)
    tmp = path.with_suffix(".onnx.tmp")
    training = model.training
    model.eval()
    try:
        with warnings.catch_warnings(), torch.no_grad():
            # The tracer's notes on shape checks frozen into the graph: the shape is static.
            warnings.simplefilter("ignore")
            torch.onnx.export(_WithFine(model), (example,), str(tmp), dynamo=False,
                              opset_version=OPSET, input_names=[INPUT],
                              output_names=list(OUTPUTS))
    finally:
        model.train(training)
    os.replace(tmp, path)
    return path
