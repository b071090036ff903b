"""A Bayes filter over a map's exemplars, for a stream of frames (a forward HMM).

States: the exemplars that are candidates at this frame (the frame's shortlist, plus the map's
exemplars near the last frame's likely states) and one "off the map" state. Each frame:

- **transitions** from the exemplars' positions and the time since the last frame: a
  Gaussian around where the robot was (its spread grows with ``speed_mps`` times the time
  step), or, with odometry, around where the odometry moved it in the state's heading
  (docs/CONVENTIONS.md: ``dx`` forward, ``dy`` right, ``dyaw_deg`` clockwise); with
  odometry and a model that gives a rotation, the heading change between two states is
  checked against the odometry's turn. A small jump probability keeps a kidnapped robot
  recoverable; the off-map state is left and entered with fixed probabilities a frame.
- **emissions** from the model's own feature distance: ``exp(-beta * d)`` for an exemplar at
  distance d, and ``exp(-beta * off_distance)`` for "off the map". ``beta`` and
  ``off_distance`` come from the model card's "not in the map" rule, fitted on training
  scenes (`emission_from_rule`): the rule's log-odds per unit of distance, and the distance
  at which it gives even odds. Exemplars that are candidates but not in the frame's shortlist
  are given the shortlist's last distance (a lower bound of their own).

The answer is the likeliest state; its confidence is the posterior mass within `NEAR_M` of
it, with the frame's own confidence (the card's rule) folded in (`agreed`): raised to it
where the frame's best match lies within `NEAR_M` of the answer, lowered where it does not.

Beliefs are kept as logs; the forward and backward passes are matrix products of scaled
probabilities over a few hundred states (under a millisecond a frame, benchmarks/tracking.py).
Fixed-lag smoothing (`smooth`) runs the backward pass over the last few stored steps.
"""

from __future__ import annotations

import json
import math
import numbers
import struct
from dataclasses import asdict, dataclass, field

import numpy as np
from ocnn_cli.models.openset import NEAR_M, OpenSetRule

_MAGIC = b"ocnn-track-1\n"  # a stored TrackState's first bytes (`TrackState.to_bytes`)


class TrackError(ValueError):
    """A stream the filter cannot take as given (a bad time, odometry or frame size)."""


@dataclass(frozen=True)
class Odometry:
    """The robot's motion since the previous frame, in its frame at that frame: ``dx``
    metres forward, ``dy`` metres to the right, ``dyaw_deg`` degrees clockwise."""

    dx: float
    dy: float
    dyaw_deg: float

    def __post_init__(self) -> None:
        for name in ("dx", "dy", "dyaw_deg"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or \
                    not math.isfinite(value):
                raise TrackError(f"odometry {name} must be a finite number, not {value!r}")
            object.__setattr__(self, name, float(value))

    @property
    def metres(self) -> float:
        return math.hypot(self.dx, self.dy)

    def then(self, later: Odometry) -> Odometry:
        """This motion followed by ``later`` (given in the robot's frame after this one)."""
        yaw = math.radians(self.dyaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        return Odometry(self.dx + later.dx * c - later.dy * s,
                        self.dy + later.dx * s + later.dy * c,
                        (self.dyaw_deg + later.dyaw_deg + 180.0) % 360.0 - 180.0)


@dataclass(frozen=True)
class Emission:
    """Emission log-likelihoods ``-beta * d`` (in map) and ``-beta * off_distance`` (off)."""

    beta: float
    off_distance: float


def emission_from_rule(rule: OpenSetRule | None) -> Emission | None:
    """The emission calibration a card's "not in the map" rule implies, or None (no rule, or
    one that does not read the distance or does not fall with it)."""
    if rule is None or "distance" not in rule.features:
        return None
    i = rule.features.index("distance")
    slope = rule.weights[i] / rule.scale[i]  # log-odds per unit of feature distance
    if not slope < 0:
        return None
    # Even odds with the other (standardised) features at their training means.
    return Emission(beta=-slope, off_distance=rule.mean[i] - rule.bias / slope)


@dataclass(frozen=True)
class FilterSettings:
    """The filter's fixed parameters (the emission is the model's; these are the motion's).

    ``emission_scale``, ``sigma_m`` and ``max_states`` are what `ocnn bench --metric
    sequence` chose for the shipped ocnn-clcr on its validation walks in the validation
    scenes (home-01, office-01, held out of training; 40 walks, both conditions; 24 settings,
    by the sum of mean recall-tolerance, e = 0 and recall at 99% precision, with odometry and
    without); the bench chooses them per method (NetVLAD, which gives no rotation to turn the
    odometry by, chose 1.0, 0.5 m and 32)."""

    speed_mps: float = 1.0  # without odometry: how fast the robot may move
    sigma_m: float = 0.1  # spread of a step's position beyond the motion's own
    odometry_noise: float = 0.2  # odometry's translation error, a share of the move
    yaw_sigma_deg: float = 25.0  # the heading check's spread
    p_jump: float = 0.02  # a frame: carried anywhere (a kidnap)
    p_leave: float = 0.02  # a frame: from the map to off it
    p_enter: float = 0.2  # a frame: from off the map back onto it
    emission_scale: float = 0.5  # multiplies the model's beta (frames are not independent)
    lag: int = 3  # fixed-lag smoothing: frames
    max_states: int = 32  # kept from one frame to the next
    max_candidates: int = 128  # a frame's candidate exemplars, at most
    max_gap_s: float = 5.0  # a longer gap between frames restarts the filter

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not math.isfinite(value) or value < 0:
                raise TrackError(f"filter setting {name} must be a finite number >= 0, "
                                 f"not {value!r}")
        if self.p_jump + self.p_leave >= 1 or self.p_enter >= 1:
            raise TrackError("filter settings: p_jump + p_leave and p_enter must be below 1")


def wrap_deg(angle: np.ndarray) -> np.ndarray:
    """Angles into [-180, 180)."""
    return (np.asarray(angle, np.float64) + 180.0) % 360.0 - 180.0


def moved(xy: np.ndarray, heading_deg: np.ndarray, odometry: Odometry) -> np.ndarray:
    """Where the odometry takes a robot at ``xy`` (P, 2) facing ``heading_deg`` (P,): forward is
    (sin h, cos h), right is (cos h, -sin h). NaN where the heading is unknown."""
    h = np.radians(heading_deg)
    s, c = np.sin(h), np.cos(h)
    return xy + np.stack([odometry.dx * s + odometry.dy * c,
                          odometry.dx * c - odometry.dy * s], axis=1)


def _gaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) distances between two sets of points (2-D)."""
    dx = b[None, :, 0] - a[:, None, 0]
    dy = b[None, :, 1] - a[:, None, 1]
    return np.sqrt(dx * dx + dy * dy)


def log_motion(prev_xy: np.ndarray, prev_heading: np.ndarray, xy: np.ndarray, dt: float,
               odometry: Odometry | None, settings: FilterSettings) -> np.ndarray:
    """(P, C) log-weights (unnormalised Gaussian) of moving from each previous state to each
    candidate. Without a heading the odometry's distance alone is checked."""
    if odometry is None:
        sigma = settings.sigma_m + settings.speed_mps * dt
        residual = _gaps(prev_xy, xy)
    else:
        sigma = settings.sigma_m + settings.odometry_noise * odometry.metres
        target = moved(prev_xy, prev_heading, odometry)
        residual = _gaps(target, xy)
        unknown = np.isnan(prev_heading)
        if unknown.any():
            span = _gaps(prev_xy[unknown], xy)
            residual[unknown] = np.abs(span - odometry.metres)
    return -0.5 * (residual / sigma) ** 2


def log_turn(prev_heading: np.ndarray, heading: np.ndarray, odometry: Odometry | None,
             settings: FilterSettings) -> np.ndarray:
    """(P, C) log-weights of the heading change against the odometry's turn; 0 where either
    heading is unknown or there is no odometry."""
    if odometry is None:
        return np.zeros((len(prev_heading), len(heading)))
    error = wrap_deg(heading[None] - prev_heading[:, None] - odometry.dyaw_deg)
    out = -0.5 * (error / settings.yaw_sigma_deg) ** 2
    out[np.isnan(out)] = 0.0
    return out


def _log(p: float | np.ndarray) -> float | np.ndarray:
    """log, with log 0 = -inf (and no warning)."""
    if isinstance(p, np.ndarray):
        return np.log(p, out=np.full(p.shape, -np.inf), where=p > 0)
    return math.log(p) if p > 0 else -math.inf


@dataclass
class Transition:
    """Transition probabilities between two frames' states: in map to in map (P, C), in map
    to off (scalar), off to each candidate (C,), off to off. Kept as probabilities (the
    forward and backward passes are matrix products); ``inside`` etc. give their logs."""

    inside_p: np.ndarray
    leave_p: float
    enter_p: np.ndarray
    stay_off_p: float

    @property
    def inside(self) -> np.ndarray:
        return _log(self.inside_p)

    @property
    def enter(self) -> np.ndarray:
        return _log(self.enter_p)

    @property
    def leave(self) -> float:
        return _log(self.leave_p)

    @property
    def stay_off(self) -> float:
        return _log(self.stay_off_p)


def transition(prev_xy: np.ndarray, prev_heading: np.ndarray, xy: np.ndarray,
               heading: np.ndarray, dt: float, odometry: Odometry | None,
               settings: FilterSettings) -> Transition:
    """Each previous state's row: moves normalised over the candidates (which hold the map's
    exemplars near it), mixed with a uniform jump; the off-map state's in and out."""
    weights = log_motion(prev_xy, prev_heading, xy, dt, odometry, settings)
    if odometry is not None:
        weights += log_turn(prev_heading, heading, odometry, settings)
    weights -= weights.max(axis=1, keepdims=True)
    moves = np.exp(weights)
    moves /= moves.sum(axis=1, keepdims=True)
    n = len(xy)
    keep = 1.0 - settings.p_jump - settings.p_leave
    inside = keep * moves + settings.p_jump / n
    return Transition(inside, settings.p_leave, np.full(n, settings.p_enter / n),
                      1.0 - settings.p_enter)


def emissions(distances: np.ndarray, emission: Emission,
              settings: FilterSettings) -> tuple[np.ndarray, float]:
    """Log-likelihoods of the candidates at their feature distances, and of "off the map"."""
    beta = emission.beta * settings.emission_scale
    return -beta * np.asarray(distances, np.float64), -beta * emission.off_distance


@dataclass
class Step:
    """One frame's filtered belief over its states (names, positions, headings), with what
    smoothing needs to run backwards into it: its emissions and how it was reached."""

    time_s: float
    names: np.ndarray  # (S,) exemplar names
    xy: np.ndarray  # (S, 2)
    heading: np.ndarray  # (S,) degrees; NaN unknown
    rotation: np.ndarray  # (S,) this frame's roll estimate; NaN where not observed
    log_p: np.ndarray  # (S,) log posterior (with log_off, sums to 1)
    log_off: float
    log_e: np.ndarray  # (S,) emissions
    log_e_off: float
    dt: float = 0.0
    odometry: Odometry | None = None
    into: Transition | None = None  # from the previous step (kept in memory, not stored)

    def transition_into(self, earlier: Step, settings: FilterSettings) -> Transition:
        """The transition from ``earlier`` (the step before) to this one."""
        if self.into is None:  # the headings this frame observed, as `forward` used them
            observed = np.where(np.isnan(self.rotation), np.nan, self.heading)
            self.into = transition(earlier.xy, earlier.heading, self.xy, observed,
                                   self.dt, self.odometry, settings)
        return self.into


def _scaled(log_p: np.ndarray, log_off: float) -> tuple[np.ndarray, float, float]:
    """A belief as probabilities over its largest one: (p, p_off, the log of that scale)."""
    top = max(float(log_p.max()) if len(log_p) else -math.inf, log_off)
    return np.exp(log_p - top), math.exp(log_off - top), top


def _normalised(p: np.ndarray, p_off: float) -> tuple[np.ndarray, float]:
    """Unnormalised probabilities to a log belief (summing to 1 with the off-map state)."""
    total = float(p.sum()) + p_off
    return _log(p / total), _log(p_off / total)


def forward(prev: Step | None, step: Step, settings: FilterSettings) -> Step:
    """``step`` with its posterior filled in from the previous step's (None: a start, from
    the stationary share of "off the map")."""
    if prev is None:
        off = settings.p_leave / max(settings.p_leave + settings.p_enter, 1e-12)
        predicted = np.full(len(step.names), (1 - off) / max(len(step.names), 1))
        predicted_off = off
    else:
        p, p_off, _ = _scaled(prev.log_p, prev.log_off)
        t = step.transition_into(prev, settings)
        predicted = p @ t.inside_p + p_off * t.enter_p
        predicted_off = float(p.sum()) * t.leave_p + p_off * t.stay_off_p
    e, e_off, _ = _scaled(step.log_e, step.log_e_off)
    step.log_p, step.log_off = _normalised(predicted * e, predicted_off * e_off)
    return step


def carry_headings(prev: Step, step: Step) -> None:
    """Fill the headings the frame did not observe from each state's most likely
    predecessor (turned by the odometry's yaw when given)."""
    unknown = np.isnan(step.heading)
    if not unknown.any() or step.into is None:
        return
    source = np.argmax(np.exp(prev.log_p)[:, None] * step.into.inside_p[:, unknown], axis=0)
    turn = 0.0 if step.odometry is None else step.odometry.dyaw_deg
    step.heading = step.heading.copy()
    step.heading[unknown] = (prev.heading[source] + turn) % 360.0


def pruned(step: Step, settings: FilterSettings, floor: float = -12.0) -> Step:
    """The step kept to its ``max_states`` likeliest states above ``exp(floor)`` of the best
    (the rest are dropped; the kept mass is renormalised with the off-map state's)."""
    if not len(step.log_p):
        return step
    order = np.argsort(-step.log_p, kind="stable")[: settings.max_states]
    order = order[step.log_p[order] >= step.log_p[order[0]] + floor]
    into = None if step.into is None else Transition(
        step.into.inside_p[:, order], step.into.leave_p, step.into.enter_p[order],
        step.into.stay_off_p)
    kept = Step(step.time_s, step.names[order], step.xy[order], step.heading[order],
                step.rotation[order], step.log_p[order], step.log_off, step.log_e[order],
                step.log_e_off, step.dt, step.odometry, into)
    p, p_off, _ = _scaled(kept.log_p, kept.log_off)
    kept.log_p, kept.log_off = _normalised(p, p_off)
    return kept


def smooth(steps: list[Step], settings: FilterSettings) -> tuple[np.ndarray, float]:
    """The smoothed (log posterior, log off) of ``steps[0]`` given all of ``steps`` (a
    fixed-lag window, oldest first): the backward pass over the stored transitions."""
    back, back_off = np.ones(len(steps[-1].names)), 1.0
    for earlier, later in zip(steps[-2::-1], steps[:0:-1]):
        t = later.transition_into(earlier, settings)
        e, e_off, _ = _scaled(later.log_e, later.log_e_off)
        ahead, ahead_off = e * back, e_off * back_off
        back = t.inside_p @ ahead + t.leave_p * ahead_off
        back_off = float(t.enter_p @ ahead) + t.stay_off_p * ahead_off
        scale = max(float(back.max()) if len(back) else 0.0, back_off)
        back, back_off = back / scale, back_off / scale
    p, p_off, _ = _scaled(steps[0].log_p, steps[0].log_off)
    return _normalised(p * back, p_off * back_off)


@dataclass
class Estimate:
    """What a belief says: the best exemplar (index into the step), the probability of being
    off the map, and of lying within `NEAR_M` of the best exemplar."""

    index: int
    p_off: float
    confidence: float

    @property
    def in_map(self) -> bool:
        return self.p_off < 0.5


def estimate(xy: np.ndarray, log_p: np.ndarray, log_off: float) -> Estimate:
    """The best state of a belief and its confidence (the mass within 1 m of it)."""
    p = np.exp(log_p)
    best = int(np.argmax(p))
    gap = xy - xy[best]
    near = gap[:, 0] ** 2 + gap[:, 1] ** 2 <= NEAR_M * NEAR_M
    return Estimate(best, float(math.exp(log_off)), float(p[near].sum()))


def agreed(filtered: Estimate, step: Step, exemplars: Exemplars,
           observation: Observation) -> Estimate:
    """The filtered estimate with the frame's own confidence ``c`` (the card's rule) folded
    in: where the frame's best match lies within `NEAR_M` of the filtered best, two answers
    that agree are as sure as the surer one (the larger confidence); where it does not, the
    filtered confidence times ``1 - c`` (a frame sure of another place makes the filter's
    answer doubtful). Chosen on the sequence benchmark's validation walks, where both raised
    recall at 99% precision; keeping the frame's own answer when it is confident did not."""
    if not len(observation.names) or not math.isfinite(observation.confidence):
        return filtered
    own = exemplars.xy[exemplars.index[str(observation.names[0])]]
    c = observation.confidence
    if np.linalg.norm(own - step.xy[filtered.index]) > NEAR_M:
        return Estimate(filtered.index, filtered.p_off, filtered.confidence * (1.0 - c))
    return Estimate(filtered.index, filtered.p_off, max(filtered.confidence, c))


# ------------------------------------------------------------------ a frame, end to end


@dataclass
class Exemplars:
    """The map's exemplars with positions: names (N,), xy (N, 2), yaw_deg (N,; NaN unknown)."""

    names: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray

    def __post_init__(self) -> None:
        self.index = {str(n): i for i, n in enumerate(self.names)}
        self._by_x = np.argsort(self.xy[:, 0], kind="stable")
        self._x = self.xy[self._by_x, 0]

    def within(self, points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Rows within ``radius`` of any of ``points`` (P, 2), and their distance to the
        nearest of them (only the band of x that can reach is measured)."""
        lo, hi = np.searchsorted(self._x, [points[:, 0].min() - radius,
                                           points[:, 0].max() + radius], side="left")
        band = self._by_x[lo:hi]
        y = self.xy[band, 1]
        band = band[(y >= points[:, 1].min() - radius) & (y <= points[:, 1].max() + radius)]
        gap = np.sqrt(((self.xy[band, None] - points[None]) ** 2).sum(axis=2)).min(axis=1)
        keep = gap <= radius
        return band[keep], gap[keep]

    def rows(self, names: np.ndarray) -> np.ndarray:
        return np.array([self.index[str(n)] for n in names], np.int64)


@dataclass
class Observation:
    """One frame's shortlist, best first: exemplar names, feature distances, and the roll
    estimate of the relative rotation (degrees; NaN for a model without rotation); and the
    frame's own confidence in its best match (the card's rule; NaN where there is none)."""

    names: np.ndarray
    distances: np.ndarray
    rotations: np.ndarray
    confidence: float = math.nan


def near_rows(exemplars: Exemplars, prev: Step, dt: float, odometry: Odometry | None,
              settings: FilterSettings, seeds: int = 4) -> np.ndarray:
    """Rows of the map's exemplars within reach (3 sigma and the move) of the previous
    frame's likeliest states, nearest first, at most ``max_candidates``."""
    if not len(prev.names):
        return np.zeros(0, np.int64)
    top = np.argsort(-prev.log_p, kind="stable")[:seeds]
    move = 0.0 if odometry is None else odometry.metres
    sigma = settings.sigma_m + (settings.speed_mps * dt if odometry is None
                                else settings.odometry_noise * move)
    rows, gap = exemplars.within(prev.xy[top], 3 * sigma + move)
    return rows[np.argsort(gap, kind="stable")][: settings.max_candidates]


def observe(exemplars: Exemplars, observation: Observation, prev: Step | None, time_s: float,
            odometry: Odometry | None, emission: Emission, settings: FilterSettings) -> Step:
    """A frame's states before filtering: its shortlist and the exemplars near the last
    frame's likely states (those off the shortlist at the shortlist's last distance)."""
    dt = 0.0 if prev is None else time_s - prev.time_s
    shortlist = exemplars.rows(observation.names)
    near = np.zeros(0, np.int64) if prev is None else near_rows(exemplars, prev, dt,
                                                                 odometry, settings)
    listed = np.zeros(len(exemplars.names), bool)
    listed[shortlist] = True
    extra = near[~listed[near]]
    rows = np.concatenate([shortlist, extra])
    floor = float(observation.distances[-1]) if len(observation.distances) else 2.0
    distances = np.concatenate([observation.distances, np.full(len(extra), floor)])
    rotation = np.concatenate([observation.rotations, np.full(len(extra), np.nan)])
    heading = (exemplars.yaw[rows] - rotation) % 360.0
    log_e, log_e_off = emissions(distances, emission, settings)
    return Step(time_s, exemplars.names[rows], exemplars.xy[rows], heading, rotation,
                np.zeros(len(rows)), 0.0, log_e, log_e_off, dt, odometry)


@dataclass
class Update:
    """What one frame gives: the filtered belief's estimate of this frame (into ``step``),
    the smoothed one of the frame ``lag`` back (into ``smoothed_step``), and whether the
    filter restarted (``reset``: why)."""

    step: Step
    filtered: Estimate
    smoothed_step: Step | None = None
    smoothed: Estimate | None = None
    reset: str | None = None


def advance(state: TrackState, exemplars: Exemplars, observation: Observation, time_s: float,
            size: tuple[int, int], odometry: Odometry | None, emission: Emission,
            settings: FilterSettings) -> Update:
    """Take one frame into ``state`` (changed in place); TrackError for a frame out of order,
    a time that is not a finite number, or a frame size other than the track's. A gap over
    ``max_gap_s`` restarts the filter (``Update.reset == "gap"``)."""
    reset = None
    if state.admit(time_s, size, settings.max_gap_s):
        reset = "gap"
        state.steps = []
    last = state.last
    step = forward(last, observe(exemplars, observation, last, time_s, odometry, emission,
                                 settings), settings)
    if last is not None:
        carry_headings(last, step)
    step = pruned(step, settings)
    state.steps = [*state.steps, step][-(settings.lag + 1):]
    update = Update(step, agreed(estimate(step.xy, step.log_p, step.log_off), step,
                                 exemplars, observation), reset=reset)
    if settings.lag and len(state.steps) == settings.lag + 1:
        log_p, log_off = smooth(state.steps, settings)
        update.smoothed_step = state.steps[0]
        update.smoothed = estimate(state.steps[0].xy, log_p, log_off)
    return update


# ------------------------------------------------------------------ a track's whole state


def frame_time(time_s: object) -> float:
    """A frame's time as a float; TrackError unless it is a finite number of seconds."""
    if isinstance(time_s, bool) or not isinstance(time_s, numbers.Real) or \
            not math.isfinite(time_s):
        raise TrackError(f"frame time must be a finite number of seconds, not {time_s!r}")
    return float(time_s)


@dataclass
class TrackState:
    """A track's filter state between frames: the last ``lag + 1`` steps (newest last) and
    the frame size every frame must keep. Round-trips through `to_bytes` (a JSON header and
    raw float64, no pickle) so that a service's worker processes can share it."""

    steps: list[Step] = field(default_factory=list)
    size: tuple[int, int] | None = None  # (H, W) of the track's frames
    frames: int = 0
    last_time_s: float | None = None

    @property
    def last(self) -> Step | None:
        return self.steps[-1] if self.steps else None

    def admit(self, time_s: float, size: tuple[int, int], max_gap_s: float) -> bool:
        """Count in a frame taken at ``time_s`` of ``size`` (H, W); whether it comes over
        ``max_gap_s`` after the last. TrackError (nothing changed) for a time that is not a
        finite number, a frame not after the last, or a size other than the track's."""
        time_s = frame_time(time_s)
        last = self.last_time_s
        if last is not None and time_s <= last:
            raise TrackError(f"frame at {time_s:g} s is not after the track's last frame "
                             f"({last:g} s): frames must come in time order")
        size = (int(size[0]), int(size[1]))
        if self.size is not None and size != tuple(self.size):
            raise TrackError(f"frame is {size[1]}x{size[0]} but this track's frames are "
                             f"{self.size[1]}x{self.size[0]}; start a new track for another "
                             "camera")
        self.size, self.frames, self.last_time_s = size, self.frames + 1, float(time_s)
        return last is not None and time_s - last > max_gap_s

    def to_bytes(self) -> bytes:
        """The state as bytes: a JSON header (scalars, each step's length), the steps' names
        as fixed-width UTF-32, then every step's numbers as one float64 buffer (with the transition
        into each step but the first, so that smoothing after a round trip is the same)."""
        steps = [(s, s.into if k else None) for k, s in enumerate(self.steps)]
        header = {"size": list(self.size) if self.size else None, "frames": self.frames,
                  "last_time_s": self.last_time_s,
                  "steps": [[len(s.names), s.time_s, s.log_off, s.log_e_off, s.dt,
                             None if s.odometry is None else
                             [s.odometry.dx, s.odometry.dy, s.odometry.dyaw_deg],
                             None if t is None else [len(t.inside_p), t.leave_p, t.stay_off_p]]
                            for s, t in steps]}
        names = (np.concatenate([s.names for s in self.steps]) if steps else np.zeros(0, str)
                 ).astype(str)
        header["names"] = names.dtype.itemsize // 4  # characters a name (UTF-32)
        head = json.dumps(header).encode()
        names = names.astype("<U" + str(max(header["names"], 1))).tobytes()
        numbers = np.concatenate([np.concatenate(
            [s.xy.ravel(), s.heading, s.rotation, s.log_p, s.log_e]
            + ([] if t is None else [t.inside_p.ravel(), t.enter_p])) for s, t in steps]
        ) if steps else np.zeros(0)
        return b"".join([_MAGIC, struct.pack("<II", len(head), len(names)), head, names,
                         numbers.astype("<f8").tobytes()])

    @classmethod
    def from_bytes(cls, data: bytes) -> TrackState:
        """What `to_bytes` wrote (ValueError for anything else)."""
        if data[:len(_MAGIC)] != _MAGIC:
            raise ValueError("not a track state")
        at = len(_MAGIC) + 8
        n_head, n_names = struct.unpack("<II", data[len(_MAGIC):at])
        header = json.loads(data[at:at + n_head])
        names = np.frombuffer(data[at + n_head:at + n_head + n_names],
                              "<U" + str(max(header["names"], 1))).astype(str)
        numbers = np.frombuffer(data, "<f8", offset=at + n_head + n_names).astype(np.float64)
        steps, row, at = [], 0, 0
        for n, time_s, log_off, log_e_off, dt, odometry, into in header["steps"]:
            part = numbers[at:at + 6 * n]
            transition = None
            if into is not None:
                m = into[0]
                inside = numbers[at + 6 * n:at + 6 * n + m * n].reshape(m, n)
                enter = numbers[at + (6 + m) * n:at + (7 + m) * n]
                transition = Transition(inside, into[1], enter, into[2])
                at += (m + 1) * n
            steps.append(Step(time_s, names[row:row + n], part[:2 * n].reshape(n, 2),
                              part[2 * n:3 * n], part[3 * n:4 * n], part[4 * n:5 * n], log_off,
                              part[5 * n:], log_e_off, dt,
                              None if odometry is None else Odometry(*odometry), transition))
            row, at = row + n, at + 6 * n
        size = header["size"]
        return cls(steps, None if size is None else (int(size[0]), int(size[1])),
                   int(header["frames"]), header["last_time_s"])
