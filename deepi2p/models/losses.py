"""Losses of the frustum and grid heads (paper Sec. 4.1, reference code)."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from kornia.losses import focal_loss


def frustum_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    kind: Literal["focal", "ce"] = "focal",
    alpha: float = 0.5,
    gamma: float = 2.0,
) -> torch.Tensor:
    """Mean loss of frustum logits ``(B, 2, N)`` against ``labels (B, N)`` bool.

    ``"focal"``: focal loss (Lin et al.) with kornia's class factors
    ``(1 - alpha, alpha)`` for (outside, inside); the reference's alpha = 0.5
    weighs both classes 0.5. ``"ce"``: cross-entropy.
    """
    target = labels.long()
    if kind == "focal":
        return focal_loss(logits, target, alpha=alpha, gamma=gamma, reduction="mean")
    if kind == "ce":
        return F.cross_entropy(logits, target)
    raise ValueError(f"frustum loss must be 'focal' or 'ce', got {kind!r}")


def grid_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of grid logits ``(B, L, N)`` over the points whose
    ground-truth label ``(B, N)`` is inside the frustum (``>= 0``); zero, with
    a gradient, when no point is inside (no host sync to test that)."""
    total = F.cross_entropy(logits, labels, ignore_index=-1, reduction="sum")
    return total / (labels >= 0).sum().clamp(min=1)
