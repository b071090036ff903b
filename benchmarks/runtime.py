"""The network's time a panorama: eager torch against the exported graph, one thread each.

    .venv/bin/python benchmarks/runtime.py [--model ocnn-clcr] [--repeats 30]

Runs, interleaved in one process on the same inputs: torch (the checkpoint, inference mode)
and ONNX Runtime (the shipped graph, static batch 1: what the query path runs) on one
panorama and on 32 (the graph run once a panorama), ONNX Runtime on a graph exported with a
dynamic batch (a batch of 32 in one run), and OpenVINO on the shipped graph if it is
installed (it is not a dependency: `pip install openvino` to measure it), in float32 (its
default on a CPU with bfloat16 arithmetic is bfloat16: descriptors 2e-3 off). Then the time
to load the shipped graph (a session, a compiled model) and the cold import time of each
runtime, in fresh processes: what a cold `ocnn query` pays. Medians and best runs, ms a
panorama.
"""

# ruff: noqa: E402  (the thread count is set before the libraries that read it load)
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch
from ocnn_cli.models.export import INPUT, OPSET
from ocnn_cli.models.runtime import OnnxNetwork
from ocnn_cli.models.zoo import graph_path, load_model, resolve


def dynamic_graph(model: torch.nn.Module, folder: Path) -> Path:
    path = folder / "dynamic.onnx"
    example = torch.zeros(1, 3, *model.config.input_size)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (example,), str(path), dynamo=False, opset_version=OPSET,
                          input_names=[INPUT], output_names=["out"],
                          dynamic_axes={INPUT: {0: "batch"}, "out": {0: "batch"}})
    return path


def openvino_runner(graph: Path):
    """OpenVINO's run of the graph, and the seconds its compile took (None: not installed)."""
    try:
        import openvino
    except ModuleNotFoundError:
        return None, None
    start = time.perf_counter()
    compiled = openvino.Core().compile_model(str(graph), "CPU", {
        "INFERENCE_NUM_THREADS": 1, "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_PRECISION_HINT": "f32"})
    seconds = time.perf_counter() - start
    return (lambda batch: np.concatenate([compiled(batch[i : i + 1])[0]
                                          for i in range(len(batch))])), seconds


def import_seconds(module: str, repeats: int = 3) -> float | None:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True)
        if done.returncode:
            return None
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="ocnn-clcr")
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    torch.set_num_threads(1)
    weights = resolve(args.model)
    model, card = load_model(weights)
    height, width = card.config.input_size
    rng = np.random.default_rng(0)
    one = rng.random((1, 3, height, width), dtype=np.float32)
    many = rng.random((32, 3, height, width), dtype=np.float32)
    start = time.perf_counter()
    shipped = OnnxNetwork(graph_path(weights), threads=1)
    loads = {"onnxruntime": time.perf_counter() - start}
    with tempfile.TemporaryDirectory() as tmp:
        dynamic = OnnxNetwork(dynamic_graph(model, Path(tmp)), threads=1)

    def eager(batch: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.from_numpy(batch)).numpy()

    def dynamic_batch(batch: np.ndarray) -> np.ndarray:
        return dynamic.session.run(None, {dynamic.input: batch})[0]

    def shipped_batch(batch: np.ndarray) -> np.ndarray:
        """The shipped graph's descriptors (its second output, the fine map, is computed too:
        that is what a query pays)."""
        return shipped(batch)[0]

    runners = {"torch eager": eager, "onnxruntime, static batch 1 (shipped)": shipped_batch,
               "onnxruntime, dynamic batch": dynamic_batch}
    openvino, loads["openvino"] = openvino_runner(graph_path(weights))
    if openvino is not None:
        runners["openvino, static batch 1"] = openvino
    reference = eager(many)
    for name, run in runners.items():
        gap = float(np.abs(run(many) - reference).max())
        print(f"{name}: largest difference from torch on 32 random inputs {gap:.1e}")
    times: dict[tuple[str, int], list[float]] = {(n, b): [] for n in runners for b in (1, 32)}
    for _ in range(args.repeats):
        for name, run in runners.items():
            for batch in (one, many):
                start = time.perf_counter()
                run(batch)
                times[name, len(batch)].append((time.perf_counter() - start) / len(batch))
    print(f"\n{args.model}, {height}x{width} input, 1 thread, {args.repeats} interleaved runs; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print("\n| runtime | batch | ms a panorama, median | best |\n|---|---|---|---|")
    for (name, batch), values in times.items():
        ms = np.asarray(values) * 1000
        print(f"| {name} | {batch} | {np.median(ms):.2f} | {ms.min():.2f} |")
    print("\n| runtime | import, s (median of 3 fresh processes) | load the shipped graph, s |"
          "\n|---|---|---|")
    for module in ("onnxruntime", "openvino", "torch"):
        seconds, load = import_seconds(module), loads.get(module)
        print(f"| {module} | {'not installed' if seconds is None else f'{seconds:.2f}'} | "
              f"{'-' if load is None else f'{load:.2f}'} |")


if __name__ == "__main__":
    main()
