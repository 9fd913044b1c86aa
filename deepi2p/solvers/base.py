"""The pose-solver plugin interface.

A solver turns points, their frustum (or grid) labels and the intrinsics into a
pose. Validation/test hooks run every configured solver
(``solvers: list[PoseSolver]`` in the LightningModule) and log its errors.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import asdict, dataclass, is_dataclass
from typing import Any

import torch

# The labels a batch's solvers see, by kind: "frustum" (B, N) bool or float
# probability of 'inside', "grid" (B, N) long cells (-1 outside).
Labels = dict[str, torch.Tensor]


@dataclass
class SolverResult:
    """What a solver returns for a batch.

    ``pose (B, 4, 4)``: point-cloud frame -> camera frame. ``cost (B,)``: the
    final cost (solver-specific units). ``success (B,)`` bool: False where the
    solve failed or its input was degenerate; such a pose is still finite
    (identity), and the failure is counted in every mean, never dropped.
    """

    pose: torch.Tensor
    cost: torch.Tensor
    success: torch.Tensor

    def scored(self) -> SolverResult:
        """The result as the metrics score it: every failed pair at the
        identity, whatever pose the solver returned (a solver started at the
        truth, such as GT-ICP, would otherwise score a failure at 0 m / 0 deg)."""
        eye = torch.eye(4, dtype=self.pose.dtype, device=self.pose.device)
        success = self.success.to(self.pose.device).bool()
        return SolverResult(torch.where(success[:, None, None], self.pose, eye), self.cost, self.success)


class PoseSolver:
    """Base class (and registry, for LightningCLI) of pose solvers.

    Call as ``solver(points (B, N, 3), labels, K (B, 3, 3), image_size (H, W))``.
    ``labels`` is ``(B, N)`` bool or float probability of 'inside the frustum'
    for frustum solvers, or ``(B, N)`` long grid cells (-1 outside) for grid
    solvers; :attr:`label_kind` says which one a solver wants. A solver keeps
    each constructor argument as the attribute of that name: :attr:`config` is
    then its ``{"class_path", "init_args"}`` (a checkpoint records its model's
    solvers that way).
    """

    label_kind: str = "frustum"

    @property
    def config(self) -> dict[str, Any]:
        """``{"class_path": "package.module.Class", "init_args": {...}}``, the
        form LightningCLI reads: every constructor argument's attribute,
        dataclass settings as plain mappings."""
        init_args = {}
        for name in inspect.signature(type(self)).parameters:
            value = getattr(self, name)
            if isinstance(value, PoseSolver):
                value = value.config
            init_args[name] = (
                asdict(value) if is_dataclass(value) else list(value) if isinstance(value, tuple) else value
            )
        return {"class_path": f"{type(self).__module__}.{type(self).__qualname__}", "init_args": init_args}

    @property
    def name(self) -> str:
        """Short name used in log keys: ``val/<name>/rte``."""
        return type(self).__name__

    def __call__(
        self,
        points: torch.Tensor,
        labels: torch.Tensor,
        K: torch.Tensor,
        image_size: tuple[int, int],
    ) -> SolverResult:
        raise NotImplementedError

    def solve(
        self, batch: dict[str, torch.Tensor], labels: Labels, relabel: Callable[[dict], Labels] | None = None
    ) -> SolverResult:
        """Solve a batch of pairs (``points``, ``K``, ``image``'s size) from the
        labels of this solver's :attr:`label_kind`. ``relabel(moved_batch)``
        classifies a moved copy of the batch again (the model's network; None
        where there is no classifier to ask): a plain solver does not use it,
        :class:`~deepi2p.solvers.Reclassified` does."""
        return self(batch["points"], labels[self.label_kind], batch["K"], tuple(batch["image"].shape[-2:]))

    def local(self, radius: float) -> PoseSolver:
        """A solver for a cloud already moved near its camera (into the frame of
        an earlier estimate, as :class:`~deepi2p.solvers.Reclassified` does): one whose
        search stays within ``radius`` m of the identity. This base class has no
        bounded search to narrow and returns the solver itself."""
        return self
