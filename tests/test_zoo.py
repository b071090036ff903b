import json

import pytest
import torch
from ocnn_cli.models import zoo
from ocnn_cli.models.ocnn import build_model
from ocnn_cli.models.zoo import CheckpointError, list_models, load_card, load_model, save_checkpoint
from safetensors.torch import load_file, save_file

CALIBRATION = {"feature": [0.1, 0.4, 0.9], "metres": [0.2, 1.0, 3.0]}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model("clcr", input_size=(32, 160), last_stage=4, output_stride=8).eval()


@pytest.fixture(scope="module")
def images():
    torch.manual_seed(1)
    return torch.rand(2, 3, 32, 160)


def _save(model, path, **kw):
    args = dict(
        command="ocnn train --variant clcr --iterations 3",
        data_fingerprint="abc123",
        iterations=3,
        final_loss=0.5,
        calibration=CALIBRATION,
    )
    return save_checkpoint(model, path, **{**args, **kw})


def test_saved_then_loaded_gives_identical_descriptors(model, images, tmp_path):
    card = _save(model, tmp_path / "ocnn-test")
    loaded, loaded_card = load_model(tmp_path / "ocnn-test.safetensors")
    with torch.no_grad():
        assert torch.equal(loaded(images), model(images))
    assert loaded_card == card and loaded_card.config == model.config
    data = json.loads((tmp_path / "ocnn-test.json").read_text())
    assert data["switches"] == {"loss": "continuous", "padding": "circular", "roll": True}
    assert data["command"].startswith("ocnn train") and data["sha256"] == card.sha256
    for key in ("variant", "backbone", "input_size", "w", "d", "width", "data_fingerprint"):
        assert key in data
    assert data["iterations"] == 3 and data["date"] and data["code_version"]


def test_fp16_checkpoint_is_close_and_half_the_size(model, images, tmp_path):
    _save(model, tmp_path / "full")
    _save(model, tmp_path / "half", fp16=True)
    full, half = tmp_path / "full.safetensors", tmp_path / "half.safetensors"
    assert half.stat().st_size < 0.6 * full.stat().st_size
    loaded, card = load_model(half)
    assert card.dtype == "float16"
    with torch.no_grad():
        assert torch.allclose(loaded(images), model(images), atol=2e-2)


def test_load_by_name_from_the_weights_folder(model, tmp_path, monkeypatch):
    monkeypatch.setattr(zoo, "WEIGHTS_DIR", tmp_path)
    _save(model, tmp_path / "ocnn-clcr")
    assert list_models() == ["ocnn-clcr"]
    loaded, card = load_model("ocnn-clcr")
    assert card.config.variant == "clcr"
    with pytest.raises(CheckpointError, match="no shipped model 'ocnn-nope'"):
        load_model("ocnn-nope")


def test_tampered_weights_are_refused(model, tmp_path):
    _save(model, tmp_path / "m")
    weights = tmp_path / "m.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-10] ^= 0xFF
    weights.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"m\.safetensors: sha256"):
        load_model(weights)


def _rewrite(weights, tensors):
    """Replace the weights and re-sign the card, so that only the mismatch remains."""
    save_file(tensors, str(weights))
    card_path = weights.with_suffix(".json")
    data = json.loads(card_path.read_text())
    data["sha256"] = zoo.sha256_of(weights)
    card_path.write_text(json.dumps(data))


def test_extra_or_missing_tensors_are_refused(model, tmp_path):
    _save(model, tmp_path / "m")
    weights = tmp_path / "m.safetensors"
    tensors = load_file(str(weights))
    _rewrite(weights, {**tensors, "stowaway": torch.zeros(3)})
    with pytest.raises(CheckpointError, match="unexpected.*stowaway"):
        load_model(weights)
    del tensors["project.bias"]
    _rewrite(weights, tensors)
    with pytest.raises(CheckpointError, match="missing.*project.bias"):
        load_model(weights)


def test_card_that_does_not_match_the_weights_is_refused(model, tmp_path):
    _save(model, tmp_path / "m")
    card_path = tmp_path / "m.json"
    data = json.loads(card_path.read_text())
    card_path.write_text(json.dumps({**data, "d": 32}))
    with pytest.raises(CheckpointError, match=r"m\.safetensors: .*shape.*project"):
        load_model(tmp_path / "m.safetensors")
    card_path.write_text(json.dumps({**data, "variant": "cl"}))  # switches say clcr
    with pytest.raises(CheckpointError, match=r"m\.json: bad model card"):
        load_model(tmp_path / "m.json")
    card_path.unlink()
    with pytest.raises(CheckpointError, match=r"m\.json: model card missing"):
        load_model(tmp_path / "m.safetensors")


def test_calibration_maps_feature_distance_to_metres(model, tmp_path):
    from ocnn_cli.descriptors import load_embedder

    _save(model, tmp_path / "m")
    assert load_card(tmp_path / "m.safetensors").calibration == CALIBRATION
    embedder = load_embedder(str(tmp_path / "m.safetensors"))
    assert [embedder.metres(d) for d in (0.0, 0.25, 0.9, 2.0)] == pytest.approx([0.2, 0.6, 3, 3])
    with pytest.raises(ValueError, match="non-decreasing"):
        _save(model, tmp_path / "bad", calibration={"feature": [0.1, 0.2], "metres": [1.0, 0.5]})


def test_every_listed_model_loads_as_its_cards_kind():
    """list_models and load_model agree: every shipped name loads, each as its format's kind."""
    from ocnn_cli.models.netvlad import NetVLADCard, NetVLADModel
    from ocnn_cli.models.ocnn import OCNN, OCNNCard

    names = list_models()
    assert "ocnn-clcr" in names and "netvlad" in names
    for name in names:
        model, card = load_model(name)
        assert card.sha256 == zoo.sha256_of(zoo.WEIGHTS_DIR / f"{name}.safetensors")
        kind = {OCNNCard: OCNN, NetVLADCard: NetVLADModel}[type(card)]
        assert isinstance(model, kind) and not model.training


def test_a_card_of_unknown_format_is_neither_listed_nor_loaded(model, tmp_path):
    _save(model, tmp_path / "m")
    _save(model, tmp_path / "other")
    card_path = tmp_path / "other.json"
    card_path.write_text(json.dumps({**json.loads(card_path.read_text()), "format": "x/1"}))
    assert list_models(tmp_path) == ["m"]
    with pytest.raises(CheckpointError, match="unknown card format 'x/1'"):
        load_model(tmp_path / "other")


def test_load_embedder_refuses_a_checkpoint_that_is_not_an_embedder(tmp_path):
    from ocnn_cli.models.posenet import PoseNet, PoseNetConfig

    from ocnn_cli.descriptors import load_embedder

    config = PoseNetConfig(nfov_size=32, last_stage=2, output_stride=8, frozen_stages=0)
    save_checkpoint(PoseNet(config, pretrained=False), tmp_path / "pn", command="x")
    with pytest.raises(CheckpointError, match="ocnn-posenet-card/1 checkpoint is not an embedder"):
        load_embedder(str(tmp_path / "pn"))


def test_a_saved_embedder_ships_its_exported_network(model, images, tmp_path):
    """What `ocnn train` writes at the end: the graph beside the weights, its sha256 in the
    card, giving the network's descriptors in the runtime."""
    from ocnn_cli.models.runtime import OnnxNetwork
    from ocnn_cli.models.zoo import graph_path, sha256_of

    card = _save(model, tmp_path / "m")
    graph = graph_path(tmp_path / "m.safetensors")
    assert card.onnx_sha256 == sha256_of(graph)
    assert json.loads((tmp_path / "m.json").read_text())["onnx_sha256"] == card.onnx_sha256
    got, fine = OnnxNetwork(graph, threads=1)(images.numpy())
    with torch.no_grad():
        z, expected_fine = model.forward_with_fine(images)
        assert abs(got - model(images).numpy()).max() < 1e-5
        assert abs(got - z.numpy()).max() < 1e-5
        assert abs(fine - expected_fine.numpy()).max() < 1e-5
