"""GoogLeNet / Inception v1 (Szegedy et al. 2015) with pluggable padding and a width factor.

The paper's own backbone. No trained weights exist on the registries, so it trains from
scratch: every conv is followed by batch norm (as in torchvision's GoogLeNet), there are
no auxiliary heads, and the 5x5 branch really is 5x5. Every conv and pool pads explicitly
("same" amounts) with the chosen kind.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from ocnn_cli.models.padding import SamePad2d
from torch import Tensor, nn

# Inception modules: (1x1, 3x3 reduce, 3x3, 5x5 reduce, 5x5, pool projection), per stage.
STAGES = {
    3: (("3a", (64, 96, 128, 16, 32, 32)), ("3b", (128, 128, 192, 32, 96, 64))),
    4: (
        ("4a", (192, 96, 208, 16, 48, 64)),
        ("4b", (160, 112, 224, 24, 64, 64)),
        ("4c", (128, 128, 256, 24, 64, 64)),
        ("4d", (112, 144, 288, 32, 64, 64)),
        ("4e", (256, 160, 320, 32, 128, 128)),
    ),
    5: (("5a", (256, 160, 320, 32, 128, 128)), ("5b", (384, 192, 384, 48, 128, 128))),
}
MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


class ConvBN(nn.Sequential):
    """Pad, conv (no bias), batch norm, ReLU."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int, padding: str) -> None:
        super().__init__(
            SamePad2d(padding, kernel, stride),
            nn.Conv2d(cin, cout, kernel, stride, bias=False),
            nn.BatchNorm2d(cout, eps=1e-3),
            nn.ReLU(inplace=True),
        )


class MaxPool(nn.Sequential):
    """Pad (zero kind: with -inf, like torch's own max-pool padding), then max-pool."""

    def __init__(self, kernel: int, stride: int, padding: str) -> None:
        super().__init__(
            SamePad2d(padding, kernel, stride, fill=float("-inf")), nn.MaxPool2d(kernel, stride)
        )


class Inception(nn.Module):
    """Four parallel branches concatenated along channels."""

    def __init__(self, cin: int, widths: tuple[int, ...], padding: str) -> None:
        super().__init__()
        c1, c3r, c3, c5r, c5, cp = widths
        self.branch1 = ConvBN(cin, c1, 1, 1, padding)
        self.branch3 = nn.Sequential(
            ConvBN(cin, c3r, 1, 1, padding), ConvBN(c3r, c3, 3, 1, padding)
        )
        self.branch5 = nn.Sequential(
            ConvBN(cin, c5r, 1, 1, padding), ConvBN(c5r, c5, 5, 1, padding)
        )
        self.branch_pool = nn.Sequential(MaxPool(3, 1, padding), ConvBN(cin, cp, 1, 1, padding))
        self.out_channels = c1 + c3 + c5 + cp

    def forward(self, x: Tensor) -> Tensor:
        branches = (self.branch1, self.branch3, self.branch5, self.branch_pool)
        return torch.cat([branch(x) for branch in branches], dim=1)


class GoogLeNet(nn.Module):
    """Inception v1 feature extractor: (B, 3, H, W) normalised -> (B, C, H / stride, W / stride).

    `width` scales every channel count; `last_stage` (3, 4 or 5) truncates after that
    inception stage; a pool whose stride would take the total stride past `output_stride`
    gets stride 1 instead.
    """

    mean, std = MEAN, STD

    def __init__(
        self,
        padding: str = "circular",
        width: float = 1.0,
        last_stage: int = 5,
        output_stride: int = 32,
    ) -> None:
        super().__init__()
        if last_stage not in STAGES:
            raise ValueError(f"last_stage must be one of {sorted(STAGES)}, got {last_stage}")

        def ch(c: int) -> int:
            return max(1, round(c * width))

        stride = 2  # conv1

        def pool() -> MaxPool:
            nonlocal stride
            step = 2 if stride * 2 <= output_stride else 1
            stride *= step
            return MaxPool(3, step, padding)

        layers: dict[str, nn.Module] = {
            "conv1": ConvBN(3, ch(64), 7, 2, padding),
            "pool1": pool(),
            "conv2": ConvBN(ch(64), ch(64), 1, 1, padding),
            "conv3": ConvBN(ch(64), ch(192), 3, 1, padding),
        }
        cin = ch(192)
        for stage in range(3, last_stage + 1):
            layers[f"pool{stage - 1}"] = pool()
            for name, widths in STAGES[stage]:
                module = Inception(cin, tuple(ch(c) for c in widths), padding)
                layers[f"inception{name}"] = module
                cin = module.out_channels
        self.features = nn.Sequential(OrderedDict(layers))
        self.stride = stride
        self.out_channels = cin

    def forward(self, x: Tensor) -> Tensor:
        return self.features(x)
