"""The local navigation policy and metric (paper Sec. III-C), mostly through test doubles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from ocnn_cli.commands.navigate import navigate as navigate_command
from ocnn_cli.descriptors import pixel_embedder
from ocnn_cli.lab.bench import navigation as metric
from ocnn_cli.lab.bench.intervals import wilson
from ocnn_cli.lab.navigation import field as embedder_field
from ocnn_cli.lab.navigation import policy as nav
from ocnn_cli.lab.world.datasets import mapping_samples
from ocnn_cli.lab.world.scenes import BOX_KINDS, load_scene

SMALL = (32, 64)  # renders for the embedder tests: the pixels thumbnail is 16 x 32


@pytest.fixture(scope="module")
def home():
    return load_scene("home-11")


class Exact:
    """The true metric distance and the true rotation: the policy's best case."""

    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []

    def distances(self, episode, positions, yaw):
        self.seen.append(positions)
        return np.linalg.norm(positions - episode.target[:2], axis=1)

    def rotation(self, episode, pose):
        return float(episode.target[2] - pose[2])


class Toward(Exact):
    """Attracted to a fixed point that need not be the target (e.g. inside furniture)."""

    def __init__(self, point) -> None:
        super().__init__()
        self.point = np.asarray(point, float)

    def distances(self, episode, positions, yaw):
        self.seen.append(positions)
        return np.linalg.norm(positions - self.point, axis=1)


class Dither:
    """Never improves: sends the robot back and forth between two cells; no rotation."""

    def __init__(self, a, b) -> None:
        self.points, self.calls = (np.asarray(a, float), np.asarray(b, float)), 0

    def distances(self, episode, positions, yaw):
        self.calls += 1
        return np.linalg.norm(positions - self.points[self.calls % 2], axis=1)

    def rotation(self, episode, pose):
        return None


def test_episodes_are_seeded_and_start_near_the_target(home):
    episodes = metric.sample_episodes(home, 12, seed=3)
    again = metric.sample_episodes(home, 12, seed=3)
    exemplars = {(s.x, s.y, s.yaw_deg): s.room for s in mapping_samples(home)}
    for ep, twin in zip(episodes, again):
        np.testing.assert_array_equal(ep.start, twin.start)
        assert ep.look == twin.look and ep.look is not None
        room = exemplars[tuple(ep.target)]  # every target is a mapping exemplar
        assert home.is_free(ep.start[None, :2])[0]
        assert home.room_at(ep.start[None, :2])[0] == room
        assert 1.0 <= np.linalg.norm(ep.start[:2] - ep.target[:2]) <= 3.0
        assert 0.0 <= ep.start[2] < 360.0
    assert len({tuple(ep.target) for ep in episodes}) > 6


def test_exact_field_reaches_the_target():
    result = metric.run_navigation("exact", Exact(), ["home-11"], episodes=10, seed=0)
    assert result.success_rate >= 0.9
    won = [e for e in result.episodes if e.success]
    for e in won:
        assert e.heading_error_deg == pytest.approx(0.0, abs=1e-9)  # turned to the target's yaw
        assert e.final_distance <= nav.TOLERANCE
        start_gap = np.linalg.norm(e.episode.start[:2] - e.episode.target[:2])
        assert e.path_length >= start_gap - nav.TOLERANCE - 1e-9
        assert e.steps >= math.ceil((start_gap - nav.TOLERANCE) / (0.4 * math.sqrt(2)))
        assert e.steps == len(e.path) - 1 == len(e.searches)
    assert result.mean_steps == pytest.approx(np.mean([e.steps for e in won]))
    assert result.mean_path_length == pytest.approx(np.mean([e.path_length for e in won]))
    summary = result.to_dict()
    assert summary["episodes"] == 10 and sum(summary["outcomes"].values()) == 10


def test_gives_up_after_max_steps_and_skips_the_turn_without_rotation(home):
    ep = next(e for e in metric.sample_episodes(home, 20, seed=1)
              if home.is_free(e.start[None, :2] + [0.1, 0.0])[0])
    field = Dither(ep.start[:2], ep.start[:2] + [0.1, 0.0])
    result = nav.navigate(field, ep, max_steps=100)
    assert result.outcome == "timeout" and not result.success
    assert result.steps == 100 == field.calls and len(result.path) == 101
    assert result.turn_deg is None and result.yaw == ep.start[2]


def test_blocked_cells_are_never_searched_nor_entered(home):
    furniture = home.boxes[home.box_kind == BOX_KINDS.index("furniture")]
    rng = np.random.default_rng(0)
    for box in furniture[::9][:3]:
        centre, half_diagonal = (box[:2] + box[3:5]) / 2, np.linalg.norm(box[3:5] - box[:2]) / 2
        room = int(home.room_at(centre[None])[0])
        spots = home.sample_free(rng, 200, room=room)
        gaps = np.linalg.norm(spots - centre, axis=1) - half_diagonal
        start = spots[np.argmin(np.abs(gaps - 1.0))]  # about 1 m from the box's outline
        ep = nav.Episode(home, np.r_[centre, 0.0], np.r_[start, 0.0])
        field = Toward(centre)
        result = nav.navigate(field, ep, max_steps=40)
        assert result.outcome == "stuck" and len(result.path) > 2  # stopped at it, not in it
        for cells in field.seen:
            assert home.is_free(cells).all() and len(cells) <= 81
        assert home.is_free(result.path).all()


def test_moves_never_cross_walls(home):
    wall = home.rooms[0].rect
    here = np.array([wall[2] - 0.35, (wall[1] + wall[3]) / 2])  # by room 0's east wall
    cells = here + nav.grid_offsets(spacing=0.3)  # reaches 1.2 m: through the wall
    ok = nav.reachable(home, here, cells)
    beyond = home.is_free(cells) & (home.room_at(cells) != 0)
    assert beyond.any() and not ok[beyond].any()
    assert ok[len(cells) // 2] and (home.room_at(cells[ok]) == 0).all()


def test_orientation_turns_by_the_estimated_rotation(home):
    spot = home.sample_free(np.random.default_rng(5), 1)[0]
    ep = nav.Episode(home, np.r_[spot, 0.0], np.r_[spot, 270.0])  # a quarter turn left of it
    field = embedder_field.EmbedderField(pixel_embedder(), size=SMALL)
    result = nav.navigate(field, ep)
    assert result.turn_deg == pytest.approx(90.0, abs=360 / 32 / 2)
    assert abs(result.heading_error_deg) < 360 / 32 / 2
    assert result.outcome == "reached" and result.steps == 0  # it starts on the target


def test_embedder_field_batches_renders_and_forward_passes(home, monkeypatch):
    renders, embeds = [], []
    render = embedder_field.render_panoramas
    monkeypatch.setattr(embedder_field, "render_panoramas",
                        lambda scene, poses, *a: renders.append(len(poses)) or render(
                            scene, poses, *a))
    embedder = pixel_embedder()
    embed = embedder.embed
    monkeypatch.setattr(embedder, "embed", lambda images: embeds.append(len(images)) or embed(
        images))
    ep = metric.sample_episodes(home, 1, seed=2)[0]
    result = nav.navigate(embedder_field.EmbedderField(embedder, size=SMALL), ep, max_steps=3)
    searched = [len(s.cells) for s in result.searches]
    assert 1 <= result.steps <= 3 and all(8 < n <= 81 for n in searched)
    assert sorted(renders) == sorted(embeds) == sorted([1, 1, *searched])  # target, view, grids
    for s in result.searches:
        assert s.distances.shape == (len(s.cells),) and np.isfinite(s.distances).all()
    assert result.turn_deg is not None


def test_every_method_drives_the_same_episodes(home):
    """Paired episodes: the starts, targets and looks depend on the scene and seed only."""
    exact = metric.run_navigation("exact", Exact(), ["home-11"], episodes=6, seed=7)
    blind = metric.run_navigation("dither", Dither([0, 0], [1, 1]), ["home-11"], episodes=6,
                                  seed=7, max_steps=3)
    for a, b in zip(exact.episodes, blind.episodes, strict=True):
        np.testing.assert_array_equal(a.episode.start, b.episode.start)
        np.testing.assert_array_equal(a.episode.target, b.episode.target)
        assert a.episode.look == b.episode.look
    assert exact.success_rate > blind.success_rate == 0.0  # one field reaches, one never does
    summary = exact.to_dict(reference=blind)
    assert exact.success_rate == summary["outcomes"]["reached"] / 6
    reached = summary["outcomes"]["reached"]
    assert summary["success_interval"] == {"method": "wilson", "confidence": 0.95,
                                           **wilson(reached, 6).to_dict()}
    lead = exact.difference_to(blind)  # paired over the same six episodes
    assert lead.estimate == pytest.approx(exact.success_rate)
    assert summary["versus_reference"]["success_rate"] == lead.to_dict()
    assert exact.difference_to(exact).to_dict() == {"estimate": 0.0, "low": 0.0, "high": 0.0}
    other = metric.run_navigation("exact", Exact(), ["home-11"], episodes=6, seed=8)
    with pytest.raises(ValueError, match="not the same episodes"):
        exact.difference_to(other)


def test_run_navigation_drives_each_sampled_episode_with_the_field(home):
    result = metric.run_navigation("pixels", embedder_field.EmbedderField(pixel_embedder(),
                                   size=SMALL), ["home-11"], episodes=1, seed=0, max_steps=2)
    alone = nav.navigate(embedder_field.EmbedderField(pixel_embedder(), size=SMALL),
                         metric.sample_episodes(home, 1, seed=0)[0], max_steps=2)
    assert result.name == "pixels" and len(result.episodes) == 1
    run = result.episodes[0]
    assert (run.outcome, run.steps, run.turn_deg) == (alone.outcome, alone.steps, alone.turn_deg)
    np.testing.assert_array_equal(run.path, alone.path)


def test_navigate_command_draws_the_episode(tmp_path, home):
    app = typer.Typer()
    app.command()(navigate_command)
    runner = CliRunner()
    ep = metric.sample_episodes(home, 1, seed=4)[0]
    start, goal = ",".join(f"{v:.3f}" for v in ep.start), f"{ep.target[0]},{ep.target[1]}"
    out = tmp_path / "nav.png"
    done = runner.invoke(app, ["home-11", "--start", start, "--target", goal, "--out", str(out),
                               "--model", "pixels", "--max-steps", "1"])
    assert done.exit_code == 0, done.output
    assert out.stat().st_size > 10_000 and "after 1 steps" in done.output
    for args, words in ((["home-99", "--start", "1,1"], "unknown scene"),
                        (["home-11", "--start", "1;1"], "X,Y"),
                        (["home-11", "--start", "0,0"], "not free"),
                        (["home-11", "--start", "7.25,6.5", "--target", "3.8,3.06"],
                         "never leaves its room"),
                        (["home-11", "--start", start, "--target", "99999"], "exemplar")):
        args = [*args, *(["--target", goal] if "--target" not in args else []), "--out",
                str(tmp_path / "x.png")]
        bad = runner.invoke(app, args)
        assert bad.exit_code == 2 and words in bad.output
        assert len(bad.output.strip().splitlines()) == 1


class FlatAroundStart(Exact):
    """True distance, except a flat patch 0.6 m around the start where the start looks best:
    the fine grid alone cannot see out of it."""

    def distances(self, episode, positions, yaw):
        self.seen.append(positions)
        true = np.linalg.norm(positions - episode.target[:2], axis=1)
        start, here = episode.start[:2], positions[len(positions) // 2]
        gap = np.linalg.norm(positions - start, axis=1)
        flat = np.linalg.norm(start - episode.target[:2]) + 1e-3 * (gap > 1e-9)
        return np.where(gap < 0.6, flat, true) if np.allclose(here, start) else true


def test_a_robot_that_stays_put_searches_a_wider_grid_before_giving_up(home):
    ep = next(e for e in metric.sample_episodes(home, 20, seed=4)
              if np.linalg.norm(e.start[:2] - e.target[:2]) > 1.5)
    stuck = nav.navigate(FlatAroundStart(), ep, scales=(1.0, 0.5))
    assert stuck.outcome == "stuck" and stuck.steps == 2 and len(stuck.path) == 1
    field = FlatAroundStart()
    freed = nav.navigate(field, ep)
    assert freed.outcome == "reached"
    finer, wider = field.seen[1], field.seen[2]  # half the spacing, then twice it
    assert np.abs(finer - ep.start[:2]).max() == pytest.approx(0.2)
    assert len(wider) <= 81 and np.abs(wider - ep.start[:2]).max() > 0.6
    assert freed.steps == len(freed.searches) == len(freed.path) + 1  # two did not move
