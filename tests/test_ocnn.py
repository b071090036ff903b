import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from ocnn_cli.models.efficientnet import EfficientNetLite0, pretrained_state_dict
from ocnn_cli.models.losses import continuous_lifted_loss
from ocnn_cli.models.ocnn import (
    CONFIGS,
    LITE0_BASE,
    OCNN,
    VARIANTS,
    build_model,
    roll_branches,
)

# Tiny but real: Lite0 to stage 4 at stride 8, 32 x 160 input -> 4 x 20 map.
TINY = dict(input_size=(32, 160), last_stage=4, output_stride=8)


@pytest.fixture(scope="module")
def images():
    torch.manual_seed(0)
    return torch.rand(2, 3, 32, 160)


def _unit(rng, n, w=20, d=8):
    z = rng.normal(size=(n, w, d)).astype(np.float32)
    return z / np.linalg.norm(z.reshape(n, -1), axis=1)[:, None, None]


@pytest.mark.parametrize("columns", [1, 3])
def test_circular_network_is_exactly_roll_equivariant(images, columns):
    model = build_model("clcr", **TINY).eval()
    step = images.shape[-1] // model.w
    with torch.no_grad():
        z = model(images)
        turned = model(torch.roll(images, -columns * step, dims=3))
    assert torch.allclose(turned, torch.roll(z, -columns, dims=1), atol=1e-5)
    assert (turned - z).abs().max() > 1e-2  # the test can tell


def test_height_bands_keep_the_vertical_layout_and_the_roll(images):
    """rows = 2 on a 4-row map: each column's first d / 2 channels project the top two rows'
    mean, the rest the bottom two (a hand computation); a roll still rolls z."""
    torch.manual_seed(0)
    model = OCNN(dataclasses.replace(LITE0_BASE, input_size=(32, 160), d=16, rows=2)).eval()
    with torch.no_grad():
        z = model(images)
        features = model.backbone((images - model.mean) / model.std)  # (2, C, 4, 20)
        top, bottom = features[:, :, :2].mean(dim=2), features[:, :, 2:].mean(dim=2)
        hand = torch.cat([model.project(top.transpose(1, 2)),
                          model.project(bottom.transpose(1, 2))], dim=2)
        hand = F.normalize(hand.flatten(1), dim=1).view_as(hand)
        turned = model(torch.roll(images, -2 * 8, dims=3))
        # a batch in another memory layout (the map build's batches can be): the same z
        strided = model(images.contiguous(memory_format=torch.channels_last))
    assert z.shape == (2, 20, 16) and torch.allclose(z, hand, atol=1e-6)
    assert torch.allclose(strided, z, atol=1e-6)
    assert torch.allclose(turned, torch.roll(z, -2, dims=1), atol=1e-5)
    assert (turned - z).abs().max() > 1e-2
    with pytest.raises(ValueError, match="rows 3"):
        OCNN(dataclasses.replace(LITE0_BASE, input_size=(32, 160), d=16, rows=3))


def test_zero_padded_network_is_not_required_to_be(images):
    model = build_model("cl", **TINY).eval()
    with torch.no_grad():
        z = model(images)
        turned = model(torch.roll(images, -8, dims=3))
    assert (turned - torch.roll(z, -1, dims=1)).abs().max() > 1e-4


def test_googlenet_circular_is_roll_equivariant_too():
    torch.manual_seed(0)
    model = build_model("lcr", "googlenet", input_size=(64, 640), width=0.125).train()
    x = torch.rand(2, 3, 64, 640)
    z, turned = model(x), model(torch.roll(x, -32, dims=3))  # batch-norm statistics too
    assert torch.allclose(turned, torch.roll(z, -1, dims=1), atol=1e-5)


def test_descriptor_shape_and_norm(images):
    model = build_model("lc", d=16, **TINY).eval()
    with torch.no_grad():
        z = model(images)
    assert z.shape == (2, 20, 16)
    assert torch.allclose(z.flatten(1).norm(dim=1), torch.ones(2))


def test_variants_and_configs():
    assert set(VARIANTS) == {"l", "lc", "lcr", "cl", "clc", "clr", "clcr"}
    assert VARIANTS["clcr"].loss == "continuous" and VARIANTS["clcr"].roll
    assert VARIANTS["clr"].padding == "zero" and VARIANTS["lc"].padding == "circular"
    assert not VARIANTS["l"].roll and VARIANTS["l"].loss == "lifted"
    model = build_model("cl", pretrained=False, **TINY)
    assert model.switches == VARIANTS["cl"] and model.config.variant == "cl"
    for config in CONFIGS.values():  # each has exact column groups (else OCNN refuses)
        assert OCNN(config, pretrained=False).config == config
    assert LITE0_BASE.input_size[1] == 2 * LITE0_BASE.input_size[0]


def test_bad_sizes_and_names_are_refused():
    with pytest.raises(ValueError, match="multiple"):
        build_model("clcr", input_size=(32, 150), last_stage=5, output_stride=8)
    with pytest.raises(ValueError, match="variant"):
        build_model("xyz", pretrained=False, **TINY)
    with pytest.raises(ValueError, match="backbone"):
        build_model("cl", backbone="resnet")
    model = build_model("cl", pretrained=False, **TINY)
    with pytest.raises(ValueError, match="input"):
        model(torch.rand(1, 3, 40, 160))


def test_frozen_stages_stay_fixed_in_training(images):
    model = build_model("clcr", frozen_stages=2, **TINY).train()
    frozen = model.backbone._blocks[2]
    assert not frozen._bn1.training and model.backbone._blocks[3]._bn1.training
    before = frozen._depthwise_conv.weight.clone()
    optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    z = model(images)
    loss = continuous_lifted_loss(
        z, torch.tensor([0, 0]), torch.tensor([[0.0, 0], [0.5, 0]]), torch.tensor([0.0, 90])
    )
    loss.backward()
    optimizer.step()
    assert torch.equal(frozen._depthwise_conv.weight, before)
    assert model.backbone._blocks[3]._project_conv.weight.grad is not None


def test_a_few_steps_lower_the_loss():
    torch.manual_seed(0)
    model = build_model("clcr", **TINY).train()
    images = torch.rand(8, 3, 32, 160)
    rooms = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])
    positions = torch.tensor([[0, 0], [0.3, 0], [2, 0], [2.2, 0]] * 2, dtype=torch.float32)
    yaws = torch.arange(8, dtype=torch.float32) * 45
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(6):
        loss = continuous_lifted_loss(model(images), rooms, positions, yaws)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]


def test_pretrained_lite0_loads_every_key_and_classifies():
    from matplotlib import cbook
    from PIL import Image

    net = EfficientNetLite0("zero", head=True).eval()  # unmodified: TF "same" zero padding
    assert net.load_pretrained() == ["_fc.bias", "_fc.weight"]  # all else loaded
    source = pretrained_state_dict()
    assert set(net.state_dict()) | {"_fc.bias", "_fc.weight"} == set(source)
    with Image.open(cbook.get_sample_data("grace_hopper.jpg")) as img:
        pixels = np.asarray(img.convert("RGB").resize((224, 224), Image.BILINEAR))
    x = torch.from_numpy(pixels.copy()).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        features = net(
            (x - torch.tensor(net.mean)[:, None, None]) / torch.tensor(net.std)[:, None, None]
        )
        logits = features.mean((2, 3)) @ source["_fc.weight"].T + source["_fc.bias"]
    assert logits.argmax().item() == 652  # ImageNet "military uniform"


def test_roll_branches_follow_the_convention():
    z = torch.arange(20 * 2, dtype=torch.float32).view(1, 20, 2)
    rows = roll_branches(z)
    for k in (0, 1, 7):
        assert torch.equal(rows[0, k], torch.roll(z[0], -k, dims=0).flatten())


def test_ocnn_from_config_equals_build_model():
    """build_model's keyword arguments reach the config: the same network, weight for weight."""
    torch.manual_seed(0)
    from_config = OCNN(LITE0_BASE, pretrained=False).eval()
    torch.manual_seed(0)
    built = build_model("clcr", input_size=(80, 160), d=64, last_stage=4, output_stride=8,
                        frozen_stages=2, pretrained=False).eval()
    assert built.config == from_config.config == LITE0_BASE
    assert built.backbone.stride == LITE0_BASE.output_stride
    ours, theirs = from_config.state_dict(), built.state_dict()
    assert list(ours) == list(theirs) and all(torch.equal(ours[k], theirs[k]) for k in ours)
    frozen = [n for n, p in built.named_parameters() if not p.requires_grad]
    assert frozen == [n for n, p in from_config.named_parameters() if not p.requires_grad]
    assert frozen  # frozen_stages=2 reached the backbone
    images = torch.rand(2, 3, 80, 160)
    with torch.no_grad():
        assert torch.equal(from_config(images), built(images))
