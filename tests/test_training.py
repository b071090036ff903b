"""The training loop: batch composition, roll augmentation, resume, calibration, the CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from ocnn_cli.models.ocnn import build_model
from ocnn_cli.models.training import (
    BatchSampler,
    TrainConfig,
    TrainingSet,
    augment_rolls,
    fit_distance_calibration,
    load_training_set,
    train,
)
from ocnn_cli.models.zoo import load_model
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.lab.world.datasets import training_samples, write_dataset
from ocnn_cli.lab.world.scenes import load_scene


@pytest.fixture(scope="module")
def train_dir(tmp_path_factory):
    """A real (tiny) world training set: 2 places a room in two scenes, 80x160."""
    folder = tmp_path_factory.mktemp("train")
    samples = []
    for scene_id in ("home-01", "office-01"):
        first = 1 + max((dict(s.extra)["place"] for s in samples), default=-1)
        samples += [s for s in training_samples(load_scene(scene_id), places_per_room=2,
                                                first_place=first)][:60]
    write_dataset(folder, samples, size=(80, 160))
    return folder


def _tiny_model():
    return build_model("clcr", input_size=(80, 160), d=16, last_stage=3, output_stride=8,
                       pretrained=False)


def test_batches_hold_rooms_places_and_samples():
    rooms = np.repeat(np.arange(4), 6)  # 4 rooms x 3 places x 2 samples
    places = np.repeat(np.arange(12), 2)
    data = TrainingSet(np.zeros((24, 4, 8, 3), np.uint8), rooms, places,
                       np.zeros((24, 2), np.float32), np.zeros(24, np.float32))
    batch = BatchSampler(data, rooms_per_batch=2, places_per_room=2, samples_per_place=2).sample()
    assert len(batch) == 8
    assert len(set(rooms[batch])) == 2 and len(set(places[batch])) == 4
    for place in set(places[batch]):
        assert (places[batch] == place).sum() == 2


def test_roll_augmentation_turns_image_and_label_together():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (3, 4, 20, 3), dtype=np.uint8)
    yaws = np.array([0.0, 90.0, 350.0])
    rolled, new_yaws = augment_rolls(images, yaws, np.random.default_rng(1))
    shifts = np.round((new_yaws - yaws) % 360 / 18).astype(int)
    for image, turned, shift in zip(images, rolled, shifts):
        np.testing.assert_array_equal(turned, np.roll(image, -shift, axis=1))


def test_loader_labels_rooms_and_places(train_dir):
    data = load_training_set(train_dir, (80, 160))
    assert data.images.shape[1:] == (80, 160, 3)
    assert len(set(data.rooms)) >= 4 and len(set(data.places)) >= 8
    assert data.fingerprint


def test_loader_reads_through_the_validated_reader(train_dir, tmp_path):
    """A truncated image is refused by name (not half-decoded); others read as a query's."""
    from ocnn_cli.models.images import PanoramaError, load_panorama, resize

    folder = tmp_path / "train"
    shutil.copytree(train_dir, folder)
    data = load_training_set(folder, (40, 80))
    first = sorted(folder.glob("*.png"))[0]
    np.testing.assert_array_equal(data.images[0], resize(load_panorama(first), (40, 80)))
    first.write_bytes(first.read_bytes()[:-200])
    with pytest.raises(PanoramaError, match=f"{first.name}: truncated PNG"):
        load_training_set(folder, (40, 80))


def test_resumed_training_equals_an_uninterrupted_run(train_dir, tmp_path):
    data = load_training_set(train_dir, (80, 160))
    config = TrainConfig(iterations=4, rooms_per_batch=2, places_per_room=2, samples_per_place=2,
                         checkpoint_every_s=0.0)
    torch.manual_seed(0)
    straight = _tiny_model()
    train(straight, data, config, tmp_path / "a.pt", tmp_path / "a.jsonl")
    state = tmp_path / "b.pt"
    torch.manual_seed(0)
    interrupted = _tiny_model()
    with pytest.raises(_Stop):  # killed during step 3: the state on disk is after step 2
        train(interrupted, data, config, state, tmp_path / "b.jsonl",
              on_step=lambda step, loss: _stop_at(step, 3))
    torch.manual_seed(1)  # a resumed run must not depend on the fresh model's init
    resumed = _tiny_model()
    train(resumed, data, config, state, tmp_path / "b.jsonl")
    for a, b in zip(straight.state_dict().values(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b)
    log = [json.loads(line) for line in (tmp_path / "b.jsonl").read_text().splitlines()]
    assert [row["step"] for row in log][-2:] == [3, 4]


def test_a_twenty_step_smoke_run_trains(train_dir, tmp_path):
    """`ocnn train --iterations 20` ended in ZeroDivisionError in the one-cycle schedule."""
    data = load_training_set(train_dir, (80, 160))
    config = TrainConfig(iterations=20, rooms_per_batch=2, places_per_room=2, samples_per_place=1)
    summary = train(_tiny_model(), data, config, tmp_path / "s.pt", tmp_path / "s.jsonl")
    log = [json.loads(line) for line in (tmp_path / "s.jsonl").read_text().splitlines()]
    assert summary["iterations"] == 20 and [row["step"] for row in log] == list(range(1, 21))
    assert all(0 < row["lr"] <= config.lr for row in log) and np.isfinite(summary["final_loss"])


class _Stop(Exception):
    pass


def _stop_at(step: int, last: int) -> None:
    if step == last:
        raise _Stop


def test_calibration_is_monotone_and_roughly_right():
    rng = np.random.default_rng(0)
    positions = rng.uniform(0, 4, (40, 2)).astype(np.float32)
    # descriptors whose distance grows with metric distance: a smooth embedding of position
    z = np.concatenate([np.cos(positions[:, :1] * np.arange(1, 9)),
                        np.sin(positions[:, 1:] * np.arange(1, 9))], axis=1)
    z = np.tile(z[:, None, :], (1, 4, 1)).astype(np.float32)
    z /= np.linalg.norm(z.reshape(40, -1), axis=1)[:, None, None]
    dense = fit_distance_calibration(z, np.zeros(40, int), positions, roll=True)
    assert np.all(np.diff(dense["metres"]) >= 0)
    assert dense["metres"][0] < dense["metres"][-1]


def test_calibration_with_places_reaches_past_the_nearest_sample():
    # 10 places 1 m apart on a line, 4 samples 1 cm apart at each; descriptors track x
    places = np.repeat(np.arange(10), 4)
    x = places + 0.01 * np.tile(np.arange(4), 10)
    positions = np.c_[x, np.zeros_like(x)].astype(np.float32)
    z = np.stack([np.cos(x / 10), np.sin(x / 10)], axis=1)[:, None, :].astype(np.float32)
    rooms = np.zeros(40, int)
    dense = fit_distance_calibration(z, rooms, positions, roll=False)
    both = fit_distance_calibration(z, rooms, positions, roll=False, places=places)
    assert dense["metres"][-1] < 0.05  # every nearest sample is at its own place
    assert both["metres"][-1] == pytest.approx(1.0, abs=0.05)  # a sparse map: the next place
    assert np.all(np.diff(both["metres"]) >= 0) and np.all(np.diff(both["feature"]) >= 0)


def test_train_command_writes_a_loadable_checkpoint(train_dir, tmp_path, monkeypatch):
    import ocnn_cli.models.training as training

    monkeypatch.setitem(training.BASE_CONFIGS, "efficientnet-lite0",
                        _tiny_model().config)
    out = tmp_path / "ckpt" / "mine"
    result = CliRunner().invoke(app, ["train", "--variant", "clcr", "--data", str(train_dir),
                                      "--out", str(out), "--iterations", "2", "--batch", "16",
                                      "--samples-per-place", "2", "--d", "16", "--rows", "2",
                                      "--quiet"])
    assert result.exit_code == 0, result.output
    model, card = load_model(out.with_suffix(".safetensors"))
    assert card.iterations == 2
    assert card.command.startswith("ocnn train --recipe ocnn-clcr --variant clcr")
    assert card.recipe == ""  # --iterations 2 --batch 16: not the recipe's settings
    assert (card.config.d, card.config.rows) == (16, 2) and model.config.rows == 2
    assert card.calibration["feature"] and card.data_fingerprint
    assert (out.with_suffix(".log.jsonl")).exists()


def test_train_command_refuses_a_folder_without_poses(tmp_path):
    result = CliRunner().invoke(app, ["train", "--data", str(tmp_path), "--out",
                                      str(tmp_path / "x")])
    assert result.exit_code == 2 and "no poses.csv" in result.stderr
