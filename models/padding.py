"""Spherical circular padding (paper Sec. III-B-1) and its zero-padding counterpart.

An equirectangular image wraps around horizontally, and above its top row lie the top rows
seen from the other side of the pole. Padding with that content instead of zeros lets every
convolution see a seamless sphere, and makes a network built from such layers exactly
equivariant to horizontal rolls of its input.

Every convolution and pooling of the backbones pads explicitly with `SamePad2d` and itself
uses padding=0, so the kind of padding is one switch for the whole network.

The exporter (models/export.py) cannot trace a custom autograd function, so while
`torch.onnx.export` runs the same copies are made with roll, flip and cat instead
(`spherical_pad_traceable`: the same numbers, tested; about 2x slower to train through).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

PadFn = Callable[[Tensor, int, int, int, int], Tensor]


class _SphericalPad(torch.autograd.Function):
    """One padded copy forward, one folded copy backward (a torch.cat version costs ~2x:
    this runs before every convolution of the circular networks)."""

    @staticmethod
    def forward(ctx, x: Tensor, left: int, right: int, top: int, bottom: int) -> Tensor:
        height, width = x.shape[-2:]
        half = width // 2
        ctx.amounts = (left, right, top, bottom)
        y = F.pad(x, (left, right, top, bottom))
        body = slice(left, left + width)
        if top:
            y[..., :top, body] = torch.roll(x[..., :top, :].flip(-2), half, -1)
        if bottom:
            y[..., top + height :, body] = torch.roll(
                x[..., height - bottom :, :].flip(-2), half, -1
            )
        if left:
            y[..., :left] = y[..., width : width + left]
        if right:
            y[..., left + width :] = y[..., left : left + right]
        return y

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, ...]:
        left, right, top, bottom = ctx.amounts
        height = grad.shape[-2] - top - bottom
        width = grad.shape[-1] - left - right
        half = width // 2
        # Undo the horizontal wrap, then the pole crossing, adding each pad back where it
        # was copied from.
        columns = grad[..., left : left + width].clone()
        if left:
            columns[..., width - left :] += grad[..., :left]
        if right:
            columns[..., :right] += grad[..., left + width :]
        grad_x = columns[..., top : top + height, :]
        if top:
            grad_x[..., :top, :] += torch.roll(columns[..., :top, :], -half, -1).flip(-2)
        if bottom:
            grad_x[..., height - bottom :, :] += torch.roll(
                columns[..., top + height :, :], -half, -1
            ).flip(-2)
        return grad_x, None, None, None, None


def spherical_pad(x: Tensor, left: int, right: int, top: int, bottom: int) -> Tensor:
    """Pad (..., H, W) as a sphere: wrap horizontally, cross the poles vertically.

    The rows above the top edge are the top rows flipped upside down and rolled by W // 2
    (the other side of the pole), likewise at the bottom; the left pad comes from the
    rightmost columns and the right pad from the leftmost ones, corners included (they are
    wrapped pole rows).
    """
    height, width = x.shape[-2:]
    if max(top, bottom) > height or max(left, right) > width:
        raise ValueError(
            f"padding ({left}, {right}, {top}, {bottom}) exceeds input {height}x{width}"
        )
    if torch.onnx.is_in_onnx_export():
        return spherical_pad_traceable(x, left, right, top, bottom)
    return _SphericalPad.apply(x, left, right, top, bottom)


def spherical_pad_traceable(x: Tensor, left: int, right: int, top: int, bottom: int) -> Tensor:
    """`spherical_pad` from roll, flip and cat only: the form an exporter can trace."""
    height, width = x.shape[-2:]
    half = width // 2
    rows = [x]
    if top:
        rows.insert(0, torch.roll(x[..., :top, :].flip(-2), half, -1))
    if bottom:
        rows.append(torch.roll(x[..., height - bottom :, :].flip(-2), half, -1))
    y = torch.cat(rows, -2) if len(rows) > 1 else x
    columns = [y]
    if left:
        columns.insert(0, y[..., width - left :])
    if right:
        columns.append(y[..., :right])
    return torch.cat(columns, -1) if len(columns) > 1 else y


def zero_pad(x: Tensor, left: int, right: int, top: int, bottom: int, value: float = 0.0) -> Tensor:
    """Pad (..., H, W) with a constant, as an ordinary CNN does."""
    return F.pad(x, (left, right, top, bottom), value=value)


PADDINGS: dict[str, PadFn] = {"circular": spherical_pad, "zero": zero_pad}


def same_amounts(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TF "same" padding (before, after) along one axis: the output has ceil(size / stride)."""
    total = max((math.ceil(size / stride) - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


class SamePad2d(nn.Module):
    """Pads for a following kernel/stride with "same" amounts, with the chosen kind.

    `fill` is the constant of the zero kind: 0 before a convolution, -inf before a max-pool
    (what torch's own max-pool padding does). The circular kind takes no constant.
    """

    def __init__(self, kind: str, kernel: int, stride: int, fill: float = 0.0) -> None:
        super().__init__()
        if kind not in PADDINGS:
            raise ValueError(f"unknown padding {kind!r}; choose from {sorted(PADDINGS)}")
        self.kind, self.kernel, self.stride, self.fill = kind, kernel, stride, fill

    def forward(self, x: Tensor) -> Tensor:
        top, bottom = same_amounts(x.shape[-2], self.kernel, self.stride)
        left, right = same_amounts(x.shape[-1], self.kernel, self.stride)
        if not (top or bottom or left or right):  # 1x1 stride-1: nothing to copy
            return x
        if self.kind == "circular":
            return spherical_pad(x, left, right, top, bottom)
        return zero_pad(x, left, right, top, bottom, self.fill)

    def extra_repr(self) -> str:
        return f"{self.kind}, kernel={self.kernel}, stride={self.stride}"
