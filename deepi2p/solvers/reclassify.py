"""Re-classification passes around any solver.

The classifier is most accurate near the middle of its training perturbations,
and its errors pull a solved pose towards it. :class:`Reclassified` moves the
cloud into the frame of its inner solver's estimate, has the classifier label
it again and solves again, nearer each pass.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from ..errors import SettingError
from ..geometry import invert, transform_points, upright_pose
from ..upgrade import as_instance
from .base import Labels, PoseSolver, SolverResult

# the keys of a batch that live in the point cloud's frame
CLOUD_KEYS = ("points", "nodes1", "nodes2")


class Reclassified(PoseSolver):
    """``solver``, then ``passes`` passes of: move the cloud (points, nodes) by
    the pose so far, projected onto the 2D family (:func:`upright_pose`: the
    training perturbations' yaw and horizontal shift, so the moved cloud stays
    level as the classifier knows it), classify it again, solve within
    ``radius`` m of it (the solver's :meth:`PoseSolver.local`; ``None``: its
    full search), compose. Where a pass's solve fails the pose before it stays.

    Logged under the inner solver's name. Without a classifier to ask (oracle
    labels are exact already; a bare call with labels) it is the inner solver.

    Args:
        solver: the solver to wrap (an instance, or its
            ``{"class_path", "init_args"}``, as a checkpoint records it).
        passes: re-classification passes after the first solve (>= 1).
        radius: how far (m, per axis) a pass's solve searches around the pose
            before it.
    """

    def __init__(self, solver: PoseSolver | dict[str, Any], passes: int = 1, radius: float | None = 2.0) -> None:
        solver = as_instance(solver, PoseSolver)
        if isinstance(solver, Reclassified):
            raise SettingError("Reclassified wraps a solver, not another Reclassified: add passes instead", self)
        if passes < 1:
            raise SettingError(f"passes must be >= 1, got {passes}", self)
        if radius is not None and not radius > 0:
            raise SettingError(f"radius must be > 0 m or None (the full search), got {radius}", self)
        self.solver = solver
        self.passes = passes
        self.radius = radius
        self.label_kind = solver.label_kind

    @property
    def name(self) -> str:
        return self.solver.name

    @property
    def trace(self):
        """The inner solver's ``trace`` (the iterations of its first solve), or
        None where it has none."""
        return getattr(self.solver, "trace", None)

    def __call__(
        self, points: torch.Tensor, labels: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int]
    ) -> SolverResult:
        return self.solver(points, labels, K, image_size)

    def local(self, radius: float) -> PoseSolver:
        return self.solver.local(radius)

    def solve(
        self, batch: dict[str, torch.Tensor], labels: Labels, relabel: Callable[[dict], Labels] | None = None
    ) -> SolverResult:
        result = self.solver.solve(batch, labels)
        if relabel is None:
            return result
        local = self.solver if self.radius is None else self.solver.local(self.radius)
        for _ in range(self.passes):
            result = self._pass(batch, result, local, relabel)
        return result

    def _pass(self, batch, result: SolverResult, solver: PoseSolver, relabel) -> SolverResult:
        G = upright_pose(result.pose.to(batch["points"].dtype))
        moved = dict(batch)
        for key in CLOUD_KEYS:
            if key in batch:
                moved[key] = transform_points(G, batch[key])
        if "G_gt" in batch:
            moved["G_gt"] = batch["G_gt"] @ invert(G)
        second = solver.solve(moved, relabel(moved))
        ok = second.success
        pose = torch.where(ok[:, None, None], second.pose.to(G.dtype) @ G, result.pose.to(G.dtype)).to(
            result.pose.dtype
        )
        return SolverResult(pose=pose, cost=torch.where(ok, second.cost, result.cost), success=ok | result.success)
