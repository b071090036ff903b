"""The sequence benchmark's parts: robot walks, their odometry, shortlists and scores."""

from __future__ import annotations

import numpy as np
import pytest
from ocnn_cli.models.rolls import roll_distances
from ocnn_cli.models.tracking import Odometry, moved

from ocnn_cli.lab.bench.sequence import Frames, Pool, Scored, recovery, shortlists
from ocnn_cli.lab.bench.sequence_cache import FIELDS, load_frames, save_frames
from ocnn_cli.lab.world.scenes import load_scene
from ocnn_cli.lab.world.walks import HZ, SPEED, noisy_odometry, random_walk, true_odometry


@pytest.fixture(scope="module")
def scene():
    return load_scene("home-11")


def test_walks_keep_to_free_space_and_speed(scene):
    rng = np.random.default_rng(0)
    for kidnap in (False, True):
        walk = random_walk(scene, rng, 120, kidnap=kidnap)
        assert walk.poses.shape == (120, 3)
        steps = np.linalg.norm(np.diff(walk.poses[:, :2], axis=0), axis=1)
        if kidnap:
            assert 40 <= walk.kidnap <= 80
            jump = steps[walk.kidnap - 1]
            steps = np.delete(steps, walk.kidnap - 1)
            assert scene.room_at(walk.poses[walk.kidnap - 1, :2])[0] != \
                scene.room_at(walk.poses[walk.kidnap, :2])[0] or jump > 1.0
        assert steps.max() <= SPEED / HZ + 1e-9
        rooms = scene.room_at(walk.poses[:, :2])
        free = scene.is_free(walk.poses[:, :2])
        assert free[rooms >= 0].mean() > 0.9  # off free space only in doorways
        assert (rooms >= 0).mean() > 0.9


def test_odometry_is_the_motion_in_the_robots_frame(scene):
    walk = random_walk(scene, np.random.default_rng(1), 60)
    odometry = true_odometry(walk.poses)
    for k in range(1, 60):  # replaying each step from the pose before lands on the next pose
        step = Odometry(*odometry[k])
        there = moved(walk.poses[k - 1:k, :2], walk.poses[k - 1:k, 2], step)[0]
        assert there == pytest.approx(walk.poses[k, :2], abs=1e-9)
        assert (walk.poses[k - 1, 2] + step.dyaw_deg - walk.poses[k, 2]) % 360 == \
            pytest.approx(0, abs=1e-9)
    noisy = noisy_odometry(walk, np.random.default_rng(2))
    error = np.linalg.norm(noisy[1:, :2] - odometry[1:, :2], axis=1)
    assert 0 < np.median(error) < 0.05


def test_a_kidnap_shows_no_motion_in_the_odometry(scene):
    walk = random_walk(scene, np.random.default_rng(3), 90, kidnap=True)
    noisy = noisy_odometry(walk, np.random.default_rng(4))
    assert (noisy[walk.kidnap] == 0).all() and np.abs(noisy[walk.kidnap + 1]).sum() > 0


def test_shortlists_are_the_exact_min_over_rolls():
    rng = np.random.default_rng(5)
    z = rng.normal(size=(7, 20, 6)).astype(np.float32)
    z /= np.linalg.norm(z.reshape(7, -1), axis=1)[:, None, None]
    e = rng.normal(size=(50, 20, 6)).astype(np.float32)
    e /= np.linalg.norm(e.reshape(50, -1), axis=1)[:, None, None]
    top, distances, rotations = shortlists(z, e, roll=True, k=5)
    exact = roll_distances(z, e)  # (Q, M, w)
    best = exact.min(axis=2)
    assert (top == np.argsort(best, axis=1, kind="stable")[:, :5]).all()
    assert distances == pytest.approx(np.sort(best, axis=1)[:, :5], abs=1e-4)
    assert np.isfinite(rotations).all()
    _, _, none = shortlists(z, e, roll=False, k=5)
    assert np.isnan(none).all()


def test_recovery_counts_frames_until_answers_stay_right():
    right = np.array([True] * 10 + [False] * 4 + [True, False] + [True] * 10)
    pool = Pool(np.zeros(len(right), np.int64), np.array(["s"]), np.ones(len(right), bool),
                [(np.arange(len(right)), 10)])
    scored = Scored(np.zeros((len(right), 11), bool), right, np.zeros(len(right)))
    assert recovery(pool, scored).tolist() == [6]  # frame 16 starts five right in a row
    never = Scored(scored.hits, np.r_[right[:10], np.zeros(16, bool)], scored.confidence)
    assert recovery(pool, never).tolist() == [16]  # the rest of the walk, a lower bound


@pytest.mark.parametrize("args, message", [
    (["--metric", "sequence", "--data", "somewhere"], "renders its own walks"),
    (["--metric", "recall-tolerance", "--walks", "4"], "--walks: only with --metric sequence"),
    (["--metric", "recall-tolerance", "--cache", "kept"], "--cache: only with --metric sequence"),
    (["--metric", "sequence", "--cache", "pyproject.toml"], "not a folder"),
    (["--metric", "sequence", "--methods", "pixels"], "no 'not in the map' rule"),
])
def test_sequence_bench_refuses_what_it_cannot_run(args, message):
    from typer.testing import CliRunner

    from ocnn_cli.cli import app

    result = CliRunner().invoke(app, ["bench", *args, "--quiet"])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output


def test_kept_frames_read_back_as_written(tmp_path):
    rng = np.random.default_rng(0)

    def frames(n: int) -> Frames:
        return Frames(np.arange(n) // 3, rng.random(n) < 0.7, rng.integers(0, 50, n),
                      rng.integers(0, 50, (n, 4)), rng.random((n, 4)),
                      np.where(rng.random((n, 4)) < 0.5, np.nan, rng.random((n, 4))),
                      rng.random(n))

    written = [{"as-mapped": [frames(6), frames(4)], "rearranged": [frames(5), frames(3)]}]
    path = tmp_path / "kept" / "frames.npz"
    save_frames(path, written)
    back = load_frames(path, Frames, 1, ("as-mapped", "rearranged"), 2)
    for condition, scenes in written[0].items():
        for a, b in zip(scenes, back[0][condition]):
            for name in FIELDS:
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert sorted(p.name for p in path.parent.iterdir()) == ["frames.npz"]  # no partial left
