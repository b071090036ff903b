import csv
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import photo_panorama, write_rgb
from ocnn_cli.models.netvlad import NetVLAD, NetVLADCard, NetVLADConfig, NetVLADModel, triplet_loss
from ocnn_cli.models.netvlad_training import Mining, NetVLADTrainConfig, mine, train_netvlad
from ocnn_cli.models.zoo import CheckpointError, load_model, save_checkpoint
from typer.testing import CliRunner

from ocnn_cli.descriptors import ModelEmbedder, load_embedder

SMALL = NetVLADConfig(clusters=8, input_size=(32, 64), last_stage=3)  # 40-D features


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return NetVLADModel(SMALL, pretrained=False).eval()


def test_output_is_unit_and_k_times_d():
    torch.manual_seed(0)
    layer = NetVLAD(clusters=5, dim=7)
    out = layer(torch.randn(3, 7, 4, 6))
    assert out.shape == (3, 35)
    assert torch.allclose(out.norm(dim=1), torch.ones(3), atol=1e-6)


def test_model_output_shape_and_norm(model):
    out = model(torch.rand(2, 3, 32, 64))
    assert out.shape == (2, 8 * 40) and model.dim == 320
    assert torch.allclose(out.norm(dim=1), torch.ones(2), atol=1e-5)


def test_invariant_to_the_order_of_positions():
    torch.manual_seed(1)
    layer = NetVLAD(clusters=6, dim=5)
    x = torch.randn(2, 5, 3, 4)
    perm = torch.randperm(12)
    shuffled = x.flatten(2)[:, :, perm].view_as(x)
    assert torch.allclose(layer(x), layer(shuffled), atol=1e-6)


def test_kmeans_init_assigns_each_centroid_to_itself():
    rng = np.random.default_rng(0)
    centroids = rng.normal(size=(8, 16)).astype(np.float32)
    centroids /= np.linalg.norm(centroids, axis=1, keepdims=True)
    descriptors = rng.normal(size=(200, 16)).astype(np.float32)
    layer = NetVLAD(clusters=8, dim=16)
    alpha = layer.init_from_clusters(centroids, descriptors)
    unit = descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True)
    dots = np.sort(centroids @ unit.T, axis=0)[::-1]
    assert alpha == pytest.approx(-np.log(0.01) / np.mean(dots[0] - dots[1]), rel=1e-5)
    assert torch.allclose(layer.centroids, torch.from_numpy(centroids))
    weights = layer.assign.weight[:, :, 0, 0]
    assert torch.allclose(weights, alpha * torch.from_numpy(centroids), atol=1e-5)
    # Each centroid, as a 1x1 feature map, is assigned to its own cluster.
    a = layer.soft_assignment(torch.from_numpy(centroids)[:, :, None, None])  # (8, K, 1)
    assert torch.equal(a[:, :, 0].argmax(dim=1), torch.arange(8))


def test_triplet_loss_by_hand():
    q = torch.tensor([[1.0, 0.0]])
    pos = torch.tensor([[0.8, 0.6]])  # d^2 = 0.04 + 0.36 = 0.4
    negs = torch.tensor([[[0.0, 1.0], [0.6, 0.8], [-1.0, 0.0]]])  # d^2 = 2.0, 0.8, 4.0
    # margin 0.5: max(0, 0.9 - 2) + max(0, 0.9 - 0.8) + max(0, 0.9 - 4) = 0.1
    assert float(triplet_loss(q, pos, negs, margin=0.5)) == pytest.approx(0.1, abs=1e-6)
    # Averaged over queries. m = 0.1: query 1 has max(0, 0.5 - 2) + max(0, 0.5 - 0.8) +
    # max(0, 0.5 - 4) = 0; query 2, whose positive and 3 negatives all equal it, 3 x 0.1.
    qs, ps = torch.cat([q, q]), torch.cat([pos, q])
    ns = torch.cat([negs, q.expand(1, 3, 2)])
    assert float(triplet_loss(qs, ps, ns, margin=0.1)) == pytest.approx(0.15, abs=1e-6)


def test_mining_positives_and_negatives():
    scenes = np.array(["a", "a", "a", "a", "b"])
    positions = np.array([[0, 0], [0.5, 0], [2, 0], [5, 0], [0, 0]], np.float32)
    mining = Mining(scenes, positions, positive_radius=1.0, negative_radius=3.0)
    assert mining.positives[0].tolist() == [1] and mining.positives[2].tolist() == []
    assert mining.negatives(0).tolist() == [3, 4]  # 2 m is neither positive nor negative
    cache = F.normalize(torch.randn(5, 4), dim=1).numpy()
    cache[4] = cache[0]  # the other scene's look-alike is the hardest negative
    config = NetVLADTrainConfig(negatives=1, negative_pool=10)
    tuples = mine(cache, mining, np.array([0]), config, np.random.default_rng(0))
    assert tuples.tolist() == [[0, 1, 4]]


def _save(model, path, **kw):
    args = dict(command="ocnn train netvlad --iterations 3", data_fingerprint="abc",
                iterations=3, final_loss=0.5)
    return save_checkpoint(model, path, **{**args, **kw})


def test_checkpoint_round_trip(model, tmp_path):
    card = _save(model, tmp_path / "nv")
    images = torch.rand(2, 3, 32, 64)
    loaded, loaded_card = load_model(tmp_path / "nv.safetensors")
    with torch.no_grad():
        assert torch.equal(loaded(images), model(images))
    assert loaded_card == card and loaded_card.config == SMALL
    data = json.loads((tmp_path / "nv.json").read_text())
    assert data["format"] == NetVLADCard.FORMAT and data["sha256"] == card.sha256
    for key in ("clusters", "input_size", "command", "data_fingerprint", "date", "dtype"):
        assert key in data
    assert isinstance(loaded, NetVLADModel) and isinstance(loaded_card, NetVLADCard)
    _save(model, tmp_path / "half", fp16=True)
    half, half_card = load_model(tmp_path / "half.safetensors")
    assert half_card.dtype == "float16"
    with torch.no_grad():
        assert torch.allclose(half(images), model(images), atol=2e-2)


def test_tampered_or_missing_weights_are_refused(model, tmp_path):
    _save(model, tmp_path / "nv")
    weights = tmp_path / "nv.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[-1] ^= 0xFF
    weights.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match="nv.safetensors.*sha256"):
        load_model(weights)
    weights.unlink()
    with pytest.raises(CheckpointError, match="weights file missing"):
        load_model(weights)
    with pytest.raises(CheckpointError, match="card missing"):
        load_model(tmp_path / "absent.safetensors")


def test_load_embedder_on_a_netvlad_checkpoint(model, tmp_path):
    _save(model, tmp_path / "nv")
    images = [photo_panorama(i, (64, 128)) for i in range(3)]
    found = {}
    for backend in ("onnx", "torch"):
        embedder = load_embedder(str(tmp_path / "nv.safetensors"), backend=backend)
        assert isinstance(embedder, ModelEmbedder)
        assert (embedder.w, embedder.d, embedder.roll, embedder.calibration) == (
            1, 320, False, None)
        found[backend] = z = embedder.embed(images)
        assert z.shape == (3, 1, 320) and z.dtype == np.float32
        assert np.allclose(np.linalg.norm(z.reshape(3, -1), axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(found["onnx"], found["torch"], atol=1e-5)


def _tiny_training_set(folder):
    folder.mkdir()
    with (folder / "poses.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "scene", "room", "x", "y", "yaw_deg", "stage", "place", "role"])
        for i in range(12):
            scene = "s0" if i < 8 else "s1"
            name = f"p{i}.png"
            write_rgb(folder / name, photo_panorama(i, (32, 64)))
            x = 0.3 * (i % 2) + 4.0 * (i // 2 % 4)  # pairs 0.3 m apart, pairs 4 m apart
            writer.writerow([name, scene, "0", x, 0.0, 0.0, "train", i // 2, "near"])
    return folder


def test_training_runs_resumes_and_the_cli_records_its_command(tmp_path, monkeypatch):
    import ocnn_cli.models.netvlad_training as nt

    from ocnn_cli.commands.train_netvlad import netvlad

    data = _tiny_training_set(tmp_path / "train")
    config = NetVLADTrainConfig(iterations=2, queries_per_batch=2, negatives=2, clusters=4,
                                kmeans_images=6, kmeans_per_image=32, cache_every=2)
    small = NetVLADConfig(clusters=4, input_size=(32, 64), last_stage=3)
    card = train_netvlad(data, tmp_path / "nv", "cmd", config, model_config=small,
                         pretrained=False)
    assert card.iterations == 2 and np.isfinite(card.final_loss)
    assert card.training["positive_radius"] == 1.0 and card.training["margin"] == 0.1
    assert (tmp_path / "nv.state.pt").exists()
    # Asked for one more step, the same call resumes from the state at step 2.
    config.iterations = 3
    card = train_netvlad(data, tmp_path / "nv", "cmd", config, model_config=small,
                         pretrained=False)
    lines = [json.loads(x) for x in (tmp_path / "nv.log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "loss" in x] == [1, 2, 3]
    assert [x["step"] for x in lines if x.get("event") == "cache"] == [0, 2]
    assert load_embedder(str(tmp_path / "nv")).embed(np.zeros((1, 32, 64, 3), np.uint8)).shape \
        == (1, 1, 4 * 40)
    # The CLI builds the full command and hands it over (training itself stubbed out).
    seen = {}
    monkeypatch.setattr("ocnn_cli.commands.train_netvlad.train_netvlad",
                        lambda *a, **kw: seen.update(kw) or card)
    import typer

    app = typer.Typer()
    app.command()(netvlad)
    result = CliRunner().invoke(app, ["--data", str(data), "--out", "x", "-q"])
    assert result.exit_code == 0, result.output
    assert seen["command"].startswith("ocnn train netvlad --data ")
    assert "--queries-per-batch 4" in seen["command"] and "--clusters 64" in seen["command"]
    assert nt.NetVLADTrainConfig().iterations == seen["config"].iterations
    result = CliRunner().invoke(app, ["--data", str(tmp_path), "--out", "x"])
    assert result.exit_code == 2 and "no poses.csv" in result.output
