"""The local-navigation metric (paper Sec. V-C): seeded episodes, success rate and steps.

Episodes depend only on the scene and the seed, never on the method, so every method drives
the same starts to the same targets (paired episodes): success carries a Wilson interval,
and a difference of success between two methods a paired bootstrap interval over episodes
(resampled within scenes). The policy itself is product code in `ocnn_cli.lab.navigation`.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ocnn_cli.lab.bench.intervals import CONFIDENCE, Interval, paired_difference, wilson
from ocnn_cli.lab.navigation.policy import (
    MAX_STEPS,
    SCALES,
    SPACING,
    DistanceField,
    Episode,
    EpisodeResult,
    navigate,
)
from ocnn_cli.lab.world.datasets import mapping_samples
from ocnn_cli.lab.world.render import Appearance
from ocnn_cli.lab.world.scenes import TEST_SCENES, Scene, load_scene

START_RANGE = (1.0, 3.0)  # metres from the target to a random start


def sample_episodes(scene: Scene, count: int, seed: int = 0,
                    appearance_change: bool = True) -> list[Episode]:
    """Random mapping exemplars as targets; starts free in the target's room, 1-3 m away."""
    rng = np.random.default_rng([seed, zlib.crc32(scene.id.encode()),
                                 zlib.crc32(b"navigation")])
    exemplars = mapping_samples(scene)
    episodes = []
    for _ in range(count):
        target = exemplars[int(rng.integers(len(exemplars)))]
        goal = np.array([target.x, target.y, target.yaw_deg])
        start = _start_near(scene, rng, goal[:2], target.room)
        look = Appearance.random(rng) if appearance_change else None
        episodes.append(Episode(scene, goal, np.r_[start, rng.uniform(0.0, 360.0)], look))
    return episodes


def _start_near(scene: Scene, rng: np.random.Generator, centre: np.ndarray,
                room: int) -> np.ndarray:
    low, high = START_RANGE
    for _ in range(100):
        pts = scene.sample_free(rng, 64, room=room)
        gaps = np.linalg.norm(pts - centre, axis=1)
        pts = pts[(gaps >= low) & (gaps <= high)]
        if len(pts):
            return pts[0]
    raise RuntimeError(f"{scene.id}: no free start {low}-{high} m from {centre} in room {room}")


@dataclass
class NavigationResult:
    """The local-navigation metric over all episodes (paper Table: success rate, steps)."""

    name: str
    episodes: list[EpisodeResult] = field(default_factory=list)

    @property
    def success(self) -> np.ndarray:
        """(E,) bool: each episode reached its target."""
        return np.asarray([e.success for e in self.episodes], bool)

    @property
    def scenes(self) -> np.ndarray:
        return np.asarray([e.episode.scene.id for e in self.episodes], dtype=object)

    @property
    def success_rate(self) -> float:
        return float(self.success.mean()) if self.episodes else math.nan

    def success_interval(self) -> Interval:
        """The success rate's 95% Wilson score interval."""
        return wilson(int(self.success.sum()), len(self.episodes))

    def difference_to(self, reference: NavigationResult) -> Interval:
        """Success rate minus ``reference``'s on the same episodes, paired bootstrap interval."""
        same = len(self.episodes) == len(reference.episodes) and all(
            a.episode.scene.id == b.episode.scene.id
            and np.array_equal(a.episode.start, b.episode.start)
            and np.array_equal(a.episode.target, b.episode.target)
            for a, b in zip(self.episodes, reference.episodes))
        if not same:
            raise ValueError(f"{self.name} and {reference.name}: not the same episodes")
        return paired_difference(self.success, reference.success, self.scenes)[0]

    def _successful_mean(self, values: list[float]) -> float:
        won = [v for v, e in zip(values, self.episodes) if e.success]
        return float(np.mean(won)) if won else math.nan

    @property
    def mean_steps(self) -> float:
        """Mean steps of the successful episodes, as the paper reports."""
        return self._successful_mean([e.steps for e in self.episodes])

    @property
    def mean_path_length(self) -> float:
        """Mean metres travelled in the successful episodes."""
        return self._successful_mean([e.path_length for e in self.episodes])

    def to_dict(self, reference: NavigationResult | None = None) -> dict:
        """The metric, its intervals, the paired difference to ``reference`` (unless it is
        this method) and every episode (its outcome says whether it succeeded)."""
        outcomes = [e.outcome for e in self.episodes]
        versus = None
        if reference is not None and reference is not self:
            versus = {"reference": reference.name,
                      "success_rate": self.difference_to(reference).to_dict()}
        return {"name": self.name, "episodes": len(self.episodes),
                "success_rate": self.success_rate,
                "success_interval": {"method": "wilson", "confidence": CONFIDENCE,
                                     **self.success_interval().to_dict()},
                "versus_reference": versus, "mean_steps": self.mean_steps,
                "mean_path_length_m": self.mean_path_length,
                "outcomes": {o: outcomes.count(o) for o in ("reached", "stuck", "timeout")},
                "per_episode": [e.to_dict() for e in self.episodes]}


def run_navigation(name: str, distance_field: DistanceField,
                   scenes: Sequence[str] = TEST_SCENES, episodes: int = 10, seed: int = 0,
                   spacing: float = SPACING, max_steps: int = MAX_STEPS,
                   appearance_change: bool = True,
                   progress: Callable[[int, int], None] | None = None,
                   scales: Sequence[float] = SCALES) -> NavigationResult:
    """`episodes` seeded episodes per scene, driven by one method's distance field."""
    tasks = [ep for s in scenes for ep in sample_episodes(load_scene(s), episodes, seed,
                                                           appearance_change)]
    result = NavigationResult(name)
    for ep in tasks:
        result.episodes.append(navigate(distance_field, ep, spacing, max_steps,
                                        scales=scales))
        if progress:
            progress(len(result.episodes), len(tasks))
    return result
