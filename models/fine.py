"""The fine descriptor that the second stage of a query compares (ocnn_cli/rerank.py): the
backbone's feature map before any pooling, one local descriptor a cell.

O-CNN pools the map into ``rows`` height bands before its projection, and NetVLAD into
cluster residuals; what tells exemplars 0.1 m apart is averaged away there. The fine map
keeps every cell: (B, C, h, W') -> (B, W', h, C), columns first, so that rolling it along
axis 1 turns the panorama as rolling z does. Each cell is L2-normalised over its channels
and the whole map scaled to unit norm, so the inner product of two maps is the mean cosine
similarity of their cells.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor


def fine_map(features: Tensor) -> Tensor:
    """(B, C, h, W') feature map -> (B, W', h, C) unit fine descriptor (module docstring)."""
    cells = F.normalize(features, dim=1)
    height, width = features.shape[2:]
    return cells.permute(0, 3, 2, 1) / float(height * width) ** 0.5
