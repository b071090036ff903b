"""The bench's interval statistics on cases with a known answer."""

from __future__ import annotations

import numpy as np
import pytest

from ocnn_cli.lab.bench.intervals import (
    Interval,
    bootstrap_means,
    bootstrap_ratios,
    paired_difference,
    resample_counts,
    wilson,
)


@pytest.mark.parametrize("successes, trials, low, high", [
    # Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score)
    (81, 263, 0.2553, 0.3662),
    (15, 148, 0.0624, 0.1605),
    (0, 20, 0.0, 0.1611),
    (1, 29, 0.0061, 0.1718),
    (29, 29, 0.8830, 1.0),
])
def test_wilson_interval_matches_the_textbook(successes, trials, low, high):
    ci = wilson(successes, trials)
    assert ci.estimate == successes / trials
    assert (ci.low, ci.high) == (pytest.approx(low, abs=1e-4), pytest.approx(high, abs=1e-4))


def test_bootstrap_of_constant_data_has_zero_width():
    strata = np.repeat(["a", "b", "c"], 50)
    for value in (0.0, 1.0, 0.37):
        ci = bootstrap_means(np.full(150, value), strata)[0]
        assert ci.high - ci.low == pytest.approx(0.0, abs=1e-12)
        assert ci.low == pytest.approx(value) and ci.estimate == pytest.approx(value)


def test_bootstrap_of_a_fair_coin_is_about_five_points_each_side():
    """Bernoulli(0.5), n = 400: standard error 0.025, so a 95% interval of about +-4.9."""
    values = np.r_[np.ones(200), np.zeros(200)]
    ci = bootstrap_means(values, np.zeros(400))[0]
    assert ci.estimate == 0.5
    assert ci.high - 0.5 == pytest.approx(0.049, abs=0.006)
    assert 0.5 - ci.low == pytest.approx(0.049, abs=0.006)


def test_resampling_within_scenes_keeps_each_scene_whole():
    """One scene all right, the other all wrong: every resample has the same mean."""
    strata = np.repeat([0, 1], 200)
    values = np.r_[np.ones(200), np.zeros(200)]
    ci = bootstrap_means(values, strata)[0]
    assert ci.low == ci.high == 0.5
    counts = resample_counts(strata, resamples=50, seed=3)
    assert (counts[:, :200].sum(axis=1) == 200).all() and (counts.sum(axis=1) == 400).all()
    np.testing.assert_array_equal(counts, resample_counts(strata, resamples=50, seed=3))


def test_paired_difference_of_identical_methods_is_exactly_zero():
    rng = np.random.default_rng(1)
    correct = rng.random((300, 11)) < 0.6
    strata = np.repeat(["x", "y", "z"], 100)
    for ci in paired_difference(correct, correct, strata):
        assert ci.estimate == ci.low == ci.high == 0.0
        assert not ci.excludes_zero()


def test_paired_difference_sees_a_lead_the_unpaired_intervals_hide():
    """B is A with 10 of 400 answers turned wrong: the separate intervals overlap, the paired
    interval of A - B excludes 0."""
    rng = np.random.default_rng(2)
    a = rng.random(400) < 0.5
    b = a.copy()
    b[np.flatnonzero(a)[:10]] = False
    strata = np.zeros(400)
    sep_a, sep_b = bootstrap_means(a, strata)[0], bootstrap_means(b, strata)[0]
    assert sep_a.low < sep_b.high  # overlapping
    diff = paired_difference(a, b, strata)[0]
    assert diff.estimate == pytest.approx(10 / 400) and diff.excludes_zero() and diff.low > 0


def test_ratio_bootstrap_leaves_out_resamples_without_the_bin():
    numerator = np.array([1.0, 0.0, 1.0, 1.0])
    inside = np.array([1.0, 0.0, 1.0, 0.0])  # two of four in the bin, both correct
    ci = bootstrap_ratios(numerator * inside, inside, np.zeros(4))[0]
    assert ci.estimate == ci.low == ci.high == 1.0
    empty = bootstrap_ratios(np.zeros(4), np.zeros(4), np.zeros(4))[0]
    assert np.isnan(empty.estimate) and np.isnan(empty.low)
    assert Interval(np.nan, np.nan, np.nan).to_dict() == {"estimate": None, "low": None,
                                                          "high": None}


def test_a_scene_of_one_item_gives_no_interval_rather_than_a_false_certainty():
    """Three episodes, one a scene: within-scene resampling could never vary them."""
    ci = paired_difference(np.array([1.0, 1.0, 1.0]), np.array([0.0, 1.0, 1.0]),
                           np.array(["a", "b", "c"]))[0]
    assert ci.estimate == pytest.approx(1 / 3) and np.isnan(ci.low) and np.isnan(ci.high)
    assert not ci.excludes_zero()
