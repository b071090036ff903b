"""The filter over a map's exemplars (models/tracking.py), on hand-made maps and streams."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from ocnn_cli.models.openset import OpenSetRule
from ocnn_cli.models.tracking import (
    Emission,
    Exemplars,
    FilterSettings,
    Observation,
    Odometry,
    TrackError,
    TrackState,
    advance,
    emission_from_rule,
    log_motion,
    log_turn,
    moved,
    smooth,
)

EMISSION = Emission(beta=12.0, off_distance=0.6)
# The hand-made frames below are noisier than the world's (a frame's evidence is weaker), so
# the filter trusts them more than its defaults (chosen on the world's walks) do.
SETTINGS = FilterSettings(emission_scale=1.0, sigma_m=0.3)


def two_rooms(spacing: float = 0.1) -> Exemplars:
    """Two 10 m corridors (y = 0 and y = 20) with an exemplar every ``spacing`` m, yaw 90."""
    xs = np.arange(0.0, 10.0, spacing)
    xy = np.r_[np.c_[xs, np.zeros_like(xs)], np.c_[xs, np.full_like(xs, 20.0)]]
    return Exemplars(np.array([f"e{i}" for i in range(len(xy))]), xy, np.full(len(xy), 90.0))


def look(exemplars: Exemplars, where: np.ndarray | None, rng: np.random.Generator,
         noise: float = 0.1, k: int = 32, twin: bool = True) -> Observation:
    """A frame's shortlist: distance grows with metres from ``where``; with ``twin`` the
    other corridor's exemplar at the same x looks almost alike (a look-alike room, 0.04
    farther in feature distance). ``where`` None: a place off the map (every exemplar far)."""
    if where is None:
        d = 0.9 + rng.normal(0, noise, len(exemplars.xy))
    else:
        gap = np.linalg.norm(exemplars.xy - where, axis=1)
        if twin:
            mirror = np.abs(exemplars.xy[:, 1] - 20.0 + where[1])
            gap = np.minimum(gap, np.hypot(exemplars.xy[:, 0] - where[0], mirror) + 0.04 / 0.15)
        d = 0.25 + 0.15 * gap + rng.normal(0, noise, len(gap))
    order = np.argsort(d)[:k]
    return Observation(exemplars.names[order], d[order], np.zeros(k))


def run(exemplars: Exemplars, path: list, settings: FilterSettings, odometry: bool = True,
        seed: int = 0, twin: bool = True) -> tuple[list, list, list]:
    """Filter a stream along ``path`` (positions, None off the map) at 5 Hz: the filtered
    best positions, the per-frame best positions and p_off per frame."""
    rng = np.random.default_rng(seed)
    state, filtered, single, p_off = TrackState(), [], [], []
    for t, where in enumerate(path):
        obs = look(exemplars, where, rng, twin=twin)
        step = None
        if odometry and t and path[t - 1] is not None and where is not None:
            d = where - path[t - 1]  # facing +x (heading 90): forward is +x, right is -y
            step = Odometry(float(d[0]), float(-d[1]), 0.0)
        update = advance(state, exemplars, obs, t * 0.2, (64, 128), step, EMISSION, settings)
        filtered.append(update.step.xy[update.filtered.index])
        single.append(exemplars.xy[exemplars.index[str(obs.names[0])]])
        p_off.append(update.filtered.p_off)
    return filtered, single, p_off


def hits(answers: list, path: list, tolerance: float = 0.5) -> np.ndarray:
    return np.array([where is not None and np.linalg.norm(a - where) <= tolerance
                     for a, where in zip(answers, path)])


# ---------------------------------------------------------------------- motion and odometry


def test_odometry_composes_in_the_robot_frame():
    # 1 m forward while turning 90 right, then 1 m forward: 1 forward and 1 right of the start.
    total = Odometry(1.0, 0.0, 90.0).then(Odometry(1.0, 0.0, 0.0))
    assert (total.dx, total.dy, total.dyaw_deg) == pytest.approx((1.0, 1.0, 90.0))
    back = Odometry(0.0, 0.0, 170.0).then(Odometry(0.0, 0.0, 30.0))
    assert back.dyaw_deg == pytest.approx(-160.0)  # wrapped into [-180, 180)


@pytest.mark.parametrize("bad", [math.nan, math.inf, "1"])
def test_odometry_must_be_finite_numbers(bad):
    with pytest.raises(TrackError, match="odometry dy"):
        Odometry(0.1, bad, 0.0)


def test_moved_follows_the_heading_convention():
    # heading 90 looks along +x: forward is +x, right is -y (docs/CONVENTIONS.md)
    out = moved(np.array([[1.0, 1.0]]), np.array([90.0]), Odometry(2.0, 0.5, 0.0))
    assert out[0] == pytest.approx([3.0, 0.5])
    out = moved(np.array([[0.0, 0.0]]), np.array([0.0]), Odometry(1.0, 1.0, 0.0))
    assert out[0] == pytest.approx([1.0, 1.0])  # heading 0 looks along +y, right is +x


def test_motion_prefers_where_the_odometry_leads_and_the_turn_it_made():
    settings = FilterSettings()
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    w = log_motion(np.zeros((1, 2)), np.array([90.0]), xy, 0.2, Odometry(1.0, 0.0, 0.0),
                   settings)
    assert np.argmax(w[0]) == 1  # 1 m forward, facing +x
    w = log_motion(np.zeros((1, 2)), np.array([0.0]), xy, 0.2, Odometry(1.0, 0.0, 0.0),
                   settings)
    assert np.argmax(w[0]) == 2  # the same move facing +y
    turn = log_turn(np.array([10.0]), np.array([100.0, 10.0, np.nan]),
                    Odometry(0.0, 0.0, 90.0), settings)
    assert turn[0, 0] == pytest.approx(0.0) and turn[0, 1] < -5 and turn[0, 2] == 0.0
    # without odometry the spread grows with the time step
    far = np.array([[2.0, 0.0]])
    slow = log_motion(np.zeros((1, 2)), np.array([0.0]), far, 0.2, None, settings)
    fast = log_motion(np.zeros((1, 2)), np.array([0.0]), far, 2.0, None, settings)
    assert fast[0, 0] > slow[0, 0]


def test_emission_from_rule_is_the_rules_even_odds_and_slope():
    rule = OpenSetRule(["distance"], [0.6], [0.5], [-2.0], 1.0, 0.9)
    emission = emission_from_rule(rule)
    assert emission.beta == pytest.approx(4.0)
    assert emission.off_distance == pytest.approx(0.85)
    conf = rule.confidence({"distance": np.array([emission.off_distance])})
    assert conf[0] == pytest.approx(0.5)
    assert emission_from_rule(OpenSetRule(["margin"], [0.0], [1.0], [1.0], 0.0, 0.5)) is None
    assert emission_from_rule(OpenSetRule(["distance"], [0.6], [0.5], [2.0], 0.0, 0.5)) is None
    assert emission_from_rule(None) is None


# ----------------------------------------------------------------------------- the stream


def test_the_filter_beats_per_frame_answers_in_look_alike_rooms():
    exemplars, settings = two_rooms(), SETTINGS
    path = [np.array([0.5 + 0.1 * t, 0.0]) for t in range(80)]
    for odometry in (True, False):
        filtered, single, _ = run(exemplars, path, settings, odometry)
        ok_f, ok_s = hits(filtered, path).mean(), hits(single, path).mean()
        assert ok_s < 0.8  # the look-alike room takes many frames alone
        assert ok_f > ok_s + 0.15, (odometry, ok_f, ok_s)


def test_off_the_map_is_found_and_left():
    exemplars, settings = two_rooms(), SETTINGS
    path = ([np.array([0.5 + 0.1 * t, 0.0]) for t in range(20)] + [None] * 15
            + [np.array([5.0 + 0.1 * t, 0.0]) for t in range(20)])
    filtered, _, p_off = run(exemplars, path, settings, twin=False)
    assert max(p_off[:20]) < 0.5
    assert all(p > 0.5 for p in p_off[25:35])  # off the map within five frames of leaving
    assert all(p < 0.5 for p in p_off[40:])
    assert hits(filtered[45:], path[45:]).mean() >= 0.7


def test_a_kidnapped_robot_is_found_again():
    exemplars, settings = two_rooms(), SETTINGS
    path = ([np.array([0.5 + 0.1 * t, 0.0]) for t in range(30)]
            + [np.array([8.0 - 0.1 * t, 20.0]) for t in range(40)])
    filtered, _, _ = run(exemplars, path, settings, odometry=False, twin=False)
    right = hits(filtered, path)
    assert right[:30].mean() > 0.8
    room = np.array([a[1] for a in filtered])  # which corridor the filter believes
    recovered = int(np.argmax(room[30:] == 20.0))
    assert recovered <= 10 and (room[30 + recovered:] == 20.0).all()
    assert right[30 + recovered:].mean() > 0.8


def test_smoothing_equals_summing_every_path():
    """The fixed-lag backward pass against brute force over all state paths."""
    exemplars, settings = two_rooms(1.0), FilterSettings(max_states=4, max_candidates=3)
    rng = np.random.default_rng(1)
    state = TrackState()
    for t in range(3):
        obs = look(exemplars, np.array([1.0 + 0.5 * t, 0.0]), rng, k=3)
        advance(state, exemplars, obs, t * 0.2, (8, 16), Odometry(0.5, 0.0, 0.0), EMISSION,
                settings)
    steps = state.steps[-3:]
    log_p, log_off = smooth(steps, settings)
    # brute force: every path through the three steps' states (index -1: off the map)
    options = [list(range(len(s.names))) + [-1] for s in steps]
    total = np.zeros(len(steps[0].names) + 1)
    for path in itertools.product(*options):
        first = path[0]
        weight = steps[0].log_off if first == -1 else steps[0].log_p[first]
        for earlier, later, (i, j) in zip(steps, steps[1:], zip(path, path[1:])):
            t = later.transition_into(earlier, settings)
            if i == -1:
                move = t.stay_off if j == -1 else t.enter[j]
            else:
                move = t.leave if j == -1 else t.inside[i, j]
            weight += move + (later.log_e_off if j == -1 else later.log_e[j])
        total[first] += math.exp(weight)
    total /= total.sum()
    assert np.exp(log_p) == pytest.approx(total[:-1], abs=1e-9)
    assert math.exp(log_off) == pytest.approx(total[-1], abs=1e-9)


def test_a_state_round_trips_and_goes_on_as_before():
    exemplars, settings = two_rooms(), SETTINGS
    rng = np.random.default_rng(2)
    state = TrackState()
    for t in range(6):
        advance(state, exemplars, look(exemplars, np.array([1 + 0.1 * t, 0.0]), rng),
                t * 0.2, (64, 128), Odometry(0.1, 0.0, 0.0), EMISSION, settings)
    copy = TrackState.from_bytes(state.to_bytes())
    assert (copy.size, copy.frames, copy.last_time_s) == ((64, 128), 6, 1.0)
    obs = look(exemplars, np.array([1.6, 0.0]), rng)
    a = advance(state, exemplars, obs, 1.2, (64, 128), Odometry(0.1, 0.0, 0.0), EMISSION,
                settings)
    b = advance(copy, exemplars, obs, 1.2, (64, 128), Odometry(0.1, 0.0, 0.0), EMISSION,
                settings)
    assert list(a.step.names) == list(b.step.names)
    assert np.exp(a.step.log_p) == pytest.approx(np.exp(b.step.log_p), abs=1e-6)
    assert a.smoothed.index == b.smoothed.index
    # the stored transitions come back too: smoothing after a round trip is the same
    assert b.smoothed.confidence == pytest.approx(a.smoothed.confidence, abs=1e-9)
    assert b.smoothed.p_off == pytest.approx(a.smoothed.p_off, abs=1e-12)


def test_the_frames_own_confidence_raises_agreeing_answers_and_lowers_others():
    exemplars, settings = two_rooms(), SETTINGS
    rng = np.random.default_rng(4)
    obs = look(exemplars, np.array([1.0, 0.0]), rng, twin=False)
    plain = advance(TrackState(), exemplars, obs, 0.0, (64, 128), None, EMISSION, settings)
    assert plain.filtered.confidence < 0.99
    sure = dataclasses.replace(obs, confidence=0.995)
    raised = advance(TrackState(), exemplars, sure, 0.0, (64, 128), None, EMISSION, settings)
    assert raised.filtered.confidence == pytest.approx(0.995)
    assert raised.filtered.index == plain.filtered.index  # the answer itself is the filter's

    # a track sure of the first corridor; a frame whose own best is in the other one
    state = TrackState()
    for t in range(10):
        advance(state, exemplars, look(exemplars, np.array([1 + 0.1 * t, 0.0]), rng, twin=False),
                t * 0.2, (64, 128), Odometry(0.1, 0.0, 0.0), EMISSION, settings)
    obs = look(exemplars, np.array([2.0, 0.0]), rng, twin=False)
    twin = exemplars.names[exemplars.index[str(obs.names[0])] + 100]  # same x, y = 20
    odd = Observation(np.concatenate([[twin], obs.names[:-1]]),
                      np.r_[obs.distances[0] - 0.01, obs.distances[:-1]],
                      np.zeros(len(obs.names)), confidence=0.995)
    copy = TrackState.from_bytes(state.to_bytes())
    update = advance(state, exemplars, odd, 2.0, (64, 128), Odometry(0.1, 0.0, 0.0), EMISSION,
                     settings)
    alone = advance(copy, exemplars, dataclasses.replace(odd, confidence=math.nan), 2.0,
                    (64, 128), Odometry(0.1, 0.0, 0.0), EMISSION, settings)
    assert update.step.xy[update.filtered.index][1] == 0.0  # the filter stays in its corridor
    assert alone.filtered.confidence > 0.5
    assert update.filtered.confidence == pytest.approx(alone.filtered.confidence * 0.005)


# ------------------------------------------------------------------------------ bad streams


def test_bad_frames_are_refused_and_change_nothing():
    exemplars, settings = two_rooms(), SETTINGS
    rng = np.random.default_rng(3)
    state = TrackState()
    obs = look(exemplars, np.array([1.0, 0.0]), rng)
    advance(state, exemplars, obs, 1.0, (64, 128), None, EMISSION, settings)
    before = state.to_bytes()
    for time_s, size, message in ((1.0, (64, 128), "not after"),
                                  (0.5, (64, 128), "not after"),
                                  (math.nan, (64, 128), "finite"),
                                  (1.2, (128, 256), "256x128 but this track's frames are 128x64")):
        with pytest.raises(TrackError, match=message):
            advance(state, exemplars, obs, time_s, size, None, EMISSION, settings)
        assert state.to_bytes() == before
    update = advance(state, exemplars, obs, 1.0 + settings.max_gap_s + 0.1, (64, 128), None,
                     EMISSION, settings)
    assert update.reset == "gap" and len(state.steps) == 1 and state.frames == 2


def test_settings_are_checked():
    with pytest.raises(TrackError, match="p_jump"):
        FilterSettings(p_jump=0.6, p_leave=0.5)
    with pytest.raises(TrackError, match="speed_mps"):
        FilterSettings(speed_mps=math.nan)
