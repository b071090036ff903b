import pytest
import torch
import torch.nn.functional as F
from ocnn_cli.models.padding import (
    SamePad2d,
    same_amounts,
    spherical_pad,
    spherical_pad_traceable,
    zero_pad,
)

# 3 x 4 image: row 0 is the zenith side, column c looks at heading c * 90 deg.
X = torch.tensor([[1.0, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]])[None, None]


def test_spherical_pad_by_one_on_every_side():
    expected = torch.tensor(
        [
            [2.0, 3, 4, 1, 2, 3],  # above the pole: row 0 seen from 180 deg away, wrapped
            [4, 1, 2, 3, 4, 1],
            [8, 5, 6, 7, 8, 5],
            [12, 9, 10, 11, 12, 9],
            [10, 11, 12, 9, 10, 11],  # below the pole: row 2 rolled by half the width
        ]
    )
    assert torch.equal(spherical_pad(X, 1, 1, 1, 1)[0, 0], expected)


def test_spherical_pad_two_rows_are_flipped_upside_down():
    expected_top = torch.tensor([[7.0, 8, 5, 6], [3, 4, 1, 2]])  # row 1 then row 0
    expected_bottom = torch.tensor([[11.0, 12, 9, 10], [7, 8, 5, 6]])  # row 2 then row 1
    padded = spherical_pad(X, 0, 0, 2, 2)[0, 0]
    assert torch.equal(padded[:2], expected_top)
    assert torch.equal(padded[2:5], X[0, 0])
    assert torch.equal(padded[5:], expected_bottom)


def test_spherical_pad_asymmetric_and_horizontal_only():
    padded = spherical_pad(X, 0, 2, 0, 1)[0, 0]
    assert torch.equal(padded[:3], torch.cat([X[0, 0], X[0, 0, :, :2]], dim=1))
    assert torch.equal(padded[3], torch.tensor([11.0, 12, 9, 10, 11, 12]))
    assert torch.equal(spherical_pad(X, 2, 0, 0, 0)[0, 0, 0], torch.tensor([3.0, 4, 1, 2, 3, 4]))


def test_zero_pad_and_max_pool_fill():
    assert torch.equal(zero_pad(X, 1, 0, 0, 0)[0, 0, :, 0], torch.zeros(3))
    pool_pad = SamePad2d("zero", 3, 1, fill=float("-inf"))
    padded = pool_pad(-X)
    assert torch.isinf(padded[0, 0, 0]).all() and padded.shape[-2:] == (5, 6)
    # -inf padding then max-pool == torch's own padded max-pool (the zero variant's pools).
    pooled = F.max_pool2d(padded, 3, 1)
    assert torch.equal(pooled, F.max_pool2d(-X, 3, 1, padding=1))


@pytest.mark.parametrize("amounts", [(1, 1, 1, 1), (0, 1, 0, 1), (2, 2, 2, 2), (3, 0, 1, 2)])
def test_spherical_pad_gradient(amounts):
    x = torch.rand(2, 3, 4, 6, dtype=torch.double, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: spherical_pad(t, *amounts), (x,))


def test_same_amounts_follow_tf_same():
    assert same_amounts(224, 3, 2) == (0, 1)
    assert same_amounts(224, 5, 2) == (1, 2)
    assert same_amounts(10, 3, 1) == (1, 1)
    assert same_amounts(10, 1, 1) == (0, 0)


def test_circularly_padded_conv_commutes_with_rolls():
    torch.manual_seed(0)
    x = torch.rand(1, 2, 8, 16)
    weight = torch.rand(3, 2, 3, 3)
    pad = SamePad2d("circular", 3, 2)

    def layer(t):
        return F.conv2d(pad(t), weight, stride=2)

    assert torch.allclose(layer(torch.roll(x, -4, dims=3)), torch.roll(layer(x), -2, dims=3))


def test_bad_padding_is_refused():
    with pytest.raises(ValueError, match="exceeds"):
        spherical_pad(X, 0, 0, 4, 0)
    with pytest.raises(ValueError, match="unknown padding"):
        SamePad2d("reflect", 3, 1)


@pytest.mark.parametrize("amounts", [(1, 1, 1, 1), (0, 1, 0, 1), (2, 2, 2, 2), (3, 0, 1, 2),
                                     (0, 0, 1, 0), (2, 0, 0, 0)])
def test_traceable_spherical_pad_gives_the_same_numbers(amounts):
    x = torch.randn(2, 3, 5, 8)
    assert torch.equal(spherical_pad_traceable(x, *amounts), spherical_pad(x, *amounts))


def test_onnx_export_traces_the_padding():
    """A circular-padded convolution exports (the autograd function does not trace) and the
    runtime gives the numbers of torch's padding."""
    ort = pytest.importorskip("onnxruntime")
    import io
    import warnings

    import numpy as np

    layer = torch.nn.Sequential(SamePad2d("circular", 3, 2), torch.nn.Conv2d(3, 4, 3, 2))
    x = torch.rand(1, 3, 8, 16)
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(layer, (x,), buffer, dynamo=False, input_names=["x"])
    session = ort.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])
    got = session.run(None, {"x": x.numpy()})[0]
    np.testing.assert_allclose(got, layer(x).detach().numpy(), atol=1e-6)
