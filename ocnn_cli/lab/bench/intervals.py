"""Confidence intervals for the bench's comparisons: functions over arrays, seeded.

- `bootstrap_ratios` / `bootstrap_means`: percentile bootstrap over queries (or episodes),
  resampled with replacement *within strata* (the evaluation scenes), so every resample keeps
  each scene's share of the pool. A resample is drawn as multinomial counts per stratum, and a
  statistic is a ratio of count-weighted sums: a mean (denominator 1), or a recall within a
  distance bin (denominator: the bin's indicator). The same seed gives the same resamples for
  every method, so a paired difference is the bootstrap of the per-query difference.
- `wilson`: the Wilson score interval of a binomial proportion (navigation success).

A stratum of one item cannot show any spread, so with fewer than `MIN_STRATUM` items in some
stratum the bootstrap gives no interval (NaN bounds) rather than a zero-width one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

CONFIDENCE = 0.95
RESAMPLES = 1000
SEED = 0
MIN_STRATUM = 2  # items a stratum needs for a bootstrap interval


@dataclass(frozen=True)
class Interval:
    """An estimate and its interval (NaN where there is no data)."""

    estimate: float
    low: float
    high: float

    def excludes_zero(self) -> bool:
        """True when the whole interval lies on one side of 0 (a shown difference)."""
        return bool(self.low > 0 or self.high < 0)

    def to_dict(self) -> dict:
        def clean(v: float) -> float | None:
            return None if math.isnan(v) else float(v)

        return {"estimate": clean(self.estimate), "low": clean(self.low),
                "high": clean(self.high)}


def resample_counts(strata: np.ndarray, resamples: int = RESAMPLES,
                    seed: int = SEED) -> np.ndarray:
    """(resamples, N) counts: how often each item is drawn when each stratum's n items are
    drawn n times with replacement from that stratum."""
    strata = np.asarray(strata)
    rng = np.random.default_rng(seed)
    counts = np.zeros((resamples, len(strata)), np.int64)
    for stratum in dict.fromkeys(strata.tolist()):  # first-seen order: seeded and stable
        members = np.flatnonzero(strata == stratum)
        counts[:, members] = rng.multinomial(len(members), np.full(len(members),
                                                                   1 / len(members)),
                                             size=resamples)
    return counts


def bootstrap_ratios(numerator: np.ndarray, denominator: np.ndarray, strata: np.ndarray,
                     resamples: int = RESAMPLES, seed: int = SEED,
                     confidence: float = CONFIDENCE) -> list[Interval]:
    """Per column k of (N, K) arrays: sum(numerator) / sum(denominator) and its percentile
    bootstrap interval. A resample whose denominator is 0 is left out of that column."""
    numerator = np.asarray(numerator, float).reshape(len(strata), -1)
    denominator = np.asarray(denominator, float).reshape(len(strata), -1)
    counts = resample_counts(strata, resamples, seed).astype(float)
    _, sizes = np.unique(np.asarray(strata).astype(str), return_counts=True)
    if sizes.min(initial=MIN_STRATUM) < MIN_STRATUM:
        counts[:] = np.nan  # no spread can be seen: estimates only
    with np.errstate(invalid="ignore", divide="ignore"):
        estimate = numerator.sum(axis=0) / denominator.sum(axis=0)
        stats = (counts @ numerator) / (counts @ denominator)
    tail = 100 * (1 - confidence) / 2
    intervals = []
    for k in range(numerator.shape[1]):
        column = stats[:, k][np.isfinite(stats[:, k])]
        low, high = np.percentile(column, [tail, 100 - tail]) if len(column) else (np.nan,) * 2
        intervals.append(Interval(float(estimate[k]), float(low), float(high)))
    return intervals


def bootstrap_means(values: np.ndarray, strata: np.ndarray, resamples: int = RESAMPLES,
                    seed: int = SEED, confidence: float = CONFIDENCE) -> list[Interval]:
    """Per column of (N, K) values (or one column of (N,)): the mean and its interval."""
    values = np.asarray(values, float).reshape(len(strata), -1)
    return bootstrap_ratios(values, np.ones_like(values), strata, resamples, seed, confidence)


def paired_difference(a: np.ndarray, b: np.ndarray, strata: np.ndarray,
                      weights: np.ndarray | None = None, resamples: int = RESAMPLES,
                      seed: int = SEED, confidence: float = CONFIDENCE) -> list[Interval]:
    """Per column: mean of a - b over the same items (weighted: within ``weights``, e.g. a
    distance bin's indicator), and its bootstrap interval from the same resamples."""
    a = np.asarray(a, float).reshape(len(strata), -1)
    b = np.asarray(b, float).reshape(len(strata), -1)
    w = np.ones_like(a) if weights is None else np.asarray(weights, float).reshape(a.shape)
    return bootstrap_ratios((a - b) * w, w, strata, resamples, seed, confidence)


def wilson(successes: int, trials: int, confidence: float = CONFIDENCE) -> Interval:
    """The Wilson score interval of successes / trials (NaN for no trials)."""
    if trials <= 0:
        return Interval(math.nan, math.nan, math.nan)
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / trials
    scale = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / scale
    half = z / scale * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials))
    return Interval(p, max(0.0, centre - half), min(1.0, centre + half))
