"""A checkpoint's network as a function of numpy batches: ONNX Runtime, or torch to compare.

The query path runs the exported graph (models/export.py) in ONNX Runtime and never imports
torch; ``backend="torch"`` runs the checkpoint's weights in PyTorch instead (the
`--backend torch` of the CLI, to check the two against each other; it needs the training
install). Both take (B, 3, H, W) float32 in [0, 1] and give (B, ...) float32 descriptors
and, as a second array, the fine maps (B, W', h, C) that the re-rank compares (None from
a graph exported before it had them: its queries are single-stage).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from ocnn_cli.models.zoo import Card, CheckpointError, load_model, read_graph

BACKENDS = ("onnx", "torch")
DEFAULT_BACKEND = "onnx"
BACKEND_VARIABLE = "OCNN_BACKEND"  # set by `ocnn --backend`


def default_backend() -> str:
    return os.environ.get(BACKEND_VARIABLE) or DEFAULT_BACKEND


def default_threads() -> int:
    """The threads `ocnn --threads` set for the process (OMP_NUM_THREADS), else 1."""
    return int(os.environ.get("OMP_NUM_THREADS") or 1)


class OnnxNetwork:
    """An exported graph in an ONNX Runtime session, one panorama a run (its static batch).

    The session's own pool has ``threads`` threads and never spins: on a shared machine a
    spinning pool (or two servers' pools) burns the cores that the other requests need.
    """

    def __init__(self, graph: Path, threads: int) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.add_session_config_entry("session.inter_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(graph), options,
                                            providers=["CPUExecutionProvider"])
        self.input = self.session.get_inputs()[0].name
        outputs = self.session.get_outputs()
        self.output_shape = tuple(outputs[0].shape[1:])
        self.fine_shape = tuple(outputs[1].shape[1:]) if len(outputs) > 1 else None

    def __call__(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        runs = [self.session.run(None, {self.input: batch[i : i + 1]})
                for i in range(len(batch))]
        descriptors = (np.concatenate([r[0] for r in runs]) if runs
                       else np.zeros((0, *self.output_shape), np.float32))
        if self.fine_shape is None:
            return descriptors, None
        fine = (np.concatenate([r[1] for r in runs]) if runs
                else np.zeros((0, *self.fine_shape), np.float32))
        return descriptors, fine


class TorchNetwork:
    """A checkpoint's network in PyTorch (eval mode, no gradients), on torch's own threads
    (``ocnn --threads`` sets them through OMP_NUM_THREADS before torch loads)."""

    def __init__(self, weights: Path, input_size: tuple[int, int]) -> None:
        try:
            import torch
        except ModuleNotFoundError:
            raise CheckpointError("the torch backend needs PyTorch, which this install lacks: "
                                  "pip install 'ocnn[train]'") from None
        del torch  # imported here only to say what is missing
        self.model, _ = load_model(weights)
        descriptors, fine = self(np.zeros((1, 3, *input_size), np.float32))
        self.output_shape, self.fine_shape = descriptors.shape[1:], fine.shape[1:]

    def __call__(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        with torch.inference_mode():
            descriptors, fine = self.model.forward_with_fine(torch.from_numpy(batch))
        return descriptors.numpy().astype(np.float32), fine.numpy().astype(np.float32)


def load_network(weights: Path, card: Card, input_size: tuple[int, int],
                 backend: str | None = None,
                 threads: int | None = None) -> OnnxNetwork | TorchNetwork:
    """The network of the checkpoint ``weights`` (its card ``card``) on ``backend``; ONNX
    Runtime's on ``threads`` (default: `default_threads`)."""
    backend = backend or default_backend()
    if backend == "onnx":
        return OnnxNetwork(read_graph(weights, card), threads or default_threads())
    if backend == "torch":
        return TorchNetwork(weights, input_size)
    raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
