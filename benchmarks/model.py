"""Time O-CNN configurations on this CPU: one-image forward and a batch-32 training step.

    .venv/bin/python benchmarks/model.py            # the candidate table
    .venv/bin/python benchmarks/model.py --only lite0-base --reps 10

The training step is forward + backward + AdamW on the continuous lifted loss, with a batch
laid out like the training sampler's (4 rooms x 4 places x 2 samples). Each figure is the
best of `reps` runs: this machine's cores are shared, and the minimum is the least noisy
estimate. `wall` runs on all torch threads; `cpu/1t` is process CPU time on one thread,
which other load on the machine barely changes (wall on 2 idle cores is about cpu/1t / 1.8).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import replace

import torch
from ocnn_cli.models.losses import continuous_lifted_loss
from ocnn_cli.models.ocnn import CONFIGS, LITE0_BASE, OCNN, ModelConfig

CANDIDATES: dict[str, ModelConfig] = {
    "lite0-base": LITE0_BASE,
    "base-zero-padding": replace(LITE0_BASE, variant="cl"),
    "base-d32": replace(LITE0_BASE, d=32),
    "base-unfrozen": replace(LITE0_BASE, frozen_stages=0),
    "stage5-frozen2": replace(LITE0_BASE, last_stage=5),
    "stage5-frozen3": replace(LITE0_BASE, last_stage=5, frozen_stages=3),
    "160x320-stage4-os16": replace(LITE0_BASE, input_size=(160, 320), output_stride=16),
    "googlenet-base": CONFIGS["googlenet-base"],
}


def _best(fn: Callable[[], object], reps: int, clock: Callable[[], float]) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        start = clock()
        fn()
        times.append(clock() - start)
    return min(times)


def measure(config: ModelConfig, reps: int, batch: int = 32) -> dict[str, float]:
    """Best forward (1 image, eval) and training step (batch, train) seconds of one config."""
    torch.manual_seed(0)
    model = OCNN(config, pretrained=False)
    height, width = config.input_size
    one = torch.rand(1, 3, height, width)
    images = torch.rand(batch, 3, height, width)
    rooms = torch.arange(batch) // 8
    positions = torch.rand(batch, 2) * 3
    yaws = torch.rand(batch) * 360
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    @torch.no_grad()
    def forward() -> None:
        model.eval()
        model(one)

    def step() -> None:
        model.train()
        loss = continuous_lifted_loss(model(images), rooms, positions, yaws)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    threads = torch.get_num_threads()
    result = {
        "forward_ms": _best(forward, reps, time.perf_counter) * 1e3,
        "step_s": _best(step, max(2, reps // 3), time.perf_counter),
    }
    torch.set_num_threads(1)
    try:
        result["forward_cpu_ms"] = _best(forward, reps, time.process_time) * 1e3
        result["step_cpu_s"] = _best(step, max(2, reps // 3), time.process_time)
    finally:
        torch.set_num_threads(threads)
    result["trainable"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    result["grid"] = (height // model.backbone.stride, width // model.backbone.stride)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", choices=sorted(CANDIDATES), help="configs to run")
    parser.add_argument("--reps", type=int, default=6, help="timed forward passes per config")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(
        "| config | backbone | input | stage/stride/frozen | map | d | trainable "
        "| fwd 1 img ms wall | cpu/1t | step b32 s wall | cpu/1t |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.only or CANDIDATES:
        c = CANDIDATES[name]
        r = measure(c, args.reps)
        print(
            f"| {name} | {c.backbone} x{c.width} | {c.input_size[0]}x{c.input_size[1]} "
            f"| {c.last_stage}/{c.output_stride}/{c.frozen_stages} "
            f"| {r['grid'][0]}x{r['grid'][1]} | {c.d} | {r['trainable'] / 1e6:.2f}M "
            f"| {r['forward_ms']:.1f} | {r['forward_cpu_ms']:.1f} "
            f"| {r['step_s']:.2f} | {r['step_cpu_s']:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
