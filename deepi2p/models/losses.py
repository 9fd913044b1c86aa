"""Losses of the frustum and grid heads (paper Sec. 4.1, reference code)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from kornia.losses import focal_loss

from ..errors import SettingError

# The reference code multiplies its focal loss by 50 ("coarse_loss_alpha"): with
# alpha = 0.5 and gamma = 2 a point at p = 0.5 costs 0.5 * 0.25 * log 2 = 0.087,
# so x50 matches the grid cross-entropy at the start (log 80 = 4.4 for 160 x 512)
# and keeps the frustum head from being drowned once easy points dominate.
FOCAL_WEIGHT = 50.0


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


@dataclass(frozen=True)
class ClassifierLoss:
    """The DeepI2P classifier's objective: ``frustum_weight`` x the frustum
    loss (``frustum``: ``"focal"``, the reference code's, with ``focal_alpha``
    and ``focal_gamma``; or ``"ce"``) plus ``grid_weight`` x the grid
    cross-entropy of the inside points. A ``frustum_weight`` of ``None`` is
    :data:`FOCAL_WEIGHT` for focal, 1 for ``"ce"``."""

    frustum: Literal["focal", "ce"] = "focal"
    focal_alpha: float = 0.5
    focal_gamma: float = 2.0
    frustum_weight: float | None = None
    grid_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.frustum not in ("focal", "ce"):
            raise SettingError(f"loss.frustum must be 'focal' or 'ce', got {self.frustum!r}", self)

    @property
    def frustum_scale(self) -> float:
        """The frustum loss's weight, ``None`` resolved."""
        if self.frustum_weight is not None:
            return self.frustum_weight
        return FOCAL_WEIGHT if self.frustum == "focal" else 1.0

    def __call__(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``loss``, ``frustum_loss`` and ``grid_loss`` of the network's ``out`` on ``batch``."""
        frustum = frustum_loss(
            out["frustum_logits"], batch["frustum_label"], self.frustum, self.focal_alpha, self.focal_gamma
        )
        grid = grid_loss(out["grid_logits"], batch["grid_label"])
        return {
            "loss": self.frustum_scale * frustum + self.grid_weight * grid,
            "frustum_loss": frustum,
            "grid_loss": grid,
        }
