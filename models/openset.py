"""The open-set rule: is a query's place in the map, and how likely is its answer right?

Every query gets a closest exemplar, even one from a room the map has never seen. The rule
reads a query's ranked matches (feature distances and the exemplars' positions) as a few
features, and a logistic regression over them gives `confidence`: the estimated probability
that the answer lies within 1 m of the query's true closest place. The answer is `in_map`
when the confidence reaches the rule's threshold, chosen for a target precision.

The rule is fitted on training scenes only (`fit_rule`, over the answers of
`ocnn train open-set`): their maps, one room left out at a time, asked their own queries and
some of other scenes, so that "not in the map" happens as in the benchmark
(`ocnn bench --metric precision-recall`). It is stored in the model card beside the metres
calibration.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

RULE_FORMAT = "ocnn-open-set-rule/1"
TOP_K = 32  # ranked matches the features look at (a query searches this many)
NEAR_M = 1.0  # an answer within this of the true closest place is right
AGREE_K = 5  # the top answers whose agreement with the best one is a feature
FEATURES = ("distance", "margin", "agreement", "metres")
# What the shipped rules use: for ocnn-clcr on held-out training-scene maps (3-fold by scene),
# recall at 99% precision on sparse maps (0.5 m) was 49% on the distance alone, 60% with the
# margin, 62% with the margin and agreement; on dense ones (0.1 m) 61%, 64% and 65%. The
# metres estimate added nothing, the ratio of margin to distance about 1 point.
RULE_FEATURES = ("distance", "margin", "agreement")
TARGET_PRECISION = 0.995  # on the training simulation; leaves room for the evaluation's 99%


class OpenSetError(ValueError):
    """A rule or a distance limit that cannot be used as asked."""


def match_features(
    distances: np.ndarray,
    positions: np.ndarray,
    calibration: dict[str, list[float]] | None = None,
) -> dict[str, np.ndarray]:
    """Features of queries from their ranked matches: (Q, K) distances, best first, and the
    (Q, K, 2) positions of those exemplars.

    - ``distance``: the best feature distance;
    - ``margin``: the distance to the best exemplar more than 1 m from the best one, minus the
      best distance (a look-alike place elsewhere gives a small margin); the K-th distance
      stands in when none of the K is that far;
    - ``agreement``: the share of the next ``AGREE_K`` answers within 1 m of the best one;
    - ``metres``: the best distance in metres by the card's calibration (if it has one).
    """
    d = np.asarray(distances, np.float64)
    xy = np.asarray(positions, np.float64)
    if d.ndim != 2 or xy.shape != (*d.shape, 2) or d.shape[1] < 1:
        raise OpenSetError(f"ranked matches must be (Q, K) and (Q, K, 2), got {d.shape}, "
                           f"{xy.shape}")
    far = np.linalg.norm(xy - xy[:, :1], axis=2) > NEAR_M
    first_far = np.where(far.any(axis=1), far.argmax(axis=1), d.shape[1] - 1)
    out = {
        "distance": d[:, 0],
        "margin": d[np.arange(len(d)), first_far] - d[:, 0],
        "agreement": (~far[:, 1 : 1 + AGREE_K]).mean(axis=1) if d.shape[1] > 1
        else np.ones(len(d)),
    }
    if calibration:
        out["metres"] = np.interp(d[:, 0], calibration["feature"], calibration["metres"])
    return out


@dataclass
class OpenSetRule:
    """A logistic regression over standardized features, and the confidence to accept at."""

    features: list[str]
    mean: list[float]
    scale: list[float]
    weights: list[float]
    bias: float
    threshold: float
    fitted: dict = field(default_factory=dict)  # how and on what, and how it did there

    def confidence(self, features: dict[str, np.ndarray]) -> np.ndarray:
        """Estimated probability that each answer lies within 1 m of its true place."""
        missing = [f for f in self.features if f not in features]
        if missing:
            raise OpenSetError(f"the rule needs feature(s) {', '.join(missing)} "
                               "(metres needs the card's calibration)")
        x = np.stack([np.asarray(features[f], np.float64) for f in self.features], axis=1)
        z = ((x - np.asarray(self.mean)) / np.asarray(self.scale)) @ np.asarray(self.weights)
        return 1.0 / (1.0 + np.exp(-(z + self.bias)))

    def in_map(self, confidence: np.ndarray) -> np.ndarray:
        return np.asarray(confidence) >= self.threshold

    def to_json(self) -> dict:
        return {"format": RULE_FORMAT, **asdict(self)}

    @classmethod
    def from_json(cls, data: dict) -> OpenSetRule:
        if data.get("format") != RULE_FORMAT:
            raise OpenSetError(f"not an {RULE_FORMAT} rule (format {data.get('format')!r})")
        rule = cls(**{k: v for k, v in data.items() if k != "format"})
        n = len(rule.features)
        if not n or any(len(v) != n for v in (rule.mean, rule.scale, rule.weights)):
            raise OpenSetError("rule needs one mean, scale and weight per feature")
        if unknown := set(rule.features) - set(FEATURES):
            raise OpenSetError(f"rule has unknown feature(s) {sorted(unknown)}")
        if not 0.0 <= rule.threshold <= 1.0 or min(rule.scale) <= 0:
            raise OpenSetError("rule threshold must be in [0, 1] and scales positive")
        return rule


def check_rule(data: dict | None) -> dict | None:
    """A card's rule as stored (validated), or None for a card without one."""
    return None if not data else OpenSetRule.from_json(data).to_json()


def metres_limit(calibration: dict[str, list[float]] | None, max_metres: float,
                 parameter: str = "max_metres") -> float:
    """``max_metres`` if the calibration covers it; OpenSetError (naming ``parameter``, the
    caller's name for it, and the range) if not."""
    if not calibration:
        raise OpenSetError(f"{parameter}: this model has no metres calibration")
    low, high = calibration["metres"][0], calibration["metres"][-1]
    if not low <= max_metres <= high or not math.isfinite(max_metres):
        raise OpenSetError(f"{parameter} {max_metres:g}: outside the calibration's range "
                           f"{low:.2f} to {high:.2f} m")
    return float(max_metres)


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-3,
                 iterations: int = 50) -> tuple[np.ndarray, float]:
    """Weights and bias of a logistic regression (Newton's method, a small L2 on weights)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    a = np.c_[x, np.ones(len(x))]
    beta = np.zeros(a.shape[1])
    penalty = np.r_[np.full(x.shape[1], l2 * len(x)), 0.0]
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(a @ beta)))
        gradient = a.T @ (p - y) + penalty * beta
        hessian = (a * (p * (1 - p))[:, None]).T @ a + np.diag(penalty + 1e-9)
        step = np.linalg.solve(hessian, gradient)
        beta -= step
        if np.abs(step).max() < 1e-8:
            break
    return beta[:-1], float(beta[-1])


def threshold_for_precision(confidence: np.ndarray, correct: np.ndarray,
                            target: float) -> tuple[float, float, float]:
    """The lowest confidence threshold whose accepted set has precision >= target, and that
    set's precision and recall (over the correct queries). 1.0 if none reaches it."""
    order = np.argsort(-confidence, kind="stable")
    c, ok = confidence[order], correct[order].astype(np.float64)
    tp = np.cumsum(ok)
    precision = tp / np.arange(1, len(ok) + 1)
    last_of_tie = np.r_[c[1:] != c[:-1], True]  # a threshold accepts whole ties
    good = np.flatnonzero(last_of_tie & (precision >= target))
    if not len(good):
        return 1.0, float("nan"), 0.0
    i = good[-1]
    return float(c[i]), float(precision[i]), float(tp[i] / max(ok.sum(), 1))


def fit_rule(features: dict[str, np.ndarray], correct: np.ndarray, in_map: np.ndarray,
             names: list[str] | tuple[str, ...] = RULE_FEATURES,
             target_precision: float = TARGET_PRECISION, fitted: dict | None = None
             ) -> OpenSetRule:
    """A rule over the named features, from training answers: whether each was right (within
    1 m of its true place) and whether its place was in the map at all."""
    x = np.stack([np.asarray(features[n], np.float64) for n in names], axis=1)
    mean, scale = x.mean(axis=0), x.std(axis=0) + 1e-12
    weights, bias = fit_logistic((x - mean) / scale, correct)
    rule = OpenSetRule(list(names), mean.tolist(), scale.tolist(), weights.tolist(), bias,
                       threshold=1.0)
    confidence = rule.confidence(features)
    threshold, precision, _ = threshold_for_precision(confidence, correct, target_precision)
    rule.threshold = threshold
    accepted = rule.in_map(confidence)
    rule.fitted = {**(fitted or {}), "answers": int(len(correct)),
                   "in_map": int(np.sum(in_map)), "right": int(np.sum(correct)),
                   "target_precision": target_precision, "precision": precision,
                   "recall": float((accepted & correct).sum() / max(int(np.sum(in_map)), 1))}
    return rule


def decide(
    rule: OpenSetRule | None,
    calibration: dict[str, list[float]] | None,
    distances: np.ndarray,
    positions: np.ndarray | None,
    max_metres: float | None = None,
) -> tuple[bool | None, float | None]:
    """``(in_map, confidence)`` of one query from its ranked matches (K,) and their (K, 2)
    positions (None for a map without positions). The rule's confidence, or None without a
    rule or positions; ``in_map`` from the rule, or from the metres estimate being at most
    ``max_metres`` when that is given (checked first with `metres_limit`)."""
    confidence = None
    if rule is not None and positions is not None:
        features = match_features(np.asarray(distances)[None], np.asarray(positions)[None],
                                  calibration)
        confidence = float(rule.confidence(features)[0])
    if max_metres is not None:
        metres = np.interp(distances[0], calibration["feature"], calibration["metres"])
        return bool(metres <= max_metres), confidence
    if confidence is None:
        return None, None
    return bool(rule.in_map(confidence)), confidence
