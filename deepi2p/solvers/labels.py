"""Ground-truth labels as a label source for evaluation (the solver's upper
bound, paper Table 1), optionally corrupted.

The classifier's own predictions are the default label source
(:meth:`deepi2p.tasks.DeepI2P.solve`); ``deepi2p evaluate --oracle true``
passes an :class:`OracleLabels` instead, so the model itself has no oracle
option.
"""

from __future__ import annotations

import torch

from ..errors import SettingError
from .noise import corrupt_labels, grid_from_frustum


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

    def __init__(self, flip_rate: float = 0.0, boundary_distance: float = 0.0) -> None:
        if not 0.0 <= flip_rate <= 1.0:
            raise SettingError(f"flip_rate must be in [0, 1], got {flip_rate}", self)
        if boundary_distance < 0:
            raise SettingError(f"boundary_distance must be >= 0 m, got {boundary_distance}", self)
        self.flip_rate = flip_rate
        self.boundary_distance = boundary_distance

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
