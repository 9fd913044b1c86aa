"""Rigid transforms on batched 4x4 matrices, se(3) exp/log through kornia.

A pose ``G`` maps point-cloud coordinates to camera coordinates,
``X_cam = G @ [X_pc, 1]`` (see docs/conventions.md). Every function broadcasts over
leading batch dimensions and never loops over batch items or points.
"""

from __future__ import annotations

import math

import torch
from kornia.geometry.liegroup import Se3


def make_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Stack a rotation ``(*, 3, 3)`` and a translation ``(*, 3)`` into ``(*, 4, 4)``.

    >>> make_pose(torch.eye(3), torch.tensor([1., 2., 3.]))[:3, 3]
    tensor([1., 2., 3.])
    """
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    G = torch.zeros(*batch, 4, 4, dtype=R.dtype, device=R.device)
    G[..., :3, :3] = R
    G[..., :3, 3] = t
    G[..., 3, 3] = 1.0
    return G


def compose(G1: torch.Tensor, G2: torch.Tensor) -> torch.Tensor:
    """``G1 @ G2`` for ``(*, 4, 4)`` transforms: apply ``G2`` first."""
    return G1 @ G2


def invert(G: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of rigid transforms ``(*, 4, 4)``: ``[R^T, -R^T t]``."""
    R_t = G[..., :3, :3].transpose(-1, -2)
    return make_pose(R_t, -(R_t @ G[..., :3, 3:4]).squeeze(-1))


def transform_points(G: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply ``G (*, 4, 4)`` to ``points (*, N, 3)``, returning ``(*, N, 3)``.

    >>> G = make_pose(torch.eye(3), torch.tensor([0., 0., 5.]))
    >>> transform_points(G, torch.zeros(1, 3))
    tensor([[0., 0., 5.]])
    """
    R = G[..., :3, :3]
    t = G[..., :3, 3]
    return points @ R.transpose(-1, -2) + t.unsqueeze(-2)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Exponential map ``xi = [t, omega] (*, 6) -> (*, 4, 4)`` (kornia's Se3 order)."""
    batch = xi.shape[:-1]
    # kornia's Se3 keeps its data as a Parameter: without this every call would
    # record a graph, gradients or not
    with torch.set_grad_enabled(xi.requires_grad and torch.is_grad_enabled()):
        return Se3.exp(xi.reshape(-1, 6)).matrix().reshape(*batch, 4, 4)


def se3_log(G: torch.Tensor) -> torch.Tensor:
    """Logarithm map ``(*, 4, 4) -> xi = [t, omega] (*, 6)``, inverse of :func:`se3_exp`."""
    batch = G.shape[:-2]
    with torch.set_grad_enabled(G.requires_grad and torch.is_grad_enabled()):
        return Se3.from_matrix(G.reshape(-1, 4, 4)).log().reshape(*batch, 6)


def rotation_about_y(angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(*, 3, 3)`` about the camera's vertical (y) axis.

    A positive angle turns the z (forward) axis towards x (right):
    ``R @ [0, 0, 1] = [sin a, 0, cos a]``.
    """
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    rows = (c, zero, s, zero, one, zero, -s, zero, c)
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


def rotation_about_axis(angle: torch.Tensor, axis: int) -> torch.Tensor:
    """Rotation matrices ``(*, 3, 3)`` by ``angle`` about camera axis ``axis``
    (0: x, 1: y, 2: z), right-handed. Closed form, so random sampling carries
    no autograd graph (kornia's Se3 does)."""
    if axis == 1:
        return rotation_about_y(angle)
    c, s = torch.cos(angle), torch.sin(angle)
    R = torch.zeros(*angle.shape, 3, 3, dtype=angle.dtype, device=angle.device)
    i, j = (1, 2) if axis == 0 else (0, 1)
    R[..., axis, axis] = 1.0
    R[..., i, i], R[..., i, j], R[..., j, i], R[..., j, j] = c, -s, s, c
    return R


def yaw_translation_pose(yaw: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The 2D / 4-DoF pose family: rotation ``yaw (*,)`` about y, translation ``t (*, 3)``."""
    return make_pose(rotation_about_y(yaw), t)


def pose_from_centre(yaw: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """2D-family poses ``(*, 4, 4)`` (point-cloud frame -> camera) with ``yaw (*)``
    about y and camera centre ``centres (*, 2)`` (x, z; height y = 0)."""
    c = torch.stack([centres[..., 0], torch.zeros_like(yaw), centres[..., 1]], -1)
    R = rotation_about_y(yaw)
    return make_pose(R, -(R @ c[..., None])[..., 0])


def pose_yaw(G: torch.Tensor) -> torch.Tensor:
    """Heading ``(*,)`` in (-pi, pi] of poses ``G (*, 4, 4)``: the angle about y
    of the camera's z axis in the cloud's frame (R's last row) seen from above;
    for a 2D-family pose exactly its yaw.

    >>> round(float(pose_yaw(yaw_translation_pose(torch.tensor(0.3), torch.zeros(3)))), 6)
    0.3
    """
    R = G[..., :3, :3]
    return torch.atan2(-R[..., 2, 0], R[..., 2, 2])


def upright_pose(G: torch.Tensor) -> torch.Tensor:
    """The 2D-family pose nearest ``G (*, 4, 4)`` (point-cloud frame -> camera):
    the same viewing direction seen from above (the camera's z axis in the
    cloud's frame, R's last row, projected onto x, z) and camera centre x, z, at
    height y = 0; roll, pitch and height dropped. A 2D pose is returned as it is."""
    R = G[..., :3, :3]
    centre = -(R.transpose(-1, -2) @ G[..., :3, 3:])[..., 0]
    return pose_from_centre(pose_yaw(G), centre[..., [0, 2]])


def _uniform(shape, low, high, generator, dtype, device) -> torch.Tensor:
    u = torch.rand(shape, generator=generator, dtype=dtype, device=device)
    return low + (high - low) * u


def random_yaw_pose(
    batch: int,
    yaw_range: float = math.pi,
    translation_range: tuple[float, float, float] = (10.0, 0.0, 10.0),
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Random poses ``(batch, 4, 4)``: yaw uniform in ``[-yaw_range, yaw_range]``
    about y, translation uniform in ``[-r, r]`` per camera axis (x, y, z).

    The default is the paper's augmentation: any yaw, +-10 m along x and z.
    """
    yaw = _uniform((batch,), -yaw_range, yaw_range, generator, dtype, device)
    r = torch.tensor(translation_range, dtype=dtype, device=device)
    t = _uniform((batch, 3), -1.0, 1.0, generator, dtype, device) * r
    return yaw_translation_pose(yaw, t)


def random_se3(
    batch: int,
    rotation_range: tuple[float, float, float] = (math.pi, math.pi, math.pi),
    translation_range: tuple[float, float, float] = (10.0, 10.0, 10.0),
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Random full 3D poses ``(batch, 4, 4)``.

    The rotation is ``R_y(yaw) @ R_x(pitch) @ R_z(roll)`` with each angle uniform in
    ``[-range, range]`` (x: pitch, y: yaw, z: roll, camera axes), so a small
    ``rotation_range`` for x and z gives the 'yaw plus a little tilt' family.
    """
    a = _uniform((batch, 3), -1.0, 1.0, generator, dtype, device)
    a = a * torch.tensor(rotation_range, dtype=dtype, device=device)
    R = rotation_about_axis(a[:, 1], 1) @ rotation_about_axis(a[:, 0], 0) @ rotation_about_axis(a[:, 2], 2)
    r = torch.tensor(translation_range, dtype=dtype, device=device)
    t = _uniform((batch, 3), -1.0, 1.0, generator, dtype, device) * r
    return make_pose(R, t)
