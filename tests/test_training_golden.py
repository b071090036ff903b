"""The shipped recipes' losses: training code may be restructured, not changed.

`training_golden.json` holds the losses every step of each shipped recipe gives on a small
training set this file builds itself from the shipped photographs (not the world renderer, so
that a change of the world does not move them): O-CNN `clcr` in the default's first shape (d
64, one band, 2 samples a place), the shipped default's own shape (`ocnn-default`: d 160, 5
bands, 4 samples a place, its settings read from models/recipes.py), NetVLAD and PoseNet. The
first three were recorded on the training code before it shared one loop skeleton (commit
6ae31c7); `ocnn-default` on 2026-12-18, on the machine below. One thread; to record (the
tests then skip, they compare nothing): `OCNN_RECORD_GOLDEN=1 pytest
tests/test_training_golden.py -m ''`. A mismatch means a change of what training computes,
and so of what a rerun of a shipped recipe would give. The 50-step runs are `slow`; the
3-step runs are in `make test`.

On the recording machine the losses repeat bit for bit, but not on every CPU: MKL and oneDNN
pick their kernels by CPU vendor and instruction set, and round differently. Each recipe's
tolerance (relative, on every step) lies between two measurements, made with
`python tests/training_drift.py` on an AMD EPYC (AVX2, 2 cores), the largest relative
difference of a step's loss

- from the recorded losses there (drift: what another CPU does), and
- from that machine's own run with the learning rate 1% higher (sensitivity: what the
  smallest change of a setting does),

near their geometric mean (the 3-step tolerances of `ocnn-default` and `netvlad` a little
wider, 4x under their sensitivity, for CPUs not yet measured):

| recipe | steps | drift | sensitivity | tolerance |
|---|---|---|---|---|
| ocnn-clcr | 3 | 3.5e-7 | 2.3e-4 | 1e-5 |
| ocnn-clcr | 50 | 2.7e-5 | 2.3e-3 | 2.5e-4 |
| ocnn-default | 3 | (recorded there) | 5.0e-5 | 1e-5 |
| ocnn-default | 50 | (recorded there) | 1.6e-3 | 2e-4 |
| netvlad | 3 | 5.6e-7 | 5.9e-5 | 1.5e-5 |
| netvlad | 50 | 3.9e-4 | 5.0e-3 | 1.5e-3 |
| posenet | 3 | 2.1e-5 | 2.4e-3 | 2e-4 |
| posenet | 50 | 1.8e-2 | 4.5e-2 | 3e-2 |

`ocnn-default` was recorded on that machine, so its drift is taken to be `ocnn-clcr`'s (the
same code at another shape). The former 5e-2 for every recipe at 50 steps let a 1% change of
PoseNet's learning rate pass, and 2e-4 at 3 steps one of NetVLAD's or the default's.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

GOLDEN = Path(__file__).with_name("training_golden.json")
ASSETS = Path(__file__).resolve().parents[1] / "ocnn_cli" / "lab" / "world" / "assets"
RECORD = os.environ.get("OCNN_RECORD_GOLDEN") == "1"
# Relative tolerance by (recipe, steps): between the drift and the sensitivity (docstring).
TOLERANCE = {
    ("ocnn-clcr", 3): 1e-5, ("ocnn-clcr", 50): 2.5e-4,
    ("ocnn-default", 3): 1e-5, ("ocnn-default", 50): 2e-4,
    ("netvlad", 3): 1.5e-5, ("netvlad", 50): 1.5e-3,
    ("posenet", 3): 2e-4, ("posenet", 50): 3e-2,
}
SIZE = (80, 160)  # the shipped O-CNN and NetVLAD input: the loader resizes nothing


def _panorama(photos: list[np.ndarray], scene: int, room: int, place: int, sample: int,
              rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A panorama of four photographs chosen by room and place, turned by a random yaw."""
    height, width = SIZE
    first = 3 * scene + room + 2 * place
    tiles = [cv2.resize(photos[(first + k) % len(photos)], (width // 4, height),
                        interpolation=cv2.INTER_AREA) for k in range(4)]
    image = np.concatenate(tiles, axis=1).astype(np.float32)
    image = image * (0.8 + 0.1 * sample) + rng.normal(0, 4, image.shape)
    shift = int(rng.integers(0, width))
    return np.roll(image.clip(0, 255).astype(np.uint8), -shift, axis=1), shift * 360.0 / width


def build_training_set(folder: Path, samples: int) -> Path:
    """2 scenes x 4 rooms x 4 places x ``samples`` samples (80x160 PNGs) with a poses.csv; with
    3 samples the set every recipe was first recorded on."""
    photos = [cv2.imread(str(p))[..., ::-1] for p in sorted(ASSETS.glob("*.jpg"))]
    rng = np.random.default_rng(0)
    with (folder / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "scene", "room", "x", "y", "yaw_deg", "place"])
        place_id = 0
        for scene in range(2):
            for room in range(4):
                for place in range(4):
                    centre = np.array([6.0 * room + 1.5 * place, 1.0 + place % 2])
                    for sample in range(samples):
                        image, yaw = _panorama(photos, scene, room, place, sample, rng)
                        name = f"s{scene}-{place_id:03d}-{sample}.png"
                        assert cv2.imwrite(str(folder / name), image[..., ::-1])
                        x, y = centre + rng.uniform(-0.3, 0.3, 2)
                        writer.writerow([name, f"scene-{scene}", room, f"{x:.3f}", f"{y:.3f}",
                                         f"{yaw:.3f}", place_id])
                    place_id += 1
    return folder


@pytest.fixture(scope="module")
def train_dir(tmp_path_factory) -> Path:
    """The recorded set: 3 samples a place (96 panoramas)."""
    return build_training_set(tmp_path_factory.mktemp("golden-train"), 3)


@pytest.fixture(scope="module")
def default_dir(tmp_path_factory) -> Path:
    """The default's shape draws 4 samples a place: 4 of each (128 panoramas)."""
    return build_training_set(tmp_path_factory.mktemp("golden-default"), 4)


def _ocnn_run(model_config, config, data_dir: Path, out: Path) -> list[float]:
    """The losses of training an O-CNN of ``model_config`` with ``config``."""
    from ocnn_cli.models.ocnn import OCNN
    from ocnn_cli.models.training import load_training_set, train

    torch.manual_seed(0)
    model = OCNN(model_config, pretrained=True)
    data = load_training_set(data_dir, model.config.input_size)
    losses: list[float] = []
    train(model, data, config, out.with_suffix(".state.pt"), out.with_suffix(".log.jsonl"),
          on_step=lambda step, loss: losses.append(loss))
    return losses


def ocnn_losses(data_dir: Path, out: Path, iterations: int, lr_factor: float = 1.0
                ) -> list[float]:
    """The default's recipe (ocnn-clcr) as it was until 2026-12-18 (one band, d 64, 2 samples
    a place; near samples are the training set's matter, not the code's)."""
    from ocnn_cli.models.ocnn import LITE0_BASE
    from ocnn_cli.models.training import TrainConfig

    config = TrainConfig(iterations=iterations, lr=3e-4 * lr_factor, rooms_per_batch=4,
                         places_per_room=4, samples_per_place=2, positive_radius=3.0,
                         distance_scale=8.0, seed=0)
    return _ocnn_run(dataclasses.replace(LITE0_BASE, variant="clcr"), config, data_dir, out)


def default_losses(data_dir: Path, out: Path, iterations: int, lr_factor: float = 1.0
                   ) -> list[float]:
    """The shipped default's recipe (`DEFAULT_RECIPE`, read from models/recipes.py: d 160,
    rows 5, 4 samples a place) with fewer steps."""
    from ocnn_cli.models.recipes import DEFAULT_RECIPE, OCNN_RECIPES
    from ocnn_cli.models.training import TrainConfig, ocnn_config

    recipe = OCNN_RECIPES[DEFAULT_RECIPE]
    rooms = 4
    config = TrainConfig(iterations=iterations, lr=recipe.lr * lr_factor, rooms_per_batch=rooms,
                         places_per_room=recipe.batch // (rooms * recipe.samples_per_place),
                         samples_per_place=recipe.samples_per_place,
                         positive_radius=recipe.positive_radius,
                         distance_scale=recipe.distance_scale, seed=recipe.seed)
    size = None if recipe.size is None else tuple(int(v) for v in recipe.size.split("x"))
    model_config = ocnn_config(recipe.backbone, size, recipe.w, recipe.d, recipe.rows,
                               recipe.variant)
    return _ocnn_run(model_config, config, data_dir, out)


def netvlad_losses(data_dir: Path, out: Path, iterations: int, lr_factor: float = 1.0
                   ) -> list[float]:
    """The shipped netvlad's recipe (NetVLADTrainConfig's defaults)."""
    from ocnn_cli.models.netvlad_training import NetVLADTrainConfig, train_netvlad

    torch.manual_seed(0)
    losses: list[float] = []
    config = NetVLADTrainConfig(iterations=iterations)
    config = dataclasses.replace(config, lr=config.lr * lr_factor)
    train_netvlad(data_dir, out, "golden", config, on_step=lambda step, loss: losses.append(loss))
    return losses


def posenet_losses(data_dir: Path, out: Path, iterations: int, lr_factor: float = 1.0
                   ) -> list[float]:
    """The bench's PoseNet recipe (PoseNetConfig's defaults) on four square views a panorama."""
    from ocnn_cli.models.posenet import PoseNetConfig, train_posenet

    config = PoseNetConfig(iterations=iterations)
    config = dataclasses.replace(config, lr=config.lr * lr_factor)
    size = config.nfov_size
    views, positions, yaws = [], [], []
    with (data_dir / "poses.csv").open(newline="") as handle:
        for row in csv.DictReader(handle):
            image = cv2.imread(str(data_dir / row["name"]))[..., ::-1]
            quarter = image.shape[1] // 4
            for k in range(4):
                crop = image[:, k * quarter : (k + 1) * quarter]
                views.append(cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA))
                positions.append((float(row["x"]), float(row["y"])))
                yaws.append((float(row["yaw_deg"]) + 90.0 * k) % 360.0)
    torch.manual_seed(0)
    losses: list[float] = []
    train_posenet(np.stack(views), np.asarray(positions, np.float32),
                  np.asarray(yaws, np.float32), config,
                  on_step=lambda step, loss: losses.append(loss),
                  state_path=out.with_suffix(".state.pt"))
    return losses


# recipe -> (losses function, its training set's fixture)
RECIPES = {"ocnn-clcr": (ocnn_losses, "train_dir"), "ocnn-default": (default_losses, "default_dir"),
           "netvlad": (netvlad_losses, "train_dir"), "posenet": (posenet_losses, "train_dir")}


@pytest.fixture
def one_thread():
    """The golden values were recorded on one thread (another count sums in another order)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _check(recipe: str, iterations: int, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    losses_of, fixture = RECIPES[recipe]
    losses = losses_of(request.getfixturevalue(fixture), tmp_path / recipe, iterations)
    assert len(losses) == iterations
    key = f"{recipe}/{iterations}"
    if RECORD:
        golden = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
        golden[key] = losses
        GOLDEN.write_text(json.dumps(golden, indent=1, sort_keys=True) + "\n")
        pytest.skip(f"recorded {key} in {GOLDEN.name}; rerun without OCNN_RECORD_GOLDEN to compare")
    expected = json.loads(GOLDEN.read_text())[key]
    assert losses == pytest.approx(expected, rel=TOLERANCE[recipe, iterations], abs=0.0)


@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_three_steps_of_each_shipped_recipe_give_the_recorded_losses(recipe, request,
                                                                     tmp_path, one_thread):
    _check(recipe, 3, request, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("recipe", sorted(RECIPES))
def test_fifty_steps_of_each_shipped_recipe_give_the_recorded_losses(recipe, request,
                                                                     tmp_path, one_thread):
    _check(recipe, 50, request, tmp_path)


def test_record_mode_records_and_skips(monkeypatch, tmp_path, request):
    """Recording writes the losses and compares nothing: a run that records cannot pass by
    comparing its losses with themselves."""
    golden = tmp_path / "golden.json"
    monkeypatch.setattr(sys.modules[__name__], "RECORD", True)
    monkeypatch.setattr(sys.modules[__name__], "GOLDEN", golden)
    monkeypatch.setitem(RECIPES, "made-up", (lambda data, out, steps: [1.0, 2.0, 3.0], "tmp_path"))
    with pytest.raises(pytest.skip.Exception, match="recorded made-up/3"):
        _check("made-up", 3, request, tmp_path)
    assert json.loads(golden.read_text()) == {"made-up/3": [1.0, 2.0, 3.0]}
