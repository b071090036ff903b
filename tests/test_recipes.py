"""Named recipes: every shipped card names one, with the settings the card records; the CLI's
defaults are the default recipe's; the smoke runs a new user tried end without a traceback."""

from __future__ import annotations

import csv
import dataclasses
import shlex

import numpy as np
import pytest
from conftest import photo_panorama, write_rgb
from ocnn_cli.models.netvlad import NetVLADCard
from ocnn_cli.models.ocnn import OCNNCard
from ocnn_cli.models.recipes import DEFAULT_RECIPE, OCNN_RECIPES, RECIPES, TRAINING_SETS, OCNNRecipe
from ocnn_cli.models.training import BASE_CONFIGS, ocnn_config
from ocnn_cli.models.zoo import list_models, load_card
from typer.testing import CliRunner

from ocnn_cli.cli import app
from ocnn_cli.commands.common import parse_size

# `ocnn train`'s --positive-radius default when the ablation checkpoints were trained (their
# commands leave it out); their cards are older than recipes.
OLD_POSITIVE_RADIUS = 1.0
# Cards older than --samples-per-place were trained with 2 samples a place.
OLD_SAMPLES_PER_PLACE = 2
TYPES = {"iterations": int, "batch": int, "samples_per_place": int, "w": int, "d": int, "rows": int,
         "seed": int, "lr": float, "distance_scale": float, "positive_radius": float}


def _options(command: str) -> dict[str, str]:
    words = shlex.split(command)
    return {w[2:].replace("-", "_"): v for w, v in zip(words, words[1:]) if w.startswith("--")}


@pytest.mark.parametrize("name", list_models())
def test_every_shipped_card_names_a_recipe_with_its_settings(name):
    card = load_card(name)
    assert card.recipe in RECIPES, f"{name}: recipe {card.recipe!r}"
    recipe = RECIPES[card.recipe]
    options = _options(card.command)
    assert options["data"] == recipe.data
    if isinstance(card, NetVLADCard):
        trained = {k: v for k, v in card.training.items()
                   if k in {f.name for f in dataclasses.fields(recipe.config)}}
        assert trained == {k: v for k, v in dataclasses.asdict(recipe.config).items()
                           if k != "checkpoint_every_s"}
        assert card.iterations == recipe.config.iterations
        return
    assert isinstance(card, OCNNCard) and isinstance(recipe, OCNNRecipe)
    recorded = {"size": None, "w": None, "d": None, "rows": 1,
                "positive_radius": OLD_POSITIVE_RADIUS,
                "samples_per_place": OLD_SAMPLES_PER_PLACE,
                **{k: TYPES.get(k, str)(v) for k, v in options.items() if k in recipe.settings()}}
    assert recorded == recipe.settings()
    assert card.iterations == recipe.iterations
    size = parse_size(recipe.size) if recipe.size else None
    assert card.config == ocnn_config(recipe.backbone, size, recipe.w, recipe.d, recipe.rows,
                                      recipe.variant)


def test_every_recipe_names_a_training_set_with_its_command():
    for recipe in RECIPES.values():
        command = shlex.split(TRAINING_SETS[recipe.data])
        assert command[:4] == ["ocnn", "world", "generate", recipe.data], recipe.name
        # the default and NetVLAD were retrained without the validation scenes; the older
        # checkpoints predate their hold-out
        split = "train" if recipe.name in {"ocnn-clcr", "netvlad"} else "train-before-holdout"
        assert command[command.index("--split") + 1] == split, recipe.name
    for data, command in TRAINING_SETS.items():  # and a held-out set never renders them
        split = shlex.split(command)[shlex.split(command).index("--split") + 1]
        assert (split == "train") == ("train10" in data), data


def test_recipe_names_are_the_shipped_checkpoints():
    assert set(RECIPES) == set(list_models())
    assert OCNN_RECIPES[DEFAULT_RECIPE].settings() == {
        "variant": "clcr", "backbone": "efficientnet-lite0", "size": None, "w": None, "d": 160,
        "rows": 5, "iterations": 1500, "batch": 32, "samples_per_place": 4, "lr": 3e-4,
        "distance_scale": 8.0, "positive_radius": 3.0, "seed": 0,
    }


def _fake_training(monkeypatch):
    seen = {}

    def fake(variant, data, out, **kw):
        seen.update(kw, variant=variant, data=data)
        return OCNNCard(config=BASE_CONFIGS["efficientnet-lite0"], iterations=1, final_loss=1.0)

    monkeypatch.setattr("ocnn_cli.commands.train.train_ocnn", fake)
    return seen


def test_cli_defaults_are_the_default_recipe(tmp_path, monkeypatch):
    seen = _fake_training(monkeypatch)
    (tmp_path / "poses.csv").write_text("name\n")
    runner = CliRunner()
    result = runner.invoke(app, ["train", "--data", str(tmp_path), "--out", "x", "-q"])
    assert result.exit_code == 0, result.output
    config = seen["config"]
    assert (config.iterations, config.lr, config.distance_scale, config.positive_radius,
            config.seed) == (1500, 3e-4, 8.0, 3.0, 0)
    assert (config.rooms_per_batch, config.places_per_room, config.samples_per_place) == (4, 2, 4)
    assert seen["variant"] == "clcr"
    assert seen["model_config"] == ocnn_config("efficientnet-lite0", None, None, 160, 5)
    assert seen["recipe"] == "ocnn-clcr"
    assert seen["command"].startswith("ocnn train --recipe ocnn-clcr --variant clcr ")
    assert "--positive-radius 3.0" in seen["command"] and "--iterations 1500" in seen["command"]
    # a changed setting makes it a custom run: the card names no recipe
    result = runner.invoke(app, ["train", "--recipe", "ocnn-cl", "--positive-radius", "1.5",
                                 "--data", str(tmp_path), "--out", "x", "-q"])
    assert result.exit_code == 0, result.output
    assert seen["config"].positive_radius == 1.5 and seen["variant"] == "cl"
    assert seen["recipe"] == ""
    assert seen["config"].iterations == 600  # the rest is still ocnn-cl's
    result = runner.invoke(app, ["train", "--samples-per-place", "2", "--data", str(tmp_path),
                                 "--out", "x", "-q"])
    assert result.exit_code == 0, result.output
    config = seen["config"]
    assert (config.rooms_per_batch, config.places_per_room, config.samples_per_place) == (4, 4, 2)
    assert "--samples-per-place 2" in seen["command"] and seen["recipe"] == ""
    result = runner.invoke(app, ["train", "--samples-per-place", "3", "--data", str(tmp_path),
                                 "--out", "x", "-q"])
    assert result.exit_code == 2 and "--batch 32: must be a multiple of 12" in result.stderr
    result = runner.invoke(app, ["train", "--size", "128x256", "--w", "16", "--d", "96",
                                 "--rows", "1", "--data", str(tmp_path), "--out", "x", "-q"])
    assert result.exit_code == 0, result.output
    assert seen["model_config"].input_size == (128, 256)
    assert (seen["model_config"].w, seen["model_config"].d) == (16, 96)
    result = runner.invoke(app, ["train", "--rows", "1", "--d", "64", "--data", str(tmp_path),
                                 "--out", "x", "-q"])
    assert result.exit_code == 0 and seen["model_config"].rows == 1, result.output
    result = runner.invoke(app, ["train", "--rows", "3", "--data", str(tmp_path), "--out", "x"])
    assert result.exit_code == 2 and "rows 3: must divide d = 160" in result.stderr
    result = runner.invoke(app, ["train", "--size", "128x256", "--data", str(tmp_path),
                                 "--out", "x", "-q"])  # w = 20: 256 is not a multiple of 160
    assert result.exit_code == 2 and "multiple of w x stride = 160" in result.stderr
    # another seed keeps the recipe (the seed study's runs); the card records the seed
    result = runner.invoke(app, ["train", "--seed", "2", "--data", str(tmp_path), "--out", "x",
                                 "-q"])
    assert result.exit_code == 0, result.output
    assert seen["config"].seed == 2 and seen["recipe"] == "ocnn-clcr"
    assert "--seed 2" in seen["command"]
    # without --data the recipe's training set is used, and named when it is missing
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["train", "--out", "x"])
    assert result.exit_code == 2 and "data/train10-128x256-n0.1: no poses.csv" in result.stderr
    result = runner.invoke(app, ["train", "--recipe", "nope", "--out", "x"])
    assert result.exit_code == 2 and "--recipe 'nope'" in result.stderr


def test_netvlad_recipe_takes_a_seed_and_nothing_else(tmp_path, monkeypatch):
    seen = {}

    def fake(data, out, **kw):
        seen.update(kw, data=data)
        return NetVLADCard(config=None, iterations=1, final_loss=1.0)

    monkeypatch.setattr("ocnn_cli.commands.train_netvlad.train_netvlad", fake)
    (tmp_path / "poses.csv").write_text("name\n")
    runner = CliRunner()
    result = runner.invoke(app, ["train", "--recipe", "netvlad", "--seed", "1", "--data",
                                 str(tmp_path), "--out", "x", "-q"])
    assert result.exit_code == 0, result.output
    assert seen["config"] == dataclasses.replace(RECIPES["netvlad"].config, seed=1)
    assert seen["recipe"] == "netvlad"
    assert seen["command"] == f"ocnn train --recipe netvlad --seed 1 --data {tmp_path} --out x"
    result = runner.invoke(app, ["train", "--recipe", "netvlad", "--iterations", "9", "--data",
                                 str(tmp_path), "--out", "x"])
    assert result.exit_code == 2 and "--iterations is an O-CNN setting" in result.stderr
    # the baseline's own command: a changed budget is a custom run, a seed is not
    result = runner.invoke(app, ["train", "netvlad", "--iterations", "9", "--data",
                                 str(tmp_path), "--out", "x", "-q"])
    assert result.exit_code == 0 and seen["recipe"] == "", result.output


def _one_place_a_room(folder):
    folder.mkdir()
    with (folder / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "scene", "room", "x", "y", "yaw_deg", "place"])
        for i in range(6):  # 3 rooms, one place each, 2 samples a place
            write_rgb(folder / f"p{i}.png", photo_panorama(i, (80, 160)))
            writer.writerow([f"p{i}.png", "s", i // 2, 0.1 * i, 0.0, 0.0, i // 2])
    return folder


def test_one_place_a_room_is_a_one_line_error_naming_the_flag(tmp_path, monkeypatch):
    from ocnn_cli.models.ocnn import build_model

    tiny = build_model("clcr", input_size=(80, 160), d=16, last_stage=3, output_stride=8,
                       pretrained=False).config
    monkeypatch.setitem(BASE_CONFIGS, "efficientnet-lite0", tiny)
    data = _one_place_a_room(tmp_path / "train")
    result = CliRunner().invoke(app, ["train", "--data", str(data), "--out",
                                      str(tmp_path / "m"), "--iterations", "2", "-q"])
    assert result.exit_code == 2
    assert "Traceback" not in result.output and len(result.stderr.strip().splitlines()) == 1
    assert "two rooms with two places each" in result.stderr and "--places 2" in result.stderr


@pytest.mark.parametrize("iterations", [1, 2, 3, 20, 21, 40])
def test_short_runs_have_a_schedule(iterations):
    """A 20-step smoke run used to end in ZeroDivisionError inside OneCycleLR."""
    import torch
    from ocnn_cli.models.training import one_cycle_warmup

    weight = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.AdamW([weight], lr=3e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=3e-4, total_steps=iterations, pct_start=one_cycle_warmup(iterations))
    rates = []
    for _ in range(iterations):
        optimizer.step()
        schedule.step()
        rates.append(schedule.get_last_lr()[0])
    assert np.all(np.isfinite(rates)) and max(rates) <= 3e-4 + 1e-12
    assert one_cycle_warmup(1500) == one_cycle_warmup(50) == 0.05  # shipped runs: unchanged

