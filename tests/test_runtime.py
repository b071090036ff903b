"""The exported networks (ONNX Runtime) against the checkpoints' own (torch)."""

import json
import shutil
import sys

import numpy as np
import pytest
from conftest import photo_panorama
from ocnn_cli.models.zoo import (
    WEIGHTS_DIR,
    CheckpointError,
    graph_path,
    list_models,
    load_card,
    sha256_of,
)
from typer.testing import CliRunner

from ocnn_cli.descriptors import load_embedder

EMBEDDERS = [name for name in list_models() if load_card(name).EXPORTED]


@pytest.fixture(scope="module")
def panoramas():
    """Shipped photographs as panoramas, and rendered rooms of an evaluation scene."""
    from ocnn_cli.lab.world.render import render_panoramas
    from ocnn_cli.lab.world.scenes import load_scene

    scene = load_scene("home-11")
    xy = scene.sample_free(np.random.default_rng(5), 3)
    rendered = render_panoramas(scene, np.c_[xy, [0.0, 90.0, 200.0]], (96, 192))
    return [photo_panorama(i, (240, 480)) for i in range(3)] + list(rendered)


def test_every_shipped_embedder_ships_its_graph():
    assert {"ocnn-clcr", "netvlad", "ocnn-l", "ocnn-clcr-googlenet"} <= set(EMBEDDERS)
    for name in EMBEDDERS:
        card = load_card(name)
        assert sha256_of(graph_path(WEIGHTS_DIR / f"{name}.safetensors")) == card.onnx_sha256


@pytest.mark.parametrize("name", EMBEDDERS)
def test_runtime_gives_the_torch_descriptors(name, panoramas):
    runtime, torch_path = load_embedder(name), load_embedder(name, backend="torch")
    (got, got_fine), (expected, expected_fine) = (runtime.embed_with_fine(panoramas),
                                                  torch_path.embed_with_fine(panoramas))
    assert got.shape == expected.shape == (len(panoramas), runtime.w, runtime.d)
    assert np.abs(got - expected).max() < 1e-4
    # The fine maps that the re-rank compares, the graph's second output, likewise.
    assert runtime.fine_shape == torch_path.fine_shape
    assert got_fine.shape == expected_fine.shape == (len(panoramas), *runtime.fine_shape)
    assert np.abs(got_fine - expected_fine).max() < 1e-4
    # Not the same by accident: the panoramas' descriptors differ from one another.
    assert np.abs(expected[0] - expected[1]).max() > 1e-2
    assert np.abs(expected_fine[0] - expected_fine[1]).max() > 1e-2


def _copy(name, folder):
    for suffix in (".safetensors", ".json", ".onnx"):
        shutil.copy(WEIGHTS_DIR / f"{name}{suffix}", folder / f"m{suffix}")
    return folder / "m.safetensors"


def test_a_changed_or_missing_graph_is_refused(tmp_path):
    weights = _copy("ocnn-clcr", tmp_path)
    graph = graph_path(weights)
    blob = bytearray(graph.read_bytes())
    blob[-5] ^= 0xFF
    graph.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match=r"m\.onnx: sha256"):
        load_embedder(str(weights))
    graph.unlink()
    with pytest.raises(CheckpointError, match=r"m\.onnx: exported network missing"):
        load_embedder(str(weights))
    card = json.loads(weights.with_suffix(".json").read_text())
    del card["onnx_sha256"]  # a checkpoint from before the export
    weights.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(CheckpointError, match="no exported network.*ocnn train export"):
        load_embedder(str(weights))


def test_train_export_re_exports_a_checkpoint(tmp_path, monkeypatch):
    from ocnn_cli.cli import app

    weights = _copy("netvlad", tmp_path)
    graph_path(weights).unlink()
    card = json.loads(weights.with_suffix(".json").read_text())
    del card["onnx_sha256"]
    weights.with_suffix(".json").write_text(json.dumps(card))
    before = sha256_of(weights)
    result = CliRunner().invoke(app, ["train", "export", str(weights)])
    assert result.exit_code == 0, result.output
    assert "exported" in result.output and graph_path(weights).exists()
    assert sha256_of(weights) == before  # the weights are not touched
    embedder = load_embedder(str(weights))
    reference = load_embedder("netvlad")
    image = [photo_panorama(1, (80, 160))]
    np.testing.assert_allclose(embedder.embed(image), reference.embed(image), atol=1e-6)


def test_train_export_refuses_what_is_not_a_checkpoint(tmp_path):
    from ocnn_cli.cli import app

    result = CliRunner().invoke(app, ["train", "export", str(tmp_path / "absent.safetensors")])
    assert result.exit_code == 2 and "card missing" in result.output


def test_torch_backend_is_refused_without_torch(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch raises ImportError
    with pytest.raises(CheckpointError, match=r"needs PyTorch.*ocnn\[train\]"):
        load_embedder("ocnn-clcr", backend="torch")


def test_backend_option_queries_a_map_built_by_the_runtime(pano_dir, tmp_path, monkeypatch):
    from ocnn_cli.cli import app

    monkeypatch.setenv("OCNN_BACKEND", "onnx")  # restored afterwards: the option sets it
    map_args = ["--map", str(tmp_path / "map")]
    runner = CliRunner()
    assert runner.invoke(app, ["map", "build", str(pano_dir), *map_args]).exit_code == 0
    answers = {}
    for backend in ("onnx", "torch"):
        done = runner.invoke(app, ["--backend", backend, "query", str(pano_dir / "p5.png"),
                                   "--json", *map_args])
        assert done.exit_code == 0, done.output
        answers[backend] = json.loads(done.stdout)
    assert answers["onnx"]["exemplar"] == answers["torch"]["exemplar"] == "p5.png"
    assert abs(answers["onnx"]["top"][1]["feature_distance"]
               - answers["torch"]["top"][1]["feature_distance"]) < 1e-5
    bad = runner.invoke(app, ["--backend", "tensorflow", "map", "info", *map_args])
    assert bad.exit_code == 2 and "--backend" in bad.output
