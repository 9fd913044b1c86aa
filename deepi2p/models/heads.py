"""Per-point classification heads (paper Sec. 4.1): frustum and grid."""

from __future__ import annotations

import torch
from torch import nn

from ..errors import SettingError
from ..geometry import GRID_CELL
from .layers import shared_mlp


class PairContext(nn.Module):
    """Every point's features joined with those of its whole cloud: ``(B, C, N)``
    -> ``(B, width, N)``.

    A shared MLP maps each point to ``width`` channels; their max and mean over
    the ``N`` points of the pair are appended to every point, and a second
    shared MLP mixes the three. The paper's heads classify each point from its
    own decoder features alone; with the pair's summary a head can make its
    points agree with one another (benchmarks/RESULTS.md, "Trained-model
    labels").
    """

    def __init__(self, in_channels: int, width: int) -> None:
        super().__init__()
        if width < 1:
            raise SettingError(f"the pair context's width must be positive, got {width}", self)
        self.out_channels = width
        self.embed = shared_mlp([in_channels, width])
        self.mix = shared_mlp([3 * width, width, width])

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = self.embed(features)
        pooled = torch.cat([x.amax(2, keepdim=True), x.mean(2, keepdim=True)], 1)  # (B, 2 width, 1)
        # The mix's first 1x1 convolution of [x, max, mean] expanded over the
        # points, computed as its x columns on each point plus its pooled
        # columns once per cloud: the same function and parameters without
        # the (B, 3 width, N) concatenation (a third of the FLOPs).
        weight = self.mix[0].weight
        width = x.shape[1]
        mixed = nn.functional.conv1d(x, weight[:, :width]) + weight[:, width:, 0] @ pooled
        return self.mix[1:](mixed)


def _context(in_channels: int, context: int) -> tuple[nn.Module, int]:
    if context == 0:
        return nn.Identity(), in_channels
    module = PairContext(in_channels, context)
    return module, module.out_channels


class FrustumHead(nn.Module):
    """Frustum classification: ``(B, C, N)`` decoder features -> ``(B, 2, N)``
    logits of (outside, inside).

    Args:
        in_channels: ``C``.
        context: width of a :class:`PairContext` before the logits; 0 (the
            paper): one 1x1 convolution of each point's own features.
    """

    def __init__(self, in_channels: int, context: int = 0) -> None:
        super().__init__()
        self.context, channels = _context(in_channels, context)
        self.classify = nn.Conv1d(channels, 2, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.classify(self.context(features))


class GridHead(nn.Module):
    """Grid classification: ``(B, C, N)`` -> ``(B, (H/32)(W/32), N)`` logits of
    the 32x32-pixel cell (:data:`~deepi2p.geometry.GRID_CELL`, the one cell
    size of the labels and the solvers) each point projects into (the label of
    :func:`deepi2p.geometry.grid_labels`).

    Args:
        in_channels: ``C``.
        image_size: ``(H, W)``, multiples of the cell.
        context: width of a :class:`PairContext` before the logits; 0 (the
            paper): one 1x1 convolution of each point's own features.
    """

    def __init__(self, in_channels: int, image_size: tuple[int, int], context: int = 0) -> None:
        super().__init__()
        H, W = image_size
        if H % GRID_CELL or W % GRID_CELL:
            raise SettingError(f"image size {H}x{W} is not a multiple of the grid cell {GRID_CELL}", self)
        self.num_cells = (H // GRID_CELL) * (W // GRID_CELL)
        self.context, channels = _context(in_channels, context)
        self.classify = nn.Conv1d(channels, self.num_cells, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.classify(self.context(features))
