"""Per-point classification heads (paper Sec. 4.1): frustum and grid."""

from __future__ import annotations

import torch
from torch import nn


class FrustumHead(nn.Module):
    """Frustum classification: ``(B, C, N)`` decoder features -> ``(B, 2, N)``
    logits of (outside, inside)."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.classify = nn.Conv1d(in_channels, 2, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.classify(features)


class GridHead(nn.Module):
    """Grid classification: ``(B, C, N)`` -> ``(B, (H/32)(W/32), N)`` logits of
    the 32x32-pixel cell each point projects into (the label of
    :func:`deepi2p.geometry.grid_labels`)."""

    def __init__(self, in_channels: int, image_size: tuple[int, int], cell: int = 32) -> None:
        super().__init__()
        H, W = image_size
        if H % cell or W % cell:
            raise ValueError(f"image size {H}x{W} is not a multiple of the grid cell {cell}")
        self.num_cells = (H // cell) * (W // cell)
        self.classify = nn.Conv1d(in_channels, self.num_cells, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.classify(features)
