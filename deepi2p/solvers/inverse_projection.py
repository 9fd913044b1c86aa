"""Inverse camera projection (paper Sec. 5, Eq. 10-14): find the pose under which
the points labelled inside the frustum project into the image and the others
do not, by Levenberg-Marquardt on every initialisation of every batch item at once.

The pipeline follows what the solver measurements chose
(``benchmarks/RESULTS.md``, "Solvers" and "Label noise"):

1. a coarse global search: candidate camera centres on a grid (plus the paper's
   random ones), each with the yaw that looks along the mean direction of the
   points labelled inside, scored on a point subsample;
2. LM in yaw + x, z (the paper's 2D, Table 1) from the best ``num_inits``
   candidates on the subsample;
3. LM of the best ``refine_top`` on all points, in 2D, then, for ``dof`` other
   than ``"2d"``, in that parametrisation (3D starts from the 2D solution: 6-DoF
   from random starts is chaotic);
4. with ``boundary_margin``, the refined poses once more under residuals in
   metres with a dead zone at the frustum boundary; the final pose is chosen
   from both sets by a graded label count (flips within 2 m of the
   boundary pull the exact solution off by metres).

The residuals, their Jacobian, the LM loop and the starts are the pure
functions of :mod:`deepi2p.solvers.core`; :class:`InverseProjectionSolver`
is the plugin that strings them together. The camera centre is kept within
the configured range (plus a margin): residuals are pixels, and a camera far
away makes them all small.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import torch

from ..errors import SettingError
from ..geometry import GRID_CELL, Z_MIN
from ..upgrade import as_instance
from .base import PoseSolver, SolverResult
from .core import (
    FREE,
    Dof,
    FrustumProblem,
    Outside,
    Selection,
    candidate_poses,
    cell_bounds,
    gather_inits,
    levenberg_marquardt,
    selection_score,
)


@dataclass(frozen=True)
class SolverSchedule:
    """How much search and refinement each stage of the solve gets (the
    pipeline in :mod:`deepi2p.solvers.inverse_projection`). In YAML, the
    fields to change: ``schedule: {iterations: 10}``.

    Args:
        grid_size: camera centres per axis of the coarse global grid (0: the
            paper's random starts only). Grid and random candidates are scored on
            the subsample and the best ``num_inits`` start LM.
        translation_margin: the camera centre is bounded to ``translation_range``
            plus this margin (m).
        yaw_noise: std (rad) of the noise added to the initial yaw of random starts.
        subsample: points per batch item for the global search and the first LM.
        coarse_iterations: LM iterations on the subsample.
        refine_top: best inits refined on all points.
        iterations: LM iterations on all points (per parametrisation).
        cost_tolerance: an item stops once one init's cost is below this (Ceres units).
        boundary_top: how many of the refined poses (best first) the
            ``boundary_margin`` hypothesis starts from.
        boundary_iterations: its LM iterations.
        boundary_weight: weight of a label reproduced within ``boundary_margin``
            in the graded count (1.5: a lower weight loses frames with flips
            in the boundary band, a higher one frames with random flips;
            benchmarks/RESULTS.md, "The configs' default").
        min_points: fewer points than this is a degenerate input.
    """

    grid_size: int = 21
    translation_margin: float = 2.0
    yaw_noise: float = 0.3
    subsample: int = 2048
    coarse_iterations: int = 30
    refine_top: int = 5
    iterations: int = 20
    cost_tolerance: float = 1e-3
    boundary_top: int = 2
    boundary_iterations: int = 10
    boundary_weight: float = 1.5
    min_points: int = 10

    def __post_init__(self) -> None:
        if self.boundary_iterations < 1 or self.boundary_top < 1:
            raise SettingError(
                "boundary_iterations and boundary_top must be >= 1, "
                f"got {self.boundary_iterations}, {self.boundary_top}",
                self,
            )
        if self.boundary_weight < 0:
            raise SettingError(f"boundary_weight must be >= 0, got {self.boundary_weight}", self)


@dataclass(frozen=True)
class FrustumCost:
    """The constants of the relaxed cost (Eq. 10-14) on pixel residuals.

    Args:
        alpha: px per m of depth of a point labelled inside but behind the
            camera (Eq. 12).
        loss_scale: scale (px) of the Cauchy loss on each point's residual (the
            reference's Ceres ``CauchyLoss(1)``).
        z_min: depth (m) in front of the camera below which a point is behind it.
    """

    alpha: float = 10.0
    loss_scale: float = 1.0
    z_min: float = Z_MIN


@dataclass
class TraceStage:
    """One LM stage of a traced solve: ``cost (T, I)`` float64 and ``poses
    (T, I, 4, 4)`` of every init before the first and after each iteration,
    and ``chosen``, the init the final pose came from (None: the final pose
    is not from this stage, e.g. a dead-zone stage whose poses lost)."""

    name: str
    cost: torch.Tensor
    poses: torch.Tensor
    chosen: int | None = 0


@dataclass
class SolverTrace:
    """:meth:`InverseProjectionSolver.trace`: the stages in order and the result
    (``pose (4, 4)``, ``cost ()``, ``success ()``)."""

    stages: list[TraceStage]
    result: SolverResult


# The solver's defaults: the cost and selection that tolerate label noise
# (benchmarks/RESULTS.md, "The configs' default"), declared here once.
ROBUST_OPTIONS = {
    "outside_residual": "min",
    "coarse_outside_residual": "sum",
    "selection": "consensus",
    "boundary_margin": 2.0,
}
# The paper's cost (Eq. 13-14, the sum residual, the lowest cost wins, no dead
# zone): ``InverseProjectionSolver(**PAPER_COST)``, the "Inv.Proj." rows of
# Tables 1 and 2; in a config, these four init_args.
PAPER_COST = {"outside_residual": "sum", "coarse_outside_residual": None, "selection": "cost", "boundary_margin": 0.0}


class InverseProjectionSolver(PoseSolver):
    """Pose from frustum labels by inverse camera projection (paper Sec. 5).

    The defaults of the cost and the selection are the label-noise-robust
    :data:`ROBUST_OPTIONS` (min outside residual after a coarse sum, consensus,
    a 2 m dead-zone hypothesis); ``**PAPER_COST`` gives the paper's solver.

    Args:
        dof: ``"2d"`` yaw about the camera's y axis + x, z translation (the paper's
            3-DoF, Table 1 "Inv.Proj. 2D"); ``"4dof"`` also frees y (the reference
            code's "2D"); ``"3d"`` full se(3) (Table 1 "Inv.Proj. 3D"), refined
            from the 2D solution.
        num_inits: LM starts per batch item (the paper's 60).
        translation_range: half range (m) of the camera centre in the point-cloud
            frame, per axis (x, y, z); random starts are drawn uniform in it.
        outside_residual: residual of a point labelled outside that projects
            inside: ``"sum"`` of its distances to the nearest u and v borders (the
            paper, Eq. 13-14) or the ``"min"`` of the two (continuous, and
            unbiased by label flips at the boundary; the default).
        coarse_outside_residual: ``outside_residual`` of the global search and the
            LM on the subsample (None: the same). ``"sum"`` (the default) with ``"min"``
            after it: the sum pulls along both axes and converges in fewer
            iterations, the min then refines (real KITTI, 5% flips: same
            success, 1.33x instead of 1.52x the paper solver's time).
        boundary_margin: a second hypothesis for classifiers whose errors gather
            near the frustum boundary (0: off). The refined inits are refined once
            more under residuals in metres (Cauchy 1 m, 1 m per m behind the
            camera) with this dead zone (m), so labels within
            ``boundary_margin`` of the side faces cannot pull the pose, and
            the final pose is chosen from both sets by a graded consensus: each
            label the pose reproduces exactly counts 1, each it reproduces within
            ``boundary_margin`` m counts ``schedule.boundary_weight`` more. Clean
            labels keep the exact solution (it reproduces every label at both
            tolerances); a band of flipped labels at the boundary, which pulls
            the exact solution off by metres, loses to the dead-zone solution.
            Needs ``selection="consensus"``. Default 2 m.
        grid_cells: take grid labels (``(B, N)`` long, the cell of a point labelled
            inside, -1 outside: the classifier's second head) instead of frustum
            labels, and require each point labelled inside to project into its
            own cell rather than anywhere in the image (a frustum per cell; the
            solver's name becomes ``InverseProjectionCells2D`` etc.).
        selection: how the winning init is picked, at the subsample-to-full
            hand-over and at the end: ``"cost"`` (the paper: lowest relaxed cost)
            or ``"consensus"`` (the default: most labels reproduced, the count of
            Eq. 8; ties go to the lower cost).
        seed: seed of the random starts and the subsample (one ``torch.Generator``
            per call, so a call is deterministic; every item of a batch gets the
            same draws, so an item's pose does not depend on its batch).
        schedule: iterations, subsample and search sizes of the stages
            (:class:`SolverSchedule`).
        frustum_cost: the cost's constants (:class:`FrustumCost`).

    Call with ``points (B, N, 3)``, ``labels (B, N)`` bool or probability of
    'inside', thresholded at 0.5 (grid cells, long, with ``grid_cells``),
    ``K (B, 3, 3)``, ``image_size (H, W)`` and optionally ``init_pose (B, 4, 4)``
    (e.g. a PnP result), added as one more candidate start. Degenerate items
    (non-finite input, fewer than ``schedule.min_points`` points, no point or
    every point labelled inside) get the identity, an infinite cost and
    ``success`` False.
    """

    def __init__(
        self,
        dof: Dof = "2d",
        num_inits: int = 60,
        translation_range: tuple[float, float, float] = (10.0, 0.0, 10.0),
        outside_residual: Outside = ROBUST_OPTIONS["outside_residual"],
        coarse_outside_residual: Outside | None = ROBUST_OPTIONS["coarse_outside_residual"],
        boundary_margin: float = ROBUST_OPTIONS["boundary_margin"],
        grid_cells: bool = False,
        selection: Selection = ROBUST_OPTIONS["selection"],
        seed: int = 0,
        schedule: SolverSchedule = SolverSchedule(),
        frustum_cost: FrustumCost = FrustumCost(),
    ) -> None:
        if dof not in FREE:
            raise SettingError(f"dof must be one of {sorted(FREE)}, got {dof!r}", self)
        if num_inits < 1:
            raise SettingError(f"num_inits must be >= 1, got {num_inits}", self)
        if outside_residual not in ("sum", "min"):
            raise SettingError(f"outside_residual must be 'sum' or 'min', got {outside_residual!r}", self)
        if coarse_outside_residual not in (None, "sum", "min"):
            raise SettingError(
                f"coarse_outside_residual must be None, 'sum' or 'min', got {coarse_outside_residual!r}", self
            )
        if boundary_margin < 0:
            raise SettingError(f"boundary_margin must be >= 0, got {boundary_margin}", self)
        if selection not in ("cost", "consensus"):
            raise SettingError(f"selection must be 'cost' or 'consensus', got {selection!r}", self)
        if boundary_margin > 0 and selection != "consensus":
            raise SettingError("boundary_margin picks its pose by consensus: set selection='consensus'", self)
        self.dof = dof
        self.num_inits = num_inits
        self.translation_range = tuple(float(r) for r in translation_range)
        self.outside_residual = outside_residual
        self.coarse_outside_residual = coarse_outside_residual
        self.boundary_margin = boundary_margin
        self.grid_cells = grid_cells
        self.label_kind = "grid" if grid_cells else "frustum"
        self.selection = selection
        self.seed = seed
        self.schedule = as_instance(schedule, SolverSchedule)
        self.frustum_cost = as_instance(frustum_cost, FrustumCost)

    @property
    def name(self) -> str:
        return f"InverseProjection{'Cells' if self.grid_cells else ''}{self.dof.upper()}"

    def local(self, radius: float) -> InverseProjectionSolver:
        """A copy whose global search covers only ``radius`` m around the
        identity on each axis (``translation_range`` capped at it), with the
        coarse grid's spacing and the random starts' density along an axis kept
        (``schedule.grid_size`` and ``num_inits`` scaled down with the range, at
        least 3 and 5): for a cloud already moved into the frame of an earlier
        estimate, a fraction of the full search's time. The copy keeps
        :attr:`name` (it is the same solver, searching less).
        ``radius`` at or above the range: the solver itself."""
        if not radius > 0:
            raise ValueError(f"radius must be > 0 m, got {radius}")
        widest = max(self.translation_range)
        if radius >= widest:
            return self
        shrink = radius / widest
        local = copy.copy(self)
        local.translation_range = tuple(min(r, radius) for r in self.translation_range)
        grid_size = self.schedule.grid_size
        if grid_size > 0:
            local.schedule = replace(self.schedule, grid_size=max(3, 2 * round((grid_size - 1) / 2 * shrink) + 1))
        local.num_inits = min(self.num_inits, max(5, math.ceil(self.num_inits * shrink)))
        return local

    def _problem(self, points, inside, K, image_size, cells=None, outside=None) -> FrustumProblem:
        """The problem of ``points (B, N, 3)``, ``inside (B, N)`` bool and grid
        ``cells (B, N)`` (None: frustum labels) in pixels, with ``outside``
        residual (None: ``outside_residual``)."""
        cost = self.frustum_cost
        bounds = None if cells is None else cell_bounds(cells, image_size, GRID_CELL)
        return FrustumProblem(
            points,
            inside,
            K,
            image_size,
            cost.alpha,
            cost.z_min,
            cost.loss_scale,
            outside or self.outside_residual,
            bounds,
        )

    def _loose_problem(self, points, inside, K, image_size) -> FrustumProblem:
        """The problem of the ``boundary_margin`` hypothesis: residuals in metres
        (Cauchy 1 m, 1 m per m behind the camera) with a dead zone of
        ``boundary_margin`` m, on frustum labels (with ``grid_cells``, inside =
        has a cell: a cell is a few pixels, far finer than the dead zone)."""
        z_min = self.frustum_cost.z_min
        return FrustumProblem(
            points,
            inside,
            K,
            image_size,
            1.0,
            z_min,
            1.0,
            self.outside_residual,
            metres=True,
            margin=self.boundary_margin,
        )

    def starts(
        self, points, inside, K, image_size, generator, init_pose=None, cells=None
    ) -> tuple[FrustumProblem, torch.Tensor]:
        """The global search: the subsample's problem and the ``num_inits`` best
        candidate starts ``(B, num_inits, 4, 4)`` float64 on it (``points (B, N, 3)``,
        ``inside (B, N)`` bool, ``K (B, 3, 3)``, grid ``cells (B, N)`` or None,
        drawing from ``generator``)."""
        B, N, _ = points.shape
        S = min(self.schedule.subsample, N)
        # One draw for the whole batch, so each item is solved exactly as it
        # would be alone (a batch of one): results do not depend on the batch
        # size, the batch's other items or how a DDP sampler splits the data.
        index = (
            torch.rand(1, N, generator=generator, dtype=points.dtype, device=points.device)
            .argsort(1)[:, :S]
            .expand(B, -1)
        )
        sub_points = points.gather(1, index[..., None].expand(-1, -1, 3))
        sub_inside = inside.gather(1, index)
        sub_cells = None if cells is None else cells.gather(1, index)
        sub = self._problem(sub_points, sub_inside, K, image_size, sub_cells, self.coarse_outside_residual)
        poses = candidate_poses(
            sub_points[..., [0, 2]],
            sub_inside,
            generator,
            self.translation_range,
            self.num_inits,
            self.schedule.grid_size,
            self.schedule.yaw_noise,
            init_pose,
        )
        if poses.shape[1] > self.num_inits:
            poses = gather_inits(poses, sub.cost(poses).topk(self.num_inits, dim=1, largest=False).indices)
        return sub, poses

    # The solve is not differentiable; kornia's Se3 (behind se3_exp) would
    # otherwise record a graph of every iteration.
    @torch.no_grad()
    def __call__(
        self,
        points: torch.Tensor,
        labels: torch.Tensor,
        K: torch.Tensor,
        image_size: tuple[int, int],
        init_pose: torch.Tensor | None = None,
    ) -> SolverResult:
        return self._solve(points, labels, K, image_size, init_pose)

    @torch.no_grad()
    def trace(
        self,
        points: torch.Tensor,
        labels: torch.Tensor,
        K: torch.Tensor,
        image_size: tuple[int, int],
    ) -> SolverTrace:
        """Solve one pair (``points (N, 3)``, ``labels (N,)``, ``K (3, 3)``) and keep
        every LM iteration of every init (the paper's Fig. 3): the same result as
        calling the solver on a batch of that one pair."""
        stages: list[TraceStage] = []
        result = self._solve(points[None], labels[None], K[None], image_size, None, stages)
        return SolverTrace(stages=stages, result=SolverResult(result.pose[0], result.cost[0], result.success[0]))

    def _solve(self, points, labels, K, image_size, init_pose, stages: list | None = None) -> SolverResult:
        B, N, _ = points.shape
        device = points.device
        schedule = self.schedule
        dtype = points.dtype if points.dtype.is_floating_point else torch.float32
        points = points.to(dtype)
        # grid labels: inside where a point has a cell (>= 0), and that cell
        cells = labels.long() if self.grid_cells else None
        inside = (labels >= 0).to(dtype) if self.grid_cells else labels.to(dtype)
        valid = self._valid(points, inside, K)
        # Degenerate items are solved on harmless stand-ins and overwritten below,
        # so nothing non-finite enters the batched arithmetic.
        points = torch.where(valid[:, None, None], points, torch.zeros_like(points))
        inside = valid[:, None] & (inside > 0.5)
        K = torch.where(valid[:, None, None], K.to(dtype), torch.eye(3, dtype=dtype, device=device))

        generator = torch.Generator(device).manual_seed(self.seed)
        # 2D keeps the camera centre at height 0 of the point-cloud frame.
        rx, ry, rz = (r + schedule.translation_margin for r in self.translation_range)
        bound = torch.tensor([rx, ry if self.dof != "2d" else 0.0, rz], dtype=torch.float64, device=device)

        def lm(problem, poses, dof, iterations, name):
            history = [] if stages is not None else None
            poses, cost = levenberg_marquardt(problem, poses, dof, iterations, bound, schedule.cost_tolerance, history)
            if stages is not None:
                stages.append(
                    TraceStage(name, torch.stack([c[0] for c, _ in history]), torch.stack([g[0] for _, g in history]))
                )
            return poses, cost

        # Stages 1-2: global search and 2D LM on a subsample.
        sub, poses = self.starts(points, inside, K, image_size, generator, init_pose, cells)
        poses, cost = lm(sub, poses, "2d", schedule.coarse_iterations, f"2D, {sub.points.shape[2]} points")

        # Stage 3: refine the best inits on all points, in 2D, then in `dof`.
        top = min(schedule.refine_top, poses.shape[1])
        best = selection_score(sub, poses, cost, self.selection).topk(top, dim=1, largest=False).indices
        poses = gather_inits(poses, best)
        full = self._problem(points, inside, K, image_size, cells)
        poses, cost = lm(full, poses, "2d", schedule.iterations, f"2D, all {N} points")
        if self.dof != "2d":
            poses, cost = lm(full, poses, self.dof, schedule.iterations, f"{self.dof.upper()}, all {N} points")

        score = selection_score(full, poses, cost, self.selection)
        if self.boundary_margin > 0:
            # Stage 4, the dead-zone hypothesis, from the best `boundary_top`
            # refined poses (by the exact count); its poses are costed on the
            # main problem and chosen by the graded consensus: minus
            # `boundary_weight` x the labels reproduced within the dead zone.
            loose = self._loose_problem(points, inside, K, image_size)
            order = score.argsort(1)[:, : schedule.boundary_top]
            name = f"{self.dof.upper()}, {self.boundary_margin:g} m dead zone"
            loose_poses, _ = lm(loose, gather_inits(poses, order), self.dof, schedule.boundary_iterations, name)
            loose_cost = full.cost(loose_poses)
            score = torch.cat([score, selection_score(full, loose_poses, loose_cost, self.selection)], 1)
            poses = torch.cat([poses, loose_poses], 1)
            cost = torch.cat([cost, loose_cost], 1)
            score = score - schedule.boundary_weight * loose.agreement(poses)
        winner = score.argmin(1)
        if stages is not None:
            # the chosen init in each stage: `winner` among the refined ones,
            # which came from the subsample's inits `best`, or among the
            # dead-zone poses, which started from the refined ones `order`
            chosen, refined, main = int(winner[0]), best.shape[1], stages
            if self.boundary_margin > 0:
                main, stages[-1].chosen = stages[:-1], None
                if chosen >= refined:
                    stages[-1].chosen = chosen - refined
                    chosen = int(order[0, chosen - refined])
            main[0].chosen = int(best[0, chosen])
            for stage in main[1:]:
                stage.chosen = chosen
        pose = poses[torch.arange(B, device=device), winner]
        cost = cost.gather(1, winner[:, None])[:, 0]
        success = valid & torch.isfinite(pose).flatten(1).all(1) & torch.isfinite(cost)
        eye = torch.eye(4, dtype=torch.float64, device=device)
        pose = torch.where(success[:, None, None], pose, eye)
        cost = torch.where(success, cost, torch.full_like(cost, math.inf))
        return SolverResult(pose=pose.to(dtype), cost=cost, success=success)

    def _valid(self, points: torch.Tensor, inside: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """``(B,)`` mask of items the solver can work on (see the class docstring)."""
        finite = torch.isfinite(points).flatten(1).all(1) & torch.isfinite(inside).all(1)
        finite = finite & torch.isfinite(K).flatten(1).all(1)
        n_inside = (inside > 0.5).sum(1)
        enough = points.shape[1] >= self.schedule.min_points
        return finite & enough & (n_inside > 0) & (n_inside < points.shape[1])
