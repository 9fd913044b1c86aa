"""Ground-truth labels as a label source for evaluation (the solver's upper
bound, paper Table 1), optionally corrupted.

The classifier's own predictions are the default label source
(:meth:`deepi2p.tasks.DeepI2P.solve`); a model's ``solving.oracle`` setting
(:class:`~deepi2p.tasks.Solving`; ``deepi2p evaluate --oracle true``) gives
its solvers an :class:`OracleLabels` instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import SettingError
from .noise import corrupt_labels, grid_from_frustum


@dataclass(frozen=True)
class OracleLabels:
    """The batch's ground-truth labels, by kind: ``frustum`` (B, N) bool and
    ``grid`` (B, N) long (-1 outside).

    Args:
        flip_rate: flip each frustum label with this probability.
        boundary_distance: flip, with probability 0.5, the labels of points
            within this many m of the frustum boundary.

    Flips are seeded by the batch index, so every evaluation of a split flips
    the same labels; a point flipped to inside gets the cell nearest its
    projection (:func:`~deepi2p.solvers.noise.grid_from_frustum`).
    """

    flip_rate: float = 0.0
    boundary_distance: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.flip_rate <= 1.0:
            raise SettingError(f"flip_rate must be in [0, 1], got {self.flip_rate}", self)
        if self.boundary_distance < 0:
            raise SettingError(f"boundary_distance must be >= 0 m, got {self.boundary_distance}", self)

    def __call__(self, batch: dict[str, torch.Tensor], batch_idx: int) -> dict[str, torch.Tensor]:
        frustum = batch["frustum_label"].bool()
        image_size = tuple(batch["image"].shape[-2:])
        if self.flip_rate > 0 or self.boundary_distance > 0:
            generator = torch.Generator(frustum.device).manual_seed(batch_idx)
            frustum = corrupt_labels(
                frustum,
                batch["points"],
                batch["G_gt"],
                batch["K"],
                image_size,
                flip_rate=self.flip_rate,
                boundary_distance=self.boundary_distance,
                generator=generator,
            )
        grid = grid_from_frustum(frustum, batch["grid_label"], batch["points"], batch["G_gt"], batch["K"], image_size)
        return {"frustum": frustum, "grid": grid}
