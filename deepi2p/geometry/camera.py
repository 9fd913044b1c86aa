"""Pinhole projection with a depth mask, frustum and grid labels, intrinsics under
crop and resize.

Camera frame is OpenCV's (x right, y down, z forward). Pixel ``(u, v)`` has ``u``
along the image width. kornia's ``project_points`` does not mask points behind
the camera (a point at z = -2 lands inside the image), so every label here
carries an explicit ``z > z_min`` test.
"""

from __future__ import annotations

import torch
from kornia.geometry.camera.perspective import project_points

from .transforms import transform_points

Z_MIN = 0.1
GRID_CELL = 32


def project_points_masked(
    points_cam: torch.Tensor, K: torch.Tensor, z_min: float = Z_MIN
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame ``points_cam (*, N, 3)`` with ``K (*, 3, 3)``.

    Returns ``uv (*, N, 2)`` and ``in_front (*, N)`` (``z > z_min``). Pixels of points
    with ``z <= z_min`` are computed from a clamped depth so they stay finite,
    but they are meaningless: always combine with ``in_front``.

    >>> K = torch.tensor([[100., 0., 50.], [0., 100., 25.], [0., 0., 1.]])
    >>> uv, front = project_points_masked(torch.tensor([[1., 0.5, 2.], [0., 0., -2.]]), K)
    >>> uv[0], front
    (tensor([100.,  50.]), tensor([ True, False]))
    """
    z = points_cam[..., 2:3]
    in_front = z[..., 0] > z_min
    safe = torch.cat([points_cam[..., :2], torch.where(in_front[..., None], z, torch.full_like(z, z_min))], -1)
    K_b = K.unsqueeze(-3).expand(*safe.shape[:-1], 3, 3)
    return project_points(safe, K_b), in_front


def inside_image(uv: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """``(*, N)`` mask of pixels inside ``[0, W) x [0, H)`` for ``image_size = (H, W)``."""
    H, W = image_size
    u, v = uv[..., 0], uv[..., 1]
    return (u >= 0) & (u < W) & (v >= 0) & (v < H)


def frustum_labels(
    points: torch.Tensor,
    G: torch.Tensor,
    K: torch.Tensor,
    image_size: tuple[int, int],
    z_min: float = Z_MIN,
) -> torch.Tensor:
    """Frustum labels ``(*, N)`` bool: True where a point-cloud-frame point
    ``points (*, N, 3)`` seen through pose ``G (*, 4, 4)`` and ``K (*, 3, 3)`` lands
    inside the ``(H, W)`` image with depth ``z > z_min``."""
    uv, in_front = project_points_masked(transform_points(G, points), K, z_min)
    return in_front & inside_image(uv, image_size)


def grid_labels(
    points: torch.Tensor,
    G: torch.Tensor,
    K: torch.Tensor,
    image_size: tuple[int, int],
    cell: int = GRID_CELL,
    z_min: float = Z_MIN,
) -> torch.Tensor:
    """Grid labels ``(*, N)`` long: ``floor(u / cell) + floor(v / cell) * (W / cell)``
    for points inside the frustum, ``-1`` elsewhere. ``H`` and ``W`` must be
    multiples of ``cell``."""
    H, W = image_size
    if H % cell or W % cell:
        raise ValueError(f"image size {H}x{W} is not a multiple of the grid cell {cell}")
    uv, in_front = project_points_masked(transform_points(G, points), K, z_min)
    inside = in_front & inside_image(uv, image_size)
    index = _cell_index(uv, W, cell)
    return torch.where(inside, index, torch.full_like(index, -1))


def _cell_index(uv: torch.Tensor, W: int, cell: int) -> torch.Tensor:
    """Grid cell ``(*, N)`` long of pixels ``uv (*, N, 2)``: ``floor(u / cell) + floor(v / cell) * (W / cell)``."""
    cells = torch.floor(uv / cell).long()
    return cells[..., 0] + cells[..., 1] * (W // cell)


def nearest_grid_cells(
    points: torch.Tensor, G: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int], cell: int = GRID_CELL
) -> torch.Tensor:
    """The grid cell ``(*, N)`` long of each point's projection clamped into the
    image (the cell itself for points that project inside; for points behind
    the camera the cell is arbitrary but valid)."""
    H, W = image_size
    uv, _ = project_points_masked(transform_points(G, points), K)
    clamped = torch.stack([uv[..., 0].nan_to_num(0.0).clamp(0, W - 1), uv[..., 1].nan_to_num(0.0).clamp(0, H - 1)], -1)
    return _cell_index(clamped, W, cell)


def grid_cell_centres(labels: torch.Tensor, image_size: tuple[int, int], cell: int = GRID_CELL) -> torch.Tensor:
    """Pixel centres ``(*, 2)`` (u, v) of grid cells ``labels (*)``, the inverse of :func:`grid_labels`."""
    cols = image_size[1] // cell
    u = (labels % cols).to(torch.float32) * cell + cell / 2
    v = torch.div(labels, cols, rounding_mode="floor").to(torch.float32) * cell + cell / 2
    return torch.stack([u, v], -1)


def crop_intrinsics(K: torch.Tensor, top: float | torch.Tensor, left: float | torch.Tensor) -> torch.Tensor:
    """Intrinsics ``(*, 3, 3)`` of the image cropped from row ``top``, column ``left``."""
    K = K.clone()
    K[..., 0, 2] = K[..., 0, 2] - left
    K[..., 1, 2] = K[..., 1, 2] - top
    return K


def flip_intrinsics(K: torch.Tensor, width: int) -> torch.Tensor:
    """Intrinsics ``(*, 3, 3)`` of the image flipped left-right, for points mirrored
    with it (camera-frame ``x -> -x``): ``cx' = (width - 1) - cx`` and the skew negated.

    Pixel ``u`` has its centre at ``u`` (the convention of :func:`scale_intrinsics`),
    so column ``u`` of the flipped image is column ``width - 1 - u`` of the image.

    >>> K = torch.tensor([[100., 0., 30.], [0., 100., 25.], [0., 0., 1.]])
    >>> flip_intrinsics(K, 128)[0, 2]
    tensor(97.)
    """
    K = K.clone()
    K[..., 0, 1] = -K[..., 0, 1]
    K[..., 0, 2] = (width - 1) - K[..., 0, 2]
    return K


def scale_intrinsics(K: torch.Tensor, scale_x: float, scale_y: float | None = None) -> torch.Tensor:
    """Intrinsics ``(*, 3, 3)`` of the image resized by ``scale_x`` (and ``scale_y``).

    Uses the pixel-centre convention of ``cv2.resize``/``torch`` interpolation with
    ``align_corners=False``: ``u' = s (u + 0.5) - 0.5``.
    """
    scale_y = scale_x if scale_y is None else scale_y
    K = K.clone()
    K[..., 0, 0] = K[..., 0, 0] * scale_x
    K[..., 0, 1] = K[..., 0, 1] * scale_x
    K[..., 1, 1] = K[..., 1, 1] * scale_y
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * scale_x - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * scale_y - 0.5
    return K
