"""The training loop every model shares: steps, periodic atomic state, resume, JSONL log.

A trainer (O-CNN in models/training.py, NetVLAD in models/netvlad_training.py, PoseNet in
models/posenet.py) builds its model, optimizer, schedule and seeded random generators, and
gives `run` only ``loss(step)``: its batch and its loss. `run` does the rest the same way for
all three: zero the gradients, back-propagate, step the optimizer and the schedule, log a
JSON line a step, report progress, and every ``state_every_s`` seconds (and at the end)
write a resumable state atomically, from which a rerun continues exactly as an
uninterrupted run would.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from ocnn_cli.models.zoo import CheckpointError
from torch import nn

RECENT = 50  # the final loss is the mean of the last RECENT steps


class TrainingLog:
    """``PATH.log.jsonl``: one JSON object a line, each with the seconds since training began
    (None: no log)."""

    def __init__(self, path: Path | None) -> None:
        self.path = None if path is None else Path(path)
        self.began = time.monotonic()
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle = None if self.path is None else self.path.open("a")

    def __enter__(self) -> TrainingLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, **fields: Any) -> None:
        if self._handle is not None:
            seconds = round(time.monotonic() - self.began, 2)
            self._handle.write(json.dumps({**fields, "seconds": seconds}) + "\n")

    def flush(self) -> None:
        if self._handle is not None:
            self._handle.flush()

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()


Generator = np.random.Generator | torch.Generator


@dataclass
class Loop:
    """What a trainer gives the loop.

    ``loss(step)`` draws the step's batch (0-based step) and returns its loss. ``generators``
    are the trainer's seeded random generators, saved and restored with the state by name.
    ``extra_state()`` / ``restore_extra(state)``: anything else a resumed run needs (tensors,
    numbers, strings). ``settings``: what a state must have been trained with to be resumed.
    ``train_mode``: puts the model in its training mode (default ``model.train()``).
    """

    model: nn.Module
    optimizer: torch.optim.Optimizer
    loss: Callable[[int], torch.Tensor]
    generators: dict[str, Generator] = field(default_factory=dict)
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
    settings: dict | None = None
    extra_state: Callable[[], dict] = dict
    restore_extra: Callable[[dict], None] = lambda state: None
    train_mode: Callable[[nn.Module], None] = lambda model: model.train()


def adamw(model: nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """The optimizer every trainer uses: AdamW over the parameters that are not frozen."""
    return torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr,
                             weight_decay=weight_decay)


def _generator_state(generator: Generator) -> Any:
    if isinstance(generator, torch.Generator):
        return generator.get_state()
    return json.dumps(generator.bit_generator.state)


def _set_generator_state(generator: Generator, state: Any) -> None:
    if isinstance(generator, torch.Generator):
        generator.set_state(state)
    else:
        generator.bit_generator.state = json.loads(state)


def _settings_key(settings: dict | None) -> str | None:
    return None if settings is None else json.dumps(settings, sort_keys=True)


def _save_state(path: Path, loop: Loop, step: int, elapsed: float, recent: list[float]) -> None:
    """Everything a resumed run needs to continue exactly as an uninterrupted one."""
    state = {
        "model": loop.model.state_dict(),
        "optimizer": loop.optimizer.state_dict(),
        **{name: _generator_state(g) for name, g in loop.generators.items()},
        "torch_rng": torch.get_rng_state(),
        "step": step,
        "elapsed": elapsed,
        "recent": recent,
        **loop.extra_state(),
    }
    if loop.scheduler is not None:
        state["scheduler"] = loop.scheduler.state_dict()
    if loop.settings is not None:
        state["settings"] = _settings_key(loop.settings)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def _restore(path: Path, loop: Loop) -> tuple[int, float, list[float]]:
    """Load a state into the loop's objects; return its step, elapsed seconds, recent losses.

    States written before a generator or the global torch RNG was saved resume approximately.
    """
    state = torch.load(path, weights_only=True)
    if "settings" in state and state["settings"] != _settings_key(loop.settings):
        raise CheckpointError(f"{path}: training state of other settings")
    loop.model.load_state_dict(state["model"])
    loop.optimizer.load_state_dict(state["optimizer"])
    if loop.scheduler is not None:
        loop.scheduler.load_state_dict(state["scheduler"])
    for name, generator in loop.generators.items():
        if name in state:
            _set_generator_state(generator, state[name])
    if "torch_rng" in state:
        torch.set_rng_state(state["torch_rng"])
    loop.restore_extra(state)
    return int(state["step"]), float(state["elapsed"]), [float(v) for v in state["recent"]]


def run(
    loop: Loop,
    iterations: int,
    state_path: Path | None,
    log: TrainingLog,
    state_every_s: float,
    on_step: Callable[[int, float], None] | None = None,
) -> dict:
    """Train for ``iterations`` steps in all, resuming from ``state_path`` if it exists (None:
    not resumable); leave the model in eval mode.

    Returns a summary: iterations, final loss (mean of the last RECENT steps; NaN with no
    step), seconds (of training, over all resumed parts).
    """
    state_path = None if state_path is None else Path(state_path)
    start, elapsed, recent = 0, 0.0, []
    if state_path is not None and state_path.exists():
        start, elapsed, recent = _restore(state_path, loop)
    began = time.monotonic() - elapsed
    log.began = began
    last_save = time.monotonic()
    loop.train_mode(loop.model)
    for step in range(start, iterations):
        loss = loop.loss(step)
        loop.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        loop.optimizer.step()
        if loop.scheduler is not None:
            loop.scheduler.step()
        value = float(loss.detach())
        recent = (recent + [value])[-RECENT:]
        lr = {} if loop.scheduler is None else {"lr": loop.scheduler.get_last_lr()[0]}
        log.write(step=step + 1, loss=round(value, 6), **lr)
        if on_step is not None:
            on_step(step + 1, value)
        done = step + 1 == iterations
        if state_path is not None and (done or time.monotonic() - last_save >= state_every_s):
            log.flush()
            _save_state(state_path, loop, step + 1, time.monotonic() - began, recent)
            last_save = time.monotonic()
    log.flush()
    loop.model.eval()
    return {
        "iterations": iterations,
        "final_loss": float(np.mean(recent)) if recent else float("nan"),
        "seconds": round(time.monotonic() - began, 1),
    }
