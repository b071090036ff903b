"""PoseNet baseline: loss, training, mode of the views' nodes, labels, checkpoints, cache."""

from __future__ import annotations

import csv
import json
import math

import cv2
import numpy as np
import pytest
import torch
import typer
from ocnn_cli.models.posenet import (
    PoseNet,
    PoseNetCard,
    PoseNetConfig,
    heading_vector,
    mode_of_nodes,
    nearest_nodes,
    posenet_loss,
    train_posenet,
    vector_heading,
)
from ocnn_cli.models.zoo import CheckpointError, load_model, save_checkpoint
from typer.testing import CliRunner

from ocnn_cli.commands.train_posenet import posenet
from ocnn_cli.lab.bench.posenet_method import PoseNetMethod
from ocnn_cli.lab.posenet_maps import exemplar_views, view_headings
from ocnn_cli.lab.world.render import render_nfov, render_panoramas
from ocnn_cli.lab.world.scenes import load_scene

# Small enough for a few dozen steps in seconds on one thread.
TINY = PoseNetConfig(
    nfov_size=32, last_stage=2, output_stride=8, frozen_stages=0, hidden=32, dropout=0.0,
    iterations=40, batch=8, lr=3e-3, jitter=0.0, seed=0,
)


def synthetic_views(count: int = 8, size: int = 32) -> tuple[np.ndarray, ...]:
    """Distinct smooth colour patterns, each with its own position and heading."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size] / size
    views = []
    for i in range(count):
        f = 1 + i % 4
        channels = [np.sin(2 * np.pi * (f * xx + c / 3 + i / count))
                    * np.cos(np.pi * yy * (i // 4 + 1)) for c in range(3)]
        views.append(((np.stack(channels, -1) + 1) * 127.5).astype(np.uint8))
    positions = rng.uniform(-3, 3, (count, 2)).astype(np.float32)
    yaws = (np.arange(count) * 90.0 % 360).astype(np.float32)
    return np.stack(views), positions, yaws


def test_loss_matches_a_hand_computed_value():
    xy_hat = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    xy = torch.tensor([[3.0, 4.0], [1.0, 1.0]])
    u = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    u_hat = torch.tensor([[0.0, 2.0], [0.0, 5.0]])  # normalised: (0, 1) and (0, 1)
    # sample 0: ||(3, 4)|| = 5 and ||(1, 0) - (0, 1)|| = sqrt 2; sample 1: exact -> 0
    expected = (5.0 + 2.0 * math.sqrt(2.0) + 0.0) / 2
    assert float(posenet_loss(xy_hat, u_hat, xy, u, beta=2.0)) == pytest.approx(expected)


def test_heading_vector_round_trip_and_convention():
    yaws = torch.tensor([0.0, 90.0, 200.0, 359.0])
    u = heading_vector(yaws)
    assert torch.allclose(u[1], torch.tensor([0.0, 1.0]), atol=1e-6)  # (cos 90, sin 90)
    assert torch.allclose(vector_heading(3 * u), yaws, atol=1e-3)  # length does not matter


def test_training_lowers_the_loss_and_is_seeded():
    views, positions, yaws = synthetic_views()
    losses = []
    model, summary = train_posenet(views, positions, yaws, TINY,
                                   on_step=lambda s, v: losses.append(v), pretrained=False)
    assert len(losses) == TINY.iterations == summary["iterations"]
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])
    # the map frame is stored in the model: predictions come back in metres
    xy, headings = model.predict(views)
    assert xy.shape == (8, 2) and headings.shape == (8,)
    assert np.abs(xy - positions).mean() < np.abs(positions - positions.mean(0)).mean()
    again = []
    train_posenet(views, positions, yaws, TINY, on_step=lambda s, v: again.append(v),
                  pretrained=False)
    assert again[:5] == pytest.approx(losses[:5])


def test_training_resumes_from_its_state(tmp_path, monkeypatch):
    import ocnn_cli.models.posenet as posenet_module

    views, positions, yaws = synthetic_views()
    config = PoseNetConfig(**{**TINY.as_dict(), "iterations": 6, "dropout": 0.5})
    straight, _ = train_posenet(views, positions, yaws, config, pretrained=False)
    monkeypatch.setattr(posenet_module, "STATE_EVERY_S", 0.0)  # save after every step
    state = tmp_path / "run.state.pt"

    class Stop(Exception):
        pass

    def stop_at_4(step, _):
        if step == 4:
            raise Stop  # before step 4's save: the state holds step 3

    with pytest.raises(Stop):
        train_posenet(views, positions, yaws, config, on_step=stop_at_4, state_path=state,
                      pretrained=False)
    assert torch.load(state, weights_only=True)["step"] == 3
    steps = []
    resumed, summary = train_posenet(views, positions, yaws, config, state_path=state,
                                     on_step=lambda step, _: steps.append(step), pretrained=False)
    assert steps == [4, 5, 6] and summary["iterations"] == 6
    for key, value in straight.state_dict().items():
        assert torch.allclose(value.float(), resumed.state_dict()[key].float(), atol=1e-6), key
    other = PoseNetConfig(**{**config.as_dict(), "lr": 1e-2})
    with pytest.raises(CheckpointError, match="other settings"):
        train_posenet(views, positions, yaws, other, state_path=state, pretrained=False)


def test_mode_majority_then_summed_distance_then_lowest_index():
    nodes_xy = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    # a clear majority wins even when its summed distance is larger
    scores = np.zeros((4, 4))
    scores[:, 2] = 5.0
    assert mode_of_nodes([2, 2, 2, 0], scores) == 2
    # 2-2 tie: the tied node nearer (summed over all four predictions) wins
    predicted = np.array([[0.9, 0.0], [1.2, 0.0], [2.9, 0.0], [2.6, 0.0]])
    nodes, gaps = nearest_nodes(predicted, nodes_xy)
    assert list(nodes) == [1, 1, 3, 3]
    # node 1: 0.1 + 0.2 + 1.9 + 1.6 = 3.8; node 3: 2.1 + 1.8 + 0.1 + 0.4 = 4.4
    assert mode_of_nodes(nodes, gaps) == 1
    # all four differ: the same rule; here node 2 is nearest in sum
    predicted = np.array([[0.4, 0.0], [1.4, 0.0], [2.0, 0.0], [3.4, 0.0]])
    nodes, gaps = nearest_nodes(predicted, nodes_xy)
    assert sorted(nodes) == [0, 1, 2, 3] and mode_of_nodes(nodes, gaps) == 2
    # equal sums as well: the lowest index
    assert mode_of_nodes([3, 1, 3, 1], np.zeros((4, 4))) == 1
    with pytest.raises(ValueError):
        mode_of_nodes([], np.zeros((0, 4)))


def test_view_labels_are_the_headings_the_views_look_at(tmp_path):
    """A view cut from a panorama with label h is what a camera turned to heading h sees."""
    scene = load_scene("home-11")
    xy = scene.sample_free(np.random.default_rng(5), 2)
    poses = np.c_[xy, [30.0, 250.0]]
    with (tmp_path / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "x", "y", "yaw_deg"])
        for i, pano in enumerate(render_panoramas(scene, poses, (128, 256))):
            cv2.imwrite(str(tmp_path / f"p{i}.png"), cv2.cvtColor(pano, cv2.COLOR_RGB2BGR))
            writer.writerow([f"p{i}.png", *poses[i]])
    data = exemplar_views(tmp_path, 48)
    assert list(view_headings(30.0)) == [30.0, 120.0, 210.0, 300.0]
    assert data.headings.tolist() == [30.0, 120.0, 210.0, 300.0, 250.0, 340.0, 70.0, 160.0]
    assert np.allclose(data.positions[:4], poses[0, :2]) and np.allclose(data.positions[4:],
                                                                         poses[1, :2])
    for i, (view, heading) in enumerate(zip(data.views, data.headings)):
        p = i // 4
        # the pinhole renderer's first view looks at the pose's yaw: try four headings
        candidates = np.array([(poses[p, 0], poses[p, 1], heading + d) for d in (0, 90, 180, 270)])
        direct = render_nfov(scene, candidates, 48)[:, 0].astype(float)
        errors = np.abs(direct - view.astype(float)).mean(axis=(1, 2, 3))
        assert errors.argmin() == 0 and errors[0] < 0.5 * errors[1:].min(), errors


def test_checkpoint_round_trip_and_refusals(tmp_path):
    torch.manual_seed(0)
    model = PoseNet(TINY, centre=(2.0, -1.0), scale=4.0, pretrained=False).eval()
    views, _, _ = synthetic_views()
    before = model.predict(views)
    card = save_checkpoint(model, tmp_path / "pn", command="ocnn train posenet --test",
                           data_fingerprint="abc", summary={"iterations": 0})
    assert isinstance(card, PoseNetCard) and card.scale == 4.0 and card.centre == [2.0, -1.0]
    assert json.loads((tmp_path / "pn.json").read_text())["format"] == PoseNetCard.FORMAT
    loaded, loaded_card = load_model(tmp_path / "pn.safetensors", data_fingerprint="abc")
    after = loaded.predict(views)
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
    assert loaded_card == card and isinstance(loaded, PoseNet)
    # a card as the bench's cache wrote them before the zoo was generic still loads
    card_path = tmp_path / "pn.json"
    old = {k: v for k, v in json.loads(card_path.read_text()).items()
           if k not in ("recipe", "dtype")}
    card_path.write_text(json.dumps(old))
    assert load_model(tmp_path / "pn")[1].summary == {"iterations": 0}
    with pytest.raises(CheckpointError, match="trained on data"):
        load_model(tmp_path / "pn", data_fingerprint="other")
    # a card of an unknown format, and a card of another kind than its weights
    card_path = tmp_path / "pn.json"
    good = card_path.read_text()
    card_path.write_text(json.dumps({**json.loads(good), "format": "ocnn-unknown/1"}))
    with pytest.raises(CheckpointError, match="unknown card format 'ocnn-unknown/1'"):
        load_model(tmp_path / "pn")
    card_path.write_text(json.dumps({**json.loads(good), "format": "ocnn-model-card/1"}))
    with pytest.raises(CheckpointError, match="bad model card"):
        load_model(tmp_path / "pn")
    card_path.write_text(good)
    # tampered weights: one byte flipped
    weights = tmp_path / "pn.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        load_model(weights)


def write_map(folder, scene_id="home-11", count=6, seed=2, size=(64, 128)):
    scene = load_scene(scene_id)
    rng = np.random.default_rng(seed)
    poses = np.c_[scene.sample_free(rng, count), rng.choice([0.0, 90.0, 180.0, 270.0], count)]
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "x", "y", "yaw_deg"])
        for i, pano in enumerate(render_panoramas(scene, poses, size)):
            cv2.imwrite(str(folder / f"{i:05d}.png"), cv2.cvtColor(pano, cv2.COLOR_RGB2BGR))
            writer.writerow([f"{i:05d}.png", *poses[i]])
    return folder


def test_method_trains_once_then_hits_the_cache(tmp_path):
    mapping = write_map(tmp_path / "mapping")
    config = PoseNetConfig(**{**TINY.as_dict(), "iterations": 10})
    method = PoseNetMethod(config, cache_dir=tmp_path / "cache")
    steps = []
    method.progress = lambda done, total: steps.append((done, total))
    first = method.localize(mapping, mapping)
    assert method.trainings == 1 and steps[-1] == (10, 10)
    cached = method.cache_path(mapping)
    assert cached.exists() and not cached.with_suffix(".state.pt").exists()
    card = json.loads(cached.with_suffix(".json").read_text())
    assert card["command"].startswith("ocnn train posenet --map-data ")
    assert "--iterations 10" in card["command"] and "# with" in card["command"]
    stamp = cached.stat().st_mtime_ns
    again = PoseNetMethod(config, cache_dir=tmp_path / "cache")
    second = again.localize(mapping, mapping)
    assert again.trainings == 0 and cached.stat().st_mtime_ns == stamp
    assert second.exemplar == first.exemplar and len(first.exemplar) == 6
    assert len(first.seconds_per_query) == 6 and first.rotation_deg is None
    assert method.name == "posenet" and not method.has_rotation and not method.has_distance
    # other settings are another cache entry
    other = PoseNetMethod(PoseNetConfig(**{**config.as_dict(), "seed": 1}),
                          cache_dir=tmp_path / "cache")
    assert other.cache_path(mapping) != cached


def test_cli_trains_and_records_its_command(tmp_path):
    app = typer.Typer()
    app.command()(posenet)
    runner = CliRunner()
    mapping = write_map(tmp_path / "mapping", count=3)
    out = tmp_path / "pn.safetensors"
    result = runner.invoke(app, ["--map-data", str(mapping), "--out", str(out),
                                 "--iterations", "2", "--batch", "4", "--nfov-size", "16",
                                 "--quiet"])
    assert result.exit_code == 0, result.output
    _, card = load_model(out)
    assert card.command == (
        f"ocnn train posenet --map-data {mapping} --out {out} --iterations 2 --batch 4 "
        f"--lr 0.001 --nfov-size 16 --seed 0"
    )
    assert card.summary["views"] == 12
    bad = runner.invoke(app, ["--map-data", str(tmp_path), "--out", str(out)])
    assert bad.exit_code == 2 and "no poses.csv" in bad.output
    assert runner.invoke(app, ["--map-data", str(mapping), "--out", str(out),
                               "--nfov-size", "4"]).exit_code == 2
