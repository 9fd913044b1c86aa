"""Inverse camera projection (paper Sec. 5, Eq. 10-14): find the pose under which
the points labelled inside the frustum project into the image and the others
do not, by Levenberg-Marquardt on every initialisation of every batch item at once.

The pipeline follows what the solver prototype measured
(``shared/notes/solver-prototype.md``):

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
   from both sets by a graded label count (issue 9: flips within 2 m of the
   boundary pull the exact solution off by metres);
5. with ``inlier_threshold``, LM from the chosen pose on the points it agrees
   with (the others dropped), kept where the selection's score is no worse.

Residual, Jacobian and normal equations are fused: the Jacobian of each point's
residual is written analytically from the projection, and ``J^T W J``, ``J^T W r``
are batched matrix products, never autograd. The ``p x p`` systems are solved
in float64 with Marquardt damping (float32 normal equations go singular when
every residual is zero). The camera centre is kept within the configured range
(plus a margin): residuals are pixels, and a camera far away makes them all small.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Literal

import torch

from ..geometry import GRID_CELL, Z_MIN, grid_cell_centres, pose_from_centre, se3_exp, transform_points, upright_pose
from .base import PoseSolver, SolverResult

Dof = Literal["2d", "4dof", "3d"]
Loss = Literal["cauchy", "huber", "truncated", "l2"]
Selection = Literal["cost", "consensus"]
Outside = Literal["sum", "min"]
Units = Literal["pixels", "metres"]

# Columns of the left increment xi = [t, omega] (kornia's Se3 order) that each
# parametrisation frees: 2D is yaw about the camera's y axis plus x, z.
_FREE = {"2d": (0, 2, 4), "4dof": (0, 1, 2, 4), "3d": (0, 1, 2, 3, 4, 5)}


def _rho(s: torch.Tensor, loss: Loss, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Robust loss ``rho(s)`` of squared residuals ``s`` (px^2) with ``scale`` (px)
    and its derivative, the IRLS weight (as Ceres' loss functions: Cauchy
    ``c^2 log(1 + s / c^2)``; Huber; truncated quadratic ``min(s, c^2)``, whose
    outliers get no weight)."""
    c2 = scale * scale
    if loss == "l2":
        return s, torch.ones_like(s)
    if loss == "cauchy":
        return c2 * torch.log1p(s / c2), 1.0 / (1.0 + s / c2)
    inlier = s <= c2
    if loss == "huber":
        root = s.clamp_min(c2).sqrt()
        return torch.where(inlier, s, 2 * scale * root - c2), torch.where(inlier, 1.0, scale / root)
    if loss == "truncated":
        return torch.where(inlier, s, torch.full_like(s, c2)), inlier.to(s.dtype)
    raise ValueError(f"unknown loss {loss!r}")


class _Problem:
    """The points, labels and camera of one batch, broadcast against inits.

    ``points (B, N, 3)``, ``inside (B, N)`` probability of the label 'inside',
    ``weight (B, N)`` per-point weight, ``K (B, 3, 3)``. Poses are ``(B, I, 4, 4)``.
    """

    def __init__(
        self, points, inside, weight, K, image_size, alpha, z_min, loss, loss_scale, soft,
        max_behind=math.inf, outside="sum", metres=False, margin=0.0, bounds=None,
    ):  # fmt: skip
        self.points = points[:, None]  # (B, 1, N, 3) against (B, I, ...)
        self.inside = inside[:, None]
        self.weight = weight[:, None]
        self.soft = soft
        H, W = image_size
        self.H, self.W = float(H), float(W)
        k = K[:, None, None]  # (B, 1, 1, 3, 3)
        self.fx, self.s, self.cx = k[..., 0, 0], k[..., 0, 1], k[..., 0, 2]
        self.fy, self.cy = k[..., 1, 1], k[..., 1, 2]
        self.alpha, self.z_min, self.max_behind, self.outside = alpha, z_min, max_behind, outside
        self.metres, self.margin = metres, margin
        # per-point image box (u0, u1, v0, v1) a point labelled inside must
        # project into (its grid cell), (B, 1, N) each; None: the whole image
        self.bounds = None if bounds is None else tuple(b[:, None] for b in bounds)
        self.loss, self.loss_scale = loss, loss_scale

    def select(self, rows: torch.Tensor) -> "_Problem":
        """The problem of batch items ``rows (A,)`` (repeats allowed): one per active init."""
        view = copy.copy(self)
        for name in ("points", "inside", "weight", "fx", "s", "cx", "fy", "cy"):
            setattr(view, name, getattr(self, name)[rows])
        if self.bounds is not None:
            view.bounds = tuple(b[rows] for b in self.bounds)
        return view

    def _terms(self, X: torch.Tensor, grad: bool):
        """Residuals of both labels at camera-frame points ``X (B, I, N, 3)``.

        Returns ``(r1, c1), (r0, c0)`` with ``r (B, I, N)`` and, when ``grad``,
        ``c (B, I, N, 3)`` the residual's gradient with respect to ``X``.
        """
        x, y, z = X.unbind(-1)
        front = z > self.z_min
        zc = torch.where(front, z, torch.full_like(z, self.z_min))
        iz = 1.0 / zc
        u = (self.fx * x + self.s * y) * iz + self.cx
        v = self.fy * y * iz + self.cy
        W, H = self.W, self.H
        if self.metres:
            # A pixel distance to a border times depth / |K row| is the distance
            # (m) to that border's side plane: u = 0 is K[0] . X = z u = 0,
            # u = W is (K[0] - W K[2]) . X = z (u - W) = 0, the same for v.
            mu = zc / torch.where(u < W / 2, (self.fx**2 + self.s**2 + self.cx**2).sqrt(),
                                  (self.fx**2 + self.s**2 + (self.cx - W) ** 2).sqrt())  # fmt: skip
            mv = zc / torch.where(v < H / 2, (self.fy**2 + self.cy**2).sqrt(), (self.fy**2 + (self.cy - H) ** 2).sqrt())
        else:
            mu = mv = torch.ones_like(z)
        # Eq. 11-12, label inside: distance of the projection outside the borders,
        # plus alpha * depth behind the camera. Behind the camera the pixel terms
        # are dropped (they blow up as z -> 0-; the prototype's item 6), so only
        # the depth term, capped at max_behind px, pulls the point forward.
        u0, u1, v0, v1 = self.bounds if self.bounds is not None else (0.0, W, 0.0, H)
        out_u = (torch.relu(u0 - u) + torch.relu(u - u1)) * mu
        out_v = (torch.relu(v0 - v) + torch.relu(v - v1)) * mv
        behind = self.alpha * (self.z_min - z)
        capped = behind > self.max_behind
        r1 = torch.where(front, out_u + out_v, behind.clamp_max(self.max_behind))
        # Eq. 13-14, label outside, on the points that project inside the image
        # and in front of the camera: the distances to the nearest border of each
        # axis, summed (the paper), or the nearest of the two ("min": continuous
        # where a point leaves the image and as large as the inside residual of
        # a point just past the border, so flipped labels near the boundary
        # pull both ways alike; the prototype's item 5).
        seen = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        du, dv = u - W / 2, v - H / 2
        to_u, to_v = (W / 2 - du.abs()) * mu, (H / 2 - dv.abs()) * mv
        nearer_u = to_u <= to_v
        r0 = to_u + to_v if self.outside == "sum" else torch.where(nearer_u, to_u, to_v)
        r0 = torch.where(seen, r0, torch.zeros_like(u))
        raw1, raw0 = r1, r0
        if self.margin > 0:
            # dead zone: disagreements within `margin` of the boundary cost nothing
            r1, r0 = (r1 - self.margin).clamp_min(0), (r0 - self.margin).clamp_min(0)
        if not grad:
            return (r1, None), (r0, None)
        # Gradient of u, v with respect to X (pinhole with skew).
        zero = torch.zeros_like(u)
        u_X = torch.stack([self.fx * iz, self.s * iz, -(u - self.cx) * iz], -1)
        v_X = torch.stack([zero, self.fy * iz, -(v - self.cy) * iz], -1)
        a1 = ((u > u1).to(u.dtype) - (u < u0).to(u.dtype)) * front * mu
        b1 = ((v > v1).to(u.dtype) - (v < v0).to(u.dtype)) * front * mv
        c1 = a1[..., None] * u_X + b1[..., None] * v_X
        a0 = -torch.sign(du) * seen * mu
        b0 = -torch.sign(dv) * seen * mv
        if self.outside == "min":
            a0, b0 = a0 * nearer_u, b0 * ~nearer_u
        c0 = a0[..., None] * u_X + b0[..., None] * v_X
        if self.metres:
            # the depth factor of mu, mv: d(r_px z / n) / dz adds r / z
            c1[..., 2] = c1[..., 2] + torch.where(front, raw1 * iz, zero)
            c0[..., 2] = c0[..., 2] + raw0 * iz
        c1[..., 2] = torch.where(front, c1[..., 2], torch.where(capped, 0.0, -self.alpha))
        if self.margin > 0:
            c1, c0 = c1 * (r1 > 0)[..., None], c0 * (r0 > 0)[..., None]
        return (r1, c1), (r0, c0)

    def _residuals(self, X: torch.Tensor, grad: bool) -> list[tuple]:
        """Weighted residual terms ``[(r, c, w), ...]`` at ``X (B, I, N, 3)``: one
        term with hard labels (each point's own label), two with soft labels
        (inside and outside, weighted by the probability of each)."""
        (r1, c1), (r0, c0) = self._terms(X, grad)
        if self.soft:
            return [(r1, c1, self.weight * self.inside), (r0, c0, self.weight * (1.0 - self.inside))]
        hard = self.inside > 0.5
        r = torch.where(hard, r1, r0)
        c = torch.where(hard[..., None], c1, c0) if grad else None
        return [(r, c, self.weight)]

    def cost(self, G: torch.Tensor) -> torch.Tensor:
        """Cost ``(B, I)`` of poses ``G (B, I, 4, 4)``: ``0.5 sum w rho(r^2)`` (Ceres' units)."""
        X = transform_points(G.to(self.points.dtype), self.points)
        cost = 0.0
        for r, _, w in self._residuals(X, grad=False):
            cost = cost + 0.5 * (w * _rho(r * r, self.loss, self.loss_scale)[0]).sum(-1)
        return cost.to(torch.float64)

    def own_residual(self, G: torch.Tensor) -> torch.Tensor:
        """Residual ``(B, I, N)`` of each point's own (thresholded) label at the
        poses ``G (B, I, 4, 4)``, before weights and loss."""
        X = transform_points(G.to(self.points.dtype), self.points)
        (r1, _), (r0, _) = self._terms(X, grad=False)
        return torch.where(self.inside > 0.5, r1, r0)

    def agreement(self, G: torch.Tensor) -> torch.Tensor:
        """Weighted count ``(B, I)`` of points whose label the poses ``G (B, I, 4, 4)``
        reproduce: the paper's Eq. 8 objective, the number of correct frustum labels."""
        # A point is explained when the residual of its own label is zero: one
        # labelled inside projects inside, in front (within the margin), one
        # labelled outside does not.
        explained = self.own_residual(G) == 0
        return (self.weight * explained).sum(-1).to(torch.float64)

    def normal_equations(self, G: torch.Tensor, free: tuple[int, ...]):
        """Cost ``(B, I)``, ``J^T W J (B, I, p, p)`` and ``J^T W r (B, I, p)`` in
        float64 for the left increment ``xi[free]`` of ``G (B, I, 4, 4)``."""
        X = transform_points(G.to(self.points.dtype), self.points)
        x, y, z = X.unbind(-1)
        cost, JtJ, JtR = 0.0, 0.0, 0.0
        for r, c, w in self._residuals(X, grad=True):
            rho, irls = _rho(r * r, self.loss, self.loss_scale)
            cost = cost + 0.5 * (w * rho).sum(-1)
            # d r / d xi for X' = exp(xi) X: translation t_k -> c_k, rotation
            # omega -> X x c; only the free columns are formed.
            cx, cy, cz = c.unbind(-1)
            columns = {0: cx, 1: cy, 2: cz, 3: y * cz - z * cy, 4: z * cx - x * cz, 5: x * cy - y * cx}
            J = torch.stack([columns[k] for k in free], -1)
            wJ = (w * irls)[..., None] * J
            JtJ = JtJ + wJ.transpose(-1, -2) @ J
            JtR = JtR + (wJ.transpose(-1, -2) @ r[..., None])[..., 0]
        return cost.to(torch.float64), JtJ.to(torch.float64), JtR.to(torch.float64)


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


def _bound_centre(G: torch.Tensor, bound: torch.Tensor) -> torch.Tensor:
    """Clamp the camera centre ``-R^T t`` of ``G (*, 4, 4)`` into ``[-bound, bound]`` (3,)."""
    R, t = G[..., :3, :3], G[..., :3, 3:]
    centre = -(R.transpose(-1, -2) @ t)[..., 0]
    centre = torch.maximum(torch.minimum(centre, bound), -bound)
    G = G.clone()
    G[..., :3, 3] = -(R @ centre[..., None])[..., 0]
    return G


@torch.no_grad()
def levenberg_marquardt(
    problem: _Problem,
    G: torch.Tensor,
    dof: Dof,
    iterations: int,
    bound: torch.Tensor,
    cost_tolerance: float,
    history: list | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimise ``problem``'s cost from poses ``G (B, I, 4, 4)`` float64, every
    init at once; returns the final poses and their costs ``(B, I)``.

    With ``history`` (a list), appends ``(cost (B, I), poses (B, I, 4, 4))`` before
    the first iteration and after each one (inits that stopped keep their values).

    Each iteration evaluates the cost and normal equations once, at the trial
    pose, and keeps them if the step lowered the cost. An init stops when a step
    gains less than 1e-4 relative or when its damping explodes; every init of an
    item stops once one of them has a cost under ``cost_tolerance`` (with exact
    labels the cost is exactly zero on a region around the truth, where a
    relative test never fires).
    """
    free = _FREE[dof]
    p = len(free)
    cost, A, b = problem.normal_equations(G, free)
    lam = torch.full_like(cost, 1e-3)
    G = G.clone()
    active = ~(cost <= cost_tolerance).any(-1, keepdim=True).expand_as(cost).clone()
    eye = torch.eye(p, dtype=torch.float64, device=G.device)
    if history is not None:
        history.append((cost.clone(), G.clone()))
    for _ in range(iterations):
        # Only the active inits are evaluated, each as its own batch item.
        rows, cols = active.nonzero(as_tuple=True)
        if rows.numel() == 0:
            break
        A_a, b_a, lam_a, cost_a = A[rows, cols], b[rows, cols], lam[rows, cols], cost[rows, cols]
        diag = A_a.diagonal(dim1=-2, dim2=-1)
        # Marquardt scaling plus a floor so an all-zero plateau stays solvable.
        damping = lam_a[:, None] * (diag + 1e-9 * diag.mean(-1, keepdim=True) + 1e-12)
        step = -torch.linalg.solve(A_a + damping[..., None] * eye, b_a)
        xi = torch.zeros(len(rows), 6, dtype=torch.float64, device=G.device)
        xi[:, list(free)] = step
        G_try = _bound_centre(se3_exp(xi) @ G[rows, cols], bound)
        cost_try, A_try, b_try = (t[:, 0] for t in problem.select(rows).normal_equations(G_try[:, None], free))
        accept = cost_try < cost_a
        gain = (cost_a - cost_try) / cost_a.clamp_min(1e-30)
        G[rows, cols] = torch.where(accept[:, None, None], G_try, G[rows, cols])
        A[rows, cols] = torch.where(accept[:, None, None], A_try, A_a)
        b[rows, cols] = torch.where(accept[:, None], b_try, b_a)
        cost[rows, cols] = torch.where(accept, cost_try, cost_a)
        lam[rows, cols] = torch.where(accept, lam_a / 3, lam_a * 4).clamp(1e-9, 1e9)
        active[rows, cols] = ~(accept & (gain < 1e-4)) & (lam[rows, cols] < 1e8)
        # Once one init of an item explains every label, the item is solved
        # (prototype: no loss of success, 2.7x faster).
        active = active & ~(cost <= cost_tolerance).any(-1, keepdim=True)
        if history is not None:
            history.append((cost.clone(), G.clone()))
    return G, cost


def _yaw_towards(inside_xz: torch.Tensor, weight: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Yaw ``(B, M)`` of cameras at ``centres (B, M, 2)`` (point-cloud x, z) that look
    along the mean direction of the points ``inside_xz (B, S, 2)`` weighted by
    ``weight (B, S)`` (their probability of being inside)."""
    d = inside_xz[:, None] - centres[:, :, None]  # (B, M, S, 2)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    mean = (d * weight[:, None, :, None]).sum(-2)
    # The optical axis of yaw a in the point-cloud frame is R_y(a)^T e_z = (-sin a, cos a).
    return torch.atan2(-mean[..., 0], mean[..., 1])


# The label-noise-robust options of configs/kitti.yaml and configs/oxford.yaml
# (benchmarks/RESULTS.md, "The configs' default"; tests/test_cli.py checks the
# configs agree).
ROBUST_OPTIONS = {"outside_residual": "min", "coarse_outside_residual": "sum", "selection": "consensus", "boundary_margin": 2.0}


class InverseProjectionSolver(PoseSolver):
    """Pose from frustum labels by inverse camera projection (paper Sec. 5).

    Args:
        dof: ``"2d"`` yaw about the camera's y axis + x, z translation (the paper's
            3-DoF, Table 1 "Inv.Proj. 2D"); ``"4dof"`` also frees y (the reference
            code's "2D"); ``"3d"`` full se(3) (Table 1 "Inv.Proj. 3D"), refined
            from the 2D solution.
        num_inits: LM starts per batch item (the paper's 60).
        grid_size: camera centres per axis of the coarse global grid (0: the
            paper's random starts only). Grid and random candidates are scored on
            the subsample and the best ``num_inits`` start LM.
        translation_range: half range (m) of the camera centre in the point-cloud
            frame, per axis (x, y, z); random starts are drawn uniform in it.
        translation_margin: the centre is bounded to the range plus this margin (m).
        yaw_noise: std (rad) of the noise added to the initial yaw of random starts.
        alpha: weight of the depth of a point labelled inside but behind the
            camera (Eq. 12): px per m (default 10), or m per m with
            ``residual_units="metres"`` (default 1).
        loss: robust loss on each point's residual (``"cauchy"``, as the reference's
            Ceres ``CauchyLoss``, or ``"l2"``).
        loss_scale: scale (px, or m with ``residual_units="metres"``) of the robust loss.
        outside_residual: residual of a point labelled outside that projects
            inside: ``"sum"`` of its distances to the nearest u and v borders (the
            paper, Eq. 13-14) or the ``"min"`` of the two (continuous, and
            unbiased by label flips at the boundary).
        coarse_outside_residual: ``outside_residual`` of the global search and the
            LM on the subsample (None: the same). ``"sum"`` with ``"min"``
            after it: the sum pulls along both axes and converges in fewer
            iterations, the min then refines (real KITTI, 5% flips: same
            success, 1.33x instead of 1.52x the paper solver's time).
        residual_units: ``"pixels"`` (the paper: distances in the image plane) or
            ``"metres"``: each pixel distance to a border times depth / |K row|,
            which is the point's distance to that border's side plane of the
            frustum. A point near the camera just outside the view is then
            near the boundary, as it is in space, instead of hundreds of pixels
            away; ``loss_scale`` is then in metres.
        margin: dead zone (in ``residual_units``) of every residual: a label
            the pose contradicts by less than this costs nothing and counts as
            explained, for classifiers that cannot resolve the boundary any
            better (``residual_units="metres", margin=2`` ignores disagreements
            within 2 m of the frustum's side planes).
        boundary_margin: a second hypothesis for classifiers whose errors gather
            near the frustum boundary (0: off). The refined inits are refined once
            more under residuals in metres with this dead zone (m), so labels
            within ``boundary_margin`` of the side faces cannot pull the pose, and
            the final pose is chosen from both sets by a graded consensus: each
            label the pose reproduces exactly counts 1, each it reproduces within
            ``boundary_margin`` m counts ``boundary_weight`` more. Clean labels
            keep the exact solution (it reproduces every label at both
            tolerances); a band of flipped labels at the boundary, which pulls
            the exact solution off by metres, loses to the dead-zone solution.
            Needs ``selection="consensus"``.
        boundary_weight: weight of a label reproduced within ``boundary_margin``
            (1.5: 1 let random flips pick the dead-zone pose less often but lost
            boundary-band frames, 2-5 lost random-10% frames; benchmarks/RESULTS.md).
        boundary_iterations: LM iterations of the dead-zone refinement.
        boundary_top: how many of the refined poses (best first) it starts from.
        inlier_threshold: a final refinement (0: off): LM from the chosen pose
            on only the points it agrees with, those whose own-label residual
            there is at most this (in ``residual_units``), so labels it
            contradicts by more stop pulling; kept where the selection's
            score does not get worse.
        grid_cells: take grid labels (``(B, N)`` long, the cell of a point labelled
            inside, -1 outside: the classifier's second head) instead of frustum
            labels, and require each point labelled inside to project into its
            own cell rather than anywhere in the image (a frustum per cell; the
            solver's name becomes ``InverseProjectionCells2D`` etc.).
        cell: grid cell size (px) of those labels.
        cell_dilation: each cell's box grows by this many px on every side.
        max_behind: cap (px) of that behind-the-camera term, so a few points
            labelled inside by mistake far behind the camera cannot dominate.
        soft_labels: use ``labels`` as probabilities of 'inside' (each point costs
            ``p rho(r_inside^2) + (1 - p) rho(r_outside^2)``) instead of thresholding
            them at 0.5.
        confidence_weights: weight each point by its label's confidence ``|2 p - 1|``,
            so uncertain labels count less.
        selection: how the winning init is picked, at the subsample-to-full
            hand-over and at the end: ``"cost"`` (the paper: lowest relaxed cost)
            or ``"consensus"`` (most labels reproduced, the count of Eq. 8; ties
            go to the lower cost).
        subsample: points per batch item for the global search and the first LM.
        coarse_iterations: LM iterations on the subsample.
        refine_top: best inits refined on all points.
        iterations: LM iterations on all points (per parametrisation).
        cost_tolerance: an init stops once its cost is below this (Ceres units).
        min_points: fewer points than this is a degenerate input.
        z_min: depth (m) in front of the camera below which a point is behind it.
        seed: seed of the random starts and the subsample (one ``torch.Generator``
            per call, so a call is deterministic; every item of a batch gets the
            same draws, so an item's pose does not depend on its batch).

    Call with ``points (B, N, 3)``, ``labels (B, N)`` bool or probability (grid
    cells, long, with ``grid_cells``), ``K (B, 3, 3)``, ``image_size (H, W)`` and optionally ``init_pose (B, 4, 4)``
    (e.g. a PnP result), added as one more candidate start. Degenerate items
    (non-finite input, fewer than ``min_points`` points, no point or every point
    labelled inside) get the identity, an infinite cost and ``success`` False.
    """

    def __init__(
        self,
        dof: Dof = "2d",
        num_inits: int = 60,
        grid_size: int = 21,
        translation_range: tuple[float, float, float] = (10.0, 0.0, 10.0),
        translation_margin: float = 2.0,
        yaw_noise: float = 0.3,
        alpha: float | None = None,
        loss: Loss = "cauchy",
        loss_scale: float = 1.0,
        outside_residual: Outside = "sum",
        coarse_outside_residual: Outside | None = None,
        residual_units: Units = "pixels",
        margin: float = 0.0,
        boundary_margin: float = 0.0,
        boundary_weight: float = 1.5,
        boundary_iterations: int = 10,
        boundary_top: int = 2,
        inlier_threshold: float = 0.0,
        grid_cells: bool = False,
        cell: int = GRID_CELL,
        cell_dilation: float = 0.0,
        max_behind: float = math.inf,
        soft_labels: bool = False,
        confidence_weights: bool = False,
        selection: Selection = "cost",
        subsample: int = 2048,
        coarse_iterations: int = 30,
        refine_top: int = 5,
        iterations: int = 20,
        cost_tolerance: float = 1e-3,
        min_points: int = 10,
        z_min: float = Z_MIN,
        seed: int = 0,
    ) -> None:
        if dof not in _FREE:
            raise ValueError(f"dof must be one of {sorted(_FREE)}, got {dof!r}")
        if num_inits < 1:
            raise ValueError(f"num_inits must be >= 1, got {num_inits}")
        self.dof = dof
        self.num_inits = num_inits
        self.grid_size = grid_size
        self.translation_range = tuple(float(r) for r in translation_range)
        self.translation_margin = translation_margin
        self.yaw_noise = yaw_noise
        if residual_units not in ("pixels", "metres"):
            raise ValueError(f"residual_units must be 'pixels' or 'metres', got {residual_units!r}")
        self.residual_units = residual_units
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        self.margin = margin
        if boundary_margin < 0 or boundary_weight < 0:
            raise ValueError(f"boundary_margin and boundary_weight must be >= 0, got {boundary_margin}, {boundary_weight}")
        self.boundary_margin = boundary_margin
        self.boundary_weight = boundary_weight
        if boundary_iterations < 1 or boundary_top < 1:
            raise ValueError(f"boundary_iterations and boundary_top must be >= 1, got {boundary_iterations}, {boundary_top}")
        self.boundary_iterations = boundary_iterations
        self.boundary_top = boundary_top
        if inlier_threshold < 0:
            raise ValueError(f"inlier_threshold must be >= 0, got {inlier_threshold}")
        self.inlier_threshold = inlier_threshold
        if grid_cells and (residual_units != "pixels" or soft_labels):
            raise ValueError("grid_cells works with residual_units='pixels' and hard labels")
        self.grid_cells = grid_cells
        self.label_kind = "grid" if grid_cells else "frustum"
        self.cell = cell
        self.cell_dilation = cell_dilation
        self.alpha = alpha if alpha is not None else (10.0 if residual_units == "pixels" else 1.0)
        self.loss = loss
        self.loss_scale = loss_scale
        if outside_residual not in ("sum", "min"):
            raise ValueError(f"outside_residual must be 'sum' or 'min', got {outside_residual!r}")
        self.outside_residual = outside_residual
        if coarse_outside_residual not in (None, "sum", "min"):
            raise ValueError(f"coarse_outside_residual must be None, 'sum' or 'min', got {coarse_outside_residual!r}")
        self.coarse_outside_residual = coarse_outside_residual
        self.max_behind = max_behind
        self.soft_labels = soft_labels
        self.confidence_weights = confidence_weights
        if selection not in ("cost", "consensus"):
            raise ValueError(f"selection must be 'cost' or 'consensus', got {selection!r}")
        if boundary_margin > 0 and selection != "consensus":
            raise ValueError("boundary_margin picks its pose by consensus: set selection='consensus'")
        self.selection = selection
        self.subsample = subsample
        self.coarse_iterations = coarse_iterations
        self.refine_top = refine_top
        self.iterations = iterations
        self.cost_tolerance = cost_tolerance
        self.min_points = min_points
        self.z_min = z_min
        self.seed = seed

    @property
    def name(self) -> str:
        return f"InverseProjection{'Cells' if self.grid_cells else ''}{self.dof.upper()}"

    def local(self, radius: float) -> "InverseProjectionSolver":
        """A copy whose global search covers only ``radius`` m around the
        identity on each axis (``translation_range`` capped at it), with the
        coarse grid's spacing and the random starts' density along an axis kept
        (``grid_size`` and ``num_inits`` scaled down with the range, at least
        3 and 5): for a cloud already moved into the frame of an earlier
        estimate, a fraction of the full search's time. The copy keeps
        :attr:`config` and :attr:`name` (it is the same solver, searching less).
        ``radius`` at or above the range: the solver itself."""
        if not radius > 0:
            raise ValueError(f"radius must be > 0 m, got {radius}")
        widest = max(self.translation_range)
        if radius >= widest:
            return self
        shrink = radius / widest
        local = copy.copy(self)
        local.translation_range = tuple(min(r, radius) for r in self.translation_range)
        if self.grid_size > 0:
            local.grid_size = max(3, 2 * round((self.grid_size - 1) / 2 * shrink) + 1)
        local.num_inits = min(self.num_inits, max(5, math.ceil(self.num_inits * shrink)))
        return local

    def _problem(self, points, inside, weight, K, image_size, cells=None, outside=None) -> _Problem:
        return _Problem(
            points, inside, weight, K, image_size, self.alpha, self.z_min, self.loss, self.loss_scale,
            self.soft_labels, self.max_behind, outside or self.outside_residual, self.residual_units == "metres", self.margin,
            None if cells is None else self._cell_bounds(cells, image_size),
        )  # fmt: skip

    def _loose_problem(self, points, inside, weight, K, image_size) -> _Problem:
        """The problem of the ``boundary_margin`` hypothesis: residuals in metres
        (Cauchy 1 m) with a dead zone of ``boundary_margin`` m, on frustum labels
        (with ``grid_cells``, inside = has a cell: a cell is a few pixels, far
        finer than the dead zone)."""
        return _Problem(
            points, inside, weight, K, image_size, 1.0, self.z_min, self.loss, 1.0, False,
            self.max_behind, self.outside_residual, True, self.boundary_margin,
        )  # fmt: skip

    def _cell_bounds(self, cells: torch.Tensor, image_size: tuple[int, int]) -> tuple[torch.Tensor, ...]:
        """Image boxes ``(u0, u1, v0, v1)``, each ``(B, N)``, of grid ``cells (B, N)``
        grown by ``cell_dilation`` px and clipped to the image; the whole image
        where a point has no cell."""
        H, W = image_size
        has = cells >= 0
        centre = grid_cell_centres(cells.clamp_min(0), image_size, self.cell)
        half = self.cell / 2 + self.cell_dilation
        u0 = torch.where(has, centre[..., 0] - half, 0.0).clamp_min(0.0)
        u1 = torch.where(has, centre[..., 0] + half, float(W)).clamp_max(float(W))
        v0 = torch.where(has, centre[..., 1] - half, 0.0).clamp_min(0.0)
        v1 = torch.where(has, centre[..., 1] + half, float(H)).clamp_max(float(H))
        return u0, u1, v0, v1

    def _candidates(self, xz, inside, generator, init_pose):
        """Candidate start poses ``(B, M, 4, 4)`` float64: grid and random camera
        centres, each looking along the mean direction of the points labelled
        inside (seen from that centre), plus ``init_pose`` if given."""
        B = xz.shape[0]
        opts = dict(dtype=xz.dtype, device=xz.device)
        rx, rz = self.translation_range[0], self.translation_range[2]
        # Every draw has a leading 1, shared by the batch: an item's starts do
        # not depend on which items it is solved with (see `starts`).
        centres = [((torch.rand(1, self.num_inits, 2, generator=generator, **opts) * 2 - 1) * xz.new_tensor([rx, rz])).expand(B, -1, -1)]
        if self.grid_size > 0:
            gx = torch.linspace(-rx, rx, self.grid_size, **opts)
            gz = torch.linspace(-rz, rz, self.grid_size, **opts)
            grid = torch.stack(torch.meshgrid(gx, gz, indexing="ij"), -1).reshape(1, -1, 2).expand(B, -1, -1)
            centres.append(grid)
        centres = torch.cat(centres, 1)
        yaw = _yaw_towards(xz, inside if self.soft_labels else (inside > 0.5).to(xz.dtype), centres)
        noise = torch.randn(1, self.num_inits, generator=generator, **opts).expand(B, -1) * self.yaw_noise
        yaw = yaw + torch.cat([noise, torch.zeros_like(yaw[:, self.num_inits :])], 1)
        poses = pose_from_centre(yaw.double(), centres.double())
        if init_pose is not None:
            # the given pose projected onto the 2D family: its heading and its centre's x, z
            poses = torch.cat([poses, upright_pose(init_pose.double())[:, None]], 1)
        return poses

    def starts(self, points, inside, K, image_size, generator, init_pose=None, cells=None) -> tuple[_Problem, torch.Tensor]:
        """The global search: the subsample's problem and the ``num_inits`` best
        candidate starts ``(B, num_inits, 4, 4)`` float64 on it (``points (B, N, 3)``,
        ``inside (B, N)``, ``K (B, 3, 3)``, grid ``cells (B, N)`` or None, drawing
        from ``generator``)."""
        B, N, _ = points.shape
        S = min(self.subsample, N)
        # One draw for the whole batch, so each item is solved exactly as it
        # would be alone (a batch of one): results do not depend on the batch
        # size, the batch's other items or how a DDP sampler splits the data.
        index = torch.rand(1, N, generator=generator, dtype=points.dtype, device=points.device).argsort(1)[:, :S].expand(B, -1)
        sub_points = points.gather(1, index[..., None].expand(-1, -1, 3))
        sub_inside = inside.gather(1, index)
        sub_cells = None if cells is None else cells.gather(1, index)
        sub = self._problem(sub_points, sub_inside, self._weight(sub_inside), K, image_size, sub_cells, self.coarse_outside_residual)
        poses = self._candidates(sub_points[..., [0, 2]], sub_inside, generator, init_pose)
        if poses.shape[1] > self.num_inits:
            best = sub.cost(poses).topk(self.num_inits, dim=1, largest=False).indices
            poses = poses.gather(1, best[..., None, None].expand(-1, -1, 4, 4))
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
        dtype = points.dtype if points.dtype.is_floating_point else torch.float32
        points = points.to(dtype)
        # grid labels: inside where a point has a cell (>= 0), and that cell
        cells = labels.long() if self.grid_cells else None
        inside = (labels >= 0).to(dtype) if self.grid_cells else labels.to(dtype)
        valid = self._valid(points, inside, K)
        # Degenerate items are solved on harmless stand-ins and overwritten below,
        # so nothing non-finite enters the batched arithmetic.
        points = torch.where(valid[:, None, None], points, torch.zeros_like(points))
        inside = torch.where(valid[:, None], inside, torch.zeros_like(inside))
        K = torch.where(valid[:, None, None], K.to(dtype), torch.eye(3, dtype=dtype, device=device))
        weight = self._weight(inside)

        generator = torch.Generator(device).manual_seed(self.seed)
        # 2D keeps the camera centre at height 0 of the point-cloud frame.
        rx, ry, rz = (r + self.translation_margin for r in self.translation_range)
        bound = torch.tensor([rx, ry if self.dof != "2d" else 0.0, rz], dtype=torch.float64, device=device)

        def lm(problem, poses, dof, iterations, name):
            history = [] if stages is not None else None
            poses, cost = levenberg_marquardt(problem, poses, dof, iterations, bound, self.cost_tolerance, history)
            if stages is not None:
                stages.append(TraceStage(name, torch.stack([c[0] for c, _ in history]), torch.stack([g[0] for _, g in history])))
            return poses, cost

        # Stages 1-2: global search and 2D LM on a subsample.
        sub, poses = self.starts(points, inside, K, image_size, generator, init_pose, cells)
        poses, cost = lm(sub, poses, "2d", self.coarse_iterations, f"2D, {sub.points.shape[2]} points")

        # Stage 3: refine the best inits on all points, in 2D, then in `dof`.
        top = min(self.refine_top, poses.shape[1])
        best = self._score(sub, poses, cost).topk(top, dim=1, largest=False).indices
        poses = poses.gather(1, best[..., None, None].expand(-1, -1, 4, 4))
        full = self._problem(points, inside, weight, K, image_size, cells)
        poses, cost = lm(full, poses, "2d", self.iterations, f"2D, all {N} points")
        if self.dof != "2d":
            poses, cost = lm(full, poses, self.dof, self.iterations, f"{self.dof.upper()}, all {N} points")

        loose = None
        score = self._score(full, poses, cost)
        if self.boundary_margin > 0:
            # The dead-zone hypothesis, from the best `boundary_top` refined
            # poses (by the exact count); its poses are costed on the main
            # problem and chosen by the graded consensus.
            loose = self._loose_problem(points, inside, weight, K, image_size)
            order = score.argsort(1)[:, : self.boundary_top]
            starts = poses.gather(1, order[..., None, None].expand(-1, -1, 4, 4))
            loose_poses, _ = lm(loose, starts, self.dof, self.boundary_iterations, f"{self.dof.upper()}, {self.boundary_margin:g} m dead zone")
            loose_cost = full.cost(loose_poses)
            score = torch.cat([score, self._score(full, loose_poses, loose_cost)], 1)
            poses = torch.cat([poses, loose_poses], 1)
            cost = torch.cat([cost, loose_cost], 1)
        winner = self._final_score(full, loose, poses, cost, score).argmin(1)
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
        if self.inlier_threshold > 0:
            pose, cost = self._refine_on_inliers(full, loose, pose, cost, lm)
            if stages is not None:
                stages[-1].chosen = 0
        success = valid & torch.isfinite(pose).flatten(1).all(1) & torch.isfinite(cost)
        eye = torch.eye(4, dtype=torch.float64, device=device)
        pose = torch.where(success[:, None, None], pose, eye)
        cost = torch.where(success, cost, torch.full_like(cost, math.inf))
        return SolverResult(pose=pose.to(dtype), cost=cost, success=success)

    def _refine_on_inliers(self, full: _Problem, loose: _Problem | None, pose: torch.Tensor, cost: torch.Tensor, lm):
        """LM from the chosen ``pose (B, 4, 4)`` on the points whose own-label
        residual there is at most ``inlier_threshold``, the others dropped; the
        refined pose is kept where its score (the selection's) is no worse."""
        G = pose[:, None]
        inlier = full.own_residual(G) <= self.inlier_threshold
        kept = copy.copy(full)
        kept.weight = full.weight * inlier
        refined, _ = lm(kept, G, self.dof, self.iterations, f"{self.dof.upper()}, inliers (<= {self.inlier_threshold:g})")
        refined_cost = full.cost(refined)
        better = (self._final_score(full, loose, refined, refined_cost) <= self._final_score(full, loose, G, cost[:, None]))[:, 0]
        pose = torch.where(better[:, None, None], refined[:, 0], pose)
        cost = torch.where(better, refined_cost[:, 0], cost)
        return pose, cost

    def _final_score(
        self, full: _Problem, loose: _Problem | None, poses: torch.Tensor, cost: torch.Tensor, score: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Lower is better ``(B, I)``: :meth:`_score` (``score`` where already
        computed), and with the ``boundary_margin`` hypothesis's problem ``loose``,
        minus ``boundary_weight`` x the labels reproduced within its dead zone
        (the graded consensus)."""
        score = self._score(full, poses, cost) if score is None else score
        return score if loose is None else score - self.boundary_weight * loose.agreement(poses)

    def _weight(self, inside: torch.Tensor) -> torch.Tensor:
        return (2 * inside - 1).abs() if self.confidence_weights else torch.ones_like(inside)

    def _score(self, problem: _Problem, poses: torch.Tensor, cost: torch.Tensor) -> torch.Tensor:
        """Lower is better ``(B, I)``: the cost, or minus the Eq. 8 count (cost breaks ties)."""
        if self.selection == "cost":
            return cost
        # cost / (1 + cost) < 1 orders ties without outweighing one label.
        return -problem.agreement(poses) + cost / (1 + cost)

    def _valid(self, points: torch.Tensor, inside: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """``(B,)`` mask of items the solver can work on (see the class docstring)."""
        finite = torch.isfinite(points).flatten(1).all(1) & torch.isfinite(inside).all(1)
        finite = finite & torch.isfinite(K).flatten(1).all(1)
        n_inside = (inside > 0.5).sum(1)
        enough = points.shape[1] >= self.min_points
        return finite & enough & (n_inside > 0) & (n_inside < points.shape[1])
