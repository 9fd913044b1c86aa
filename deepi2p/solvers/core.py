"""The inverse-projection solver's functional core (paper Sec. 5, Eq. 10-14).

Pure tensor functions, batched over every initialisation of every item:

- :func:`frustum_residuals`: each point's residual for the label 'inside' and
  for 'outside' at camera-frame points, with their gradients (analytic, never
  autograd); :func:`pose_jacobian` turns a gradient into the Jacobian of the
  left se(3) increment; :func:`cauchy` is the robust loss;
- :class:`FrustumProblem`: one batch's points, labels and camera, with the
  cost, the normal equations and the Eq. 8 label count of poses;
- :func:`levenberg_marquardt`: LM from ``(B, I)`` poses at once;
- :func:`candidate_poses`: the starts, camera centres on a grid plus random
  ones, each looking along the mean direction of the points labelled inside.

Poses are ``(B, I, 4, 4)`` (point-cloud frame -> camera frame), float64.
"""

from __future__ import annotations

import copy
from typing import Literal

import torch

from ..geometry import (
    grid_cell_centres,
    pose_from_centre,
    se3_exp,
    transform_points,
    upright_pose,
)

Dof = Literal["2d", "4dof", "3d"]
Outside = Literal["sum", "min"]
Selection = Literal["cost", "consensus"]

# Columns of the left increment xi = [t, omega] (kornia's Se3 order) that each
# parametrisation frees: 2D is yaw about the camera's y axis plus x, z.
FREE = {"2d": (0, 2, 4), "4dof": (0, 1, 2, 4), "3d": (0, 1, 2, 3, 4, 5)}


def cauchy(s: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Cauchy loss ``c^2 log(1 + s / c^2)`` of squared residuals ``s (*)`` with
    scale ``c`` (as Ceres' ``CauchyLoss``) and its derivative, the IRLS weight ``(*)``.

    >>> rho, weight = cauchy(torch.tensor([0.0, 3.0]), 1.0)
    >>> rho.tolist(), weight.tolist()  # log(4) = 1.386...
    ([0.0, 1.3862943649291992], [1.0, 0.25])
    """
    c2 = scale * scale
    return c2 * torch.log1p(s / c2), 1.0 / (1.0 + s / c2)


def frustum_residuals(
    X: torch.Tensor,
    K: torch.Tensor,
    image_size: tuple[int, int],
    alpha: float,
    z_min: float,
    outside: Outside = "sum",
    bounds: tuple[torch.Tensor, ...] | None = None,
    metres: bool = False,
    margin: float = 0.0,
    grad: bool = False,
) -> tuple[tuple[torch.Tensor, torch.Tensor | None], tuple[torch.Tensor, torch.Tensor | None]]:
    """Residuals of both labels at camera-frame points ``X (*, N, 3)`` seen
    through ``K (*, 3, 3)`` (leading dimensions broadcast against ``X``'s).

    Returns ``(r1, c1), (r0, c0)``: ``r1 (*, N)`` the residual of the label
    'inside' (Eq. 11-12: the pixel distance of the projection outside the
    image, ``alpha`` px per m of depth behind the camera, ``z_min``), ``r0 (*, N)``
    that of 'outside' (Eq. 13-14: for a point seen in the image, the distances
    to the nearest u and v borders, their ``"sum"`` or the nearer ``"min"``);
    with ``grad``, ``c (*, N, 3)`` their gradients with respect to ``X``, else None.

    ``bounds``: per-point image boxes ``(u0, u1, v0, v1)``, each ``(*, N)``, a
    point labelled inside must project into (its grid cell; None: the image).
    ``metres``: each pixel distance times ``depth / |K row|``, the distance (m) to
    that border's side plane of the frustum. ``margin``: a dead zone, subtracted
    from every residual (clamped at 0).

    >>> K = torch.tensor([[100.0, 0.0, 50.0], [0.0, 100.0, 25.0], [0.0, 0.0, 1.0]])
    >>> # the image centre; u = 200, 100 px right of a 100 px wide image
    >>> X = torch.tensor([[0.0, 0.0, 2.0], [1.5, 0.0, 1.0]])
    >>> (r1, _), (r0, _) = frustum_residuals(X, K, (50, 100), alpha=10.0, z_min=0.1)
    >>> r1.tolist(), r0.tolist()
    ([0.0, 100.0], [75.0, 0.0])
    """
    x, y, z = X.unbind(-1)
    k = K[..., None, :, :]  # (*, 1, 3, 3) against (*, N)
    fx, s, cx = k[..., 0, 0], k[..., 0, 1], k[..., 0, 2]
    fy, cy = k[..., 1, 1], k[..., 1, 2]
    front = z > z_min
    zc = torch.where(front, z, torch.full_like(z, z_min))
    iz = 1.0 / zc
    u = (fx * x + s * y) * iz + cx
    v = fy * y * iz + cy
    H, W = (float(n) for n in image_size)
    if metres:
        # A pixel distance to a border times depth / |K row| is the distance
        # (m) to that border's side plane: u = 0 is K[0] . X = z u = 0,
        # u = W is (K[0] - W K[2]) . X = z (u - W) = 0, the same for v.
        mu = zc / torch.where(u < W / 2, (fx**2 + s**2 + cx**2).sqrt(), (fx**2 + s**2 + (cx - W) ** 2).sqrt())
        mv = zc / torch.where(v < H / 2, (fy**2 + cy**2).sqrt(), (fy**2 + (cy - H) ** 2).sqrt())
    else:
        mu = mv = torch.ones_like(z)
    # Eq. 11-12, label inside: distance of the projection outside the borders,
    # plus alpha * depth behind the camera. Behind the camera the pixel terms
    # are dropped (they blow up as z -> 0-), so only
    # the depth term pulls the point forward.
    u0, u1, v0, v1 = bounds if bounds is not None else (0.0, W, 0.0, H)
    out_u = (torch.relu(u0 - u) + torch.relu(u - u1)) * mu
    out_v = (torch.relu(v0 - v) + torch.relu(v - v1)) * mv
    r1 = torch.where(front, out_u + out_v, alpha * (z_min - z))
    # Eq. 13-14, label outside, on the points that project inside the image
    # and in front of the camera: the distances to the nearest border of each
    # axis, summed (the paper), or the nearest of the two ("min": continuous
    # where a point leaves the image and as large as the inside residual of
    # a point just past the border, so flipped labels near the boundary
    # pull both ways alike).
    seen = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    du, dv = u - W / 2, v - H / 2
    to_u, to_v = (W / 2 - du.abs()) * mu, (H / 2 - dv.abs()) * mv
    nearer_u = to_u <= to_v
    r0 = to_u + to_v if outside == "sum" else torch.where(nearer_u, to_u, to_v)
    r0 = torch.where(seen, r0, torch.zeros_like(u))
    raw1, raw0 = r1, r0
    if margin > 0:
        # dead zone: disagreements within `margin` of the boundary cost nothing
        r1, r0 = (r1 - margin).clamp_min(0), (r0 - margin).clamp_min(0)
    if not grad:
        return (r1, None), (r0, None)
    # Gradient of u, v with respect to X (pinhole with skew).
    zero = torch.zeros_like(u)
    u_X = torch.stack([fx * iz, s * iz, -(u - cx) * iz], -1)
    v_X = torch.stack([zero, fy * iz, -(v - cy) * iz], -1)
    a1 = ((u > u1).to(u.dtype) - (u < u0).to(u.dtype)) * front * mu
    b1 = ((v > v1).to(u.dtype) - (v < v0).to(u.dtype)) * front * mv
    c1 = a1[..., None] * u_X + b1[..., None] * v_X
    a0 = -torch.sign(du) * seen * mu
    b0 = -torch.sign(dv) * seen * mv
    if outside == "min":
        a0, b0 = a0 * nearer_u, b0 * ~nearer_u
    c0 = a0[..., None] * u_X + b0[..., None] * v_X
    if metres:
        # the depth factor of mu, mv: d(r_px z / n) / dz adds r / z
        c1[..., 2] = c1[..., 2] + torch.where(front, raw1 * iz, zero)
        c0[..., 2] = c0[..., 2] + raw0 * iz
    c1[..., 2] = torch.where(front, c1[..., 2], -alpha)
    if margin > 0:
        c1, c0 = c1 * (r1 > 0)[..., None], c0 * (r0 > 0)[..., None]
    return (r1, c1), (r0, c0)


def pose_jacobian(X: torch.Tensor, c: torch.Tensor, free: tuple[int, ...]) -> torch.Tensor:
    """Jacobian ``(*, N, p)`` of residuals whose gradient with respect to the
    camera-frame points ``X (*, N, 3)`` is ``c (*, N, 3)``, for the columns ``free``
    (``p`` of them) of the left increment ``xi = [t, omega]``, ``X' = exp(xi) X``:
    translation ``t_k -> c_k``, rotation ``omega -> X x c``."""
    x, y, z = X.unbind(-1)
    cx, cy, cz = c.unbind(-1)
    columns = {0: cx, 1: cy, 2: cz, 3: y * cz - z * cy, 4: z * cx - x * cz, 5: x * cy - y * cx}
    return torch.stack([columns[k] for k in free], -1)


def cell_bounds(cells: torch.Tensor, image_size: tuple[int, int], cell: int) -> tuple[torch.Tensor, ...]:
    """Image boxes ``(u0, u1, v0, v1)``, each ``(*, N)``, of grid ``cells (*, N)``
    (``cell`` px) clipped to the image; the whole image where a point has no cell (-1).

    >>> [b.tolist() for b in cell_bounds(torch.tensor([17, -1]), (160, 512), 32)]  # row 1, column 1
    [[32.0, 0.0], [64.0, 512.0], [32.0, 0.0], [64.0, 160.0]]
    """
    H, W = image_size
    has = cells >= 0
    centre = grid_cell_centres(cells.clamp_min(0), image_size, cell)
    half = cell / 2
    u0 = torch.where(has, centre[..., 0] - half, 0.0).clamp_min(0.0)
    u1 = torch.where(has, centre[..., 0] + half, float(W)).clamp_max(float(W))
    v0 = torch.where(has, centre[..., 1] - half, 0.0).clamp_min(0.0)
    v1 = torch.where(has, centre[..., 1] + half, float(H)).clamp_max(float(H))
    return u0, u1, v0, v1


class FrustumProblem:
    """The points, labels and camera of one batch, broadcast against inits.

    ``points (B, N, 3)``, ``inside (B, N)`` bool (the label 'inside the
    frustum'), ``K (B, 3, 3)``; the rest as :func:`frustum_residuals` takes it,
    ``bounds`` each ``(B, N)``, and ``loss_scale`` the Cauchy scale (px, or m
    with ``metres``). Poses are ``(B, I, 4, 4)``; the cost is Ceres'
    ``0.5 sum rho(r^2)`` of each point's residual of its own label.
    """

    def __init__(
        self,
        points: torch.Tensor,
        inside: torch.Tensor,
        K: torch.Tensor,
        image_size: tuple[int, int],
        alpha: float,
        z_min: float,
        loss_scale: float,
        outside: Outside = "sum",
        bounds: tuple[torch.Tensor, ...] | None = None,
        metres: bool = False,
        margin: float = 0.0,
    ) -> None:
        self.points = points[:, None]  # (B, 1, N, 3) against (B, I, ...)
        self.inside = inside[:, None]
        self.K = K[:, None]
        self.bounds = None if bounds is None else tuple(b[:, None] for b in bounds)
        self.image_size = image_size
        self.alpha, self.z_min, self.loss_scale = alpha, z_min, loss_scale
        self.outside, self.metres, self.margin = outside, metres, margin

    def select(self, rows: torch.Tensor) -> FrustumProblem:
        """The problem of batch items ``rows (A,)`` (repeats allowed): one per active init."""
        view = copy.copy(self)
        view.points, view.inside, view.K = self.points[rows], self.inside[rows], self.K[rows]
        if self.bounds is not None:
            view.bounds = tuple(b[rows] for b in self.bounds)
        return view

    def residual(self, X: torch.Tensor, grad: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Each point's residual of its own label ``(B, I, N)`` at camera-frame
        points ``X (B, I, N, 3)`` and, with ``grad``, its gradient ``(B, I, N, 3)``."""
        (r1, c1), (r0, c0) = frustum_residuals(
            X,
            self.K,
            self.image_size,
            self.alpha,
            self.z_min,
            self.outside,
            self.bounds,
            self.metres,
            self.margin,
            grad,
        )
        r = torch.where(self.inside, r1, r0)
        c = torch.where(self.inside[..., None], c1, c0) if grad else None
        return r, c

    def _camera_points(self, G: torch.Tensor) -> torch.Tensor:
        return transform_points(G.to(self.points.dtype), self.points)

    def cost(self, G: torch.Tensor) -> torch.Tensor:
        """Cost ``(B, I)`` float64 of poses ``G (B, I, 4, 4)``."""
        r, _ = self.residual(self._camera_points(G))
        return (0.5 * cauchy(r * r, self.loss_scale)[0].sum(-1)).to(torch.float64)

    def agreement(self, G: torch.Tensor) -> torch.Tensor:
        """Count ``(B, I)`` float64 of points whose label the poses ``G (B, I, 4, 4)``
        reproduce: the paper's Eq. 8 objective, the number of correct frustum labels."""
        # A point is explained when the residual of its own label is zero: one
        # labelled inside projects inside, in front (within the margin), one
        # labelled outside does not.
        r, _ = self.residual(self._camera_points(G))
        return (r == 0).sum(-1, dtype=torch.float64)

    def normal_equations(self, G: torch.Tensor, free: tuple[int, ...]):
        """Cost ``(B, I)``, ``J^T W J (B, I, p, p)`` and ``J^T W r (B, I, p)`` in
        float64 (``W``: the Cauchy loss's IRLS weights) for the left increment
        ``xi[free]`` of ``G (B, I, 4, 4)``."""
        X = self._camera_points(G)
        r, c = self.residual(X, grad=True)
        rho, irls = cauchy(r * r, self.loss_scale)
        J = pose_jacobian(X, c, free)
        wJ = irls[..., None] * J
        JtJ = wJ.transpose(-1, -2) @ J
        JtR = (wJ.transpose(-1, -2) @ r[..., None])[..., 0]
        return (0.5 * rho.sum(-1)).to(torch.float64), JtJ.to(torch.float64), JtR.to(torch.float64)


def selection_score(
    problem: FrustumProblem, poses: torch.Tensor, cost: torch.Tensor, selection: Selection
) -> torch.Tensor:
    """Lower is better ``(B, I)`` for poses ``(B, I, 4, 4)`` of costs ``(B, I)``:
    the cost (``"cost"``, the paper), or minus the Eq. 8 count with the cost
    breaking ties (``"consensus"``)."""
    if selection == "cost":
        return cost
    # cost / (1 + cost) < 1 orders ties without outweighing one label.
    return -problem.agreement(poses) + cost / (1 + cost)


def gather_inits(poses: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """The inits ``index (B, K)`` of ``poses (B, I, 4, 4)``: ``(B, K, 4, 4)``."""
    return poses.gather(1, index[..., None, None].expand(-1, -1, 4, 4))


def bound_centre(G: torch.Tensor, bound: torch.Tensor) -> torch.Tensor:
    """Clamp the camera centre ``-R^T t`` of ``G (*, 4, 4)`` into ``[-bound, bound]`` (3,)."""
    R, t = G[..., :3, :3], G[..., :3, 3:]
    centre = -(R.transpose(-1, -2) @ t)[..., 0]
    centre = torch.maximum(torch.minimum(centre, bound), -bound)
    G = G.clone()
    G[..., :3, 3] = -(R @ centre[..., None])[..., 0]
    return G


@torch.no_grad()
def levenberg_marquardt(
    problem: FrustumProblem,
    G: torch.Tensor,
    dof: Dof,
    iterations: int,
    bound: torch.Tensor,
    cost_tolerance: float,
    history: list | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimise ``problem``'s cost from poses ``G (B, I, 4, 4)`` float64 in the
    parametrisation ``dof``, every init at once, the camera centre kept within
    ``bound (3,)``; returns the final poses and their costs ``(B, I)``.

    With ``history`` (a list), appends ``(cost (B, I), poses (B, I, 4, 4))`` before
    the first iteration and after each one (inits that stopped keep their values).

    Each iteration evaluates the cost and normal equations once, at the trial
    pose, and keeps them if the step lowered the cost. The ``p x p`` systems are
    solved in float64 with Marquardt damping (float32 normal equations go
    singular when every residual is zero). An init stops when a step gains
    less than 1e-4 relative or when its damping explodes; every init of an
    item stops once one of them has a cost under ``cost_tolerance`` (with exact
    labels the cost is exactly zero on a region around the truth, where a
    relative test never fires).
    """
    free = FREE[dof]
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
        G_try = bound_centre(se3_exp(xi) @ G[rows, cols], bound)
        cost_try, A_try, b_try = (t[:, 0] for t in problem.select(rows).normal_equations(G_try[:, None], free))
        accept = cost_try < cost_a
        gain = (cost_a - cost_try) / cost_a.clamp_min(1e-30)
        G[rows, cols] = torch.where(accept[:, None, None], G_try, G[rows, cols])
        A[rows, cols] = torch.where(accept[:, None, None], A_try, A_a)
        b[rows, cols] = torch.where(accept[:, None], b_try, b_a)
        cost[rows, cols] = torch.where(accept, cost_try, cost_a)
        lam[rows, cols] = torch.where(accept, lam_a / 3, lam_a * 4).clamp(1e-9, 1e9)
        active[rows, cols] = ~(accept & (gain < 1e-4)) & (lam[rows, cols] < 1e8)
        # Once one init of an item explains every label, the item is solved:
        # no other init can do better, so their remaining iterations are skipped.
        active = active & ~(cost <= cost_tolerance).any(-1, keepdim=True)
        if history is not None:
            history.append((cost.clone(), G.clone()))
    return G, cost


def yaw_towards(inside_xz: torch.Tensor, weight: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Yaw ``(B, M)`` of cameras at ``centres (B, M, 2)`` (point-cloud x, z) that look
    along the mean direction of the points ``inside_xz (B, S, 2)`` weighted by
    ``weight (B, S)`` (1 for a point labelled inside, 0 otherwise)."""
    d = inside_xz[:, None] - centres[:, :, None]  # (B, M, S, 2)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    mean = (d * weight[:, None, :, None]).sum(-2)
    # The optical axis of yaw a in the point-cloud frame is R_y(a)^T e_z = (-sin a, cos a).
    return torch.atan2(-mean[..., 0], mean[..., 1])


def candidate_poses(
    xz: torch.Tensor,
    inside: torch.Tensor,
    generator: torch.Generator,
    translation_range: tuple[float, float, float],
    num_inits: int,
    grid_size: int,
    yaw_noise: float,
    init_pose: torch.Tensor | None = None,
) -> torch.Tensor:
    """Candidate start poses ``(B, M, 4, 4)`` float64 for points ``xz (B, S, 2)``
    (point-cloud x, z) labelled ``inside (B, S)`` bool: ``num_inits`` camera
    centres drawn uniform in ``translation_range`` (m, per axis x, y, z; y
    unused) with ``yaw_noise`` (rad) on their heading, then a ``grid_size`` x
    ``grid_size`` grid over the range, each looking along the mean direction
    of the points labelled inside (seen from that centre), then ``init_pose
    (B, 4, 4)`` if given, projected onto the 2D family."""
    B = xz.shape[0]
    opts = dict(dtype=xz.dtype, device=xz.device)
    rx, rz = translation_range[0], translation_range[2]
    # Every draw has a leading 1, shared by the batch: an item's starts do
    # not depend on which items it is solved with.
    centres = [
        ((torch.rand(1, num_inits, 2, generator=generator, **opts) * 2 - 1) * xz.new_tensor([rx, rz])).expand(B, -1, -1)
    ]
    if grid_size > 0:
        gx = torch.linspace(-rx, rx, grid_size, **opts)
        gz = torch.linspace(-rz, rz, grid_size, **opts)
        grid = torch.stack(torch.meshgrid(gx, gz, indexing="ij"), -1).reshape(1, -1, 2).expand(B, -1, -1)
        centres.append(grid)
    centres = torch.cat(centres, 1)
    yaw = yaw_towards(xz, inside.to(xz.dtype), centres)
    noise = torch.randn(1, num_inits, generator=generator, **opts).expand(B, -1) * yaw_noise
    yaw = yaw + torch.cat([noise, torch.zeros_like(yaw[:, num_inits:])], 1)
    poses = pose_from_centre(yaw.double(), centres.double())
    if init_pose is not None:
        # the given pose projected onto the 2D family: its heading and its centre's x, z
        poses = torch.cat([poses, upright_pose(init_pose.double())[:, None]], 1)
    return poses
