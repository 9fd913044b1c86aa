"""Oracle labels corrupted on purpose: the noise models of the solver studies.

Ground-truth frustum labels make a solver's failure the solver's fault; these
corruptions put the network's typical errors back, one controlled kind at a
time (``benchmarks/RESULTS.md``, "Label noise"):

- :func:`flip_random`: each label flipped independently with probability ``p``;
- :func:`flip_near_boundary`: with probability 0.5, each label of a point within
  ``d`` m (camera frame) of the frustum's side faces;
- :func:`flip_far_edges`: a network-like pattern, far points just outside the
  image edges falsely labelled inside (the classifier's hardest case);
- :func:`shift_cells`: grid labels moved to a neighbouring cell (the grid
  head's typical error: its wrong cells are mostly neighbours of the right one).

The frustum corruptions take and return ``(B, N)`` bool labels,
:func:`shift_cells` ``(B, N)`` long grid labels; :func:`grid_from_frustum` gives
the grid labels of corrupted frustum labels. Every function draws from the given
``torch.Generator``, so a corruption is reproducible.
"""

from __future__ import annotations

import torch

from ..geometry import (
    GRID_CELL,
    Z_MIN,
    nearest_grid_cells,
    project_points_masked,
    transform_points,
)


def _draw(labels: torch.Tensor, probability: float, generator: torch.Generator | None) -> torch.Tensor:
    u = torch.rand(labels.shape, generator=generator, dtype=torch.float32, device=labels.device)
    return u < probability


def flip_random(labels: torch.Tensor, rate: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Flip each label of ``labels (B, N)`` bool with probability ``rate``."""
    return labels ^ _draw(labels, rate, generator)


def frustum_boundary_distance(
    points: torch.Tensor, G: torch.Tensor, K: torch.Tensor, image_size: tuple[int, int]
) -> torch.Tensor:
    """Signed camera-frame distance ``(B, N)`` (m) of ``points (B, N, 3)`` seen
    through ``G (B, 4, 4)``, ``K (B, 3, 3)`` to the side faces of the image's
    frustum: negative inside, positive outside.

    The frustum is the pyramid from the camera centre through the image's four
    corners; each side face is the wedge between two corner rays, so the
    distance of a point to a face is its distance to that face's plane when it
    lies over the wedge, and otherwise to the nearer corner ray (a ray's apex is
    the camera centre: a point behind the camera is ``|X|`` from it). Distances
    to the infinite side planes would put points behind the camera, which no
    classifier calls inside, within reach of the boundary.
    """
    H, W = image_size
    X = transform_points(G, points)
    dtype = X.dtype
    corners = torch.tensor([[0.0, 0.0, 1.0], [W, 0.0, 1.0], [W, H, 1.0], [0.0, H, 1.0]], dtype=dtype, device=X.device)
    rays = corners @ torch.linalg.inv(K.to(dtype)).transpose(-1, -2)  # (B, 4, 3)
    rays = rays / rays.norm(dim=-1, keepdim=True)
    d1, d2 = rays, rays.roll(-1, dims=1)  # face j spans rays j and j + 1
    normal = torch.linalg.cross(d1, d2)
    normal = normal / normal.norm(dim=-1, keepdim=True)
    # outward: away from the optical axis direction (the mean of the corner rays)
    axis = rays.mean(1, keepdim=True)
    normal = torch.where((normal * axis).sum(-1, keepdim=True) > 0, -normal, normal)
    side = X @ normal.transpose(-1, -2)  # (B, N, 4) signed distance to each face's plane
    # Where the point's foot on the plane falls, in the basis of the two rays.
    p1, p2 = X @ d1.transpose(-1, -2), X @ d2.transpose(-1, -2)  # (B, N, 4)
    c = (d1 * d2).sum(-1)[:, None]  # (B, 1, 4) cosine between the rays
    a = (p1 - c * p2) / (1 - c * c)
    b = (p2 - c * p1) / (1 - c * c)
    norm2 = (X * X).sum(-1, keepdim=True)

    def to_ray(projection: torch.Tensor) -> torch.Tensor:
        along = projection.clamp_min(0)
        return (norm2 - along * along).clamp_min(0).sqrt()

    to_face = torch.where((a >= 0) & (b >= 0), side.abs(), torch.minimum(to_ray(p1), to_ray(p2)))
    distance = to_face.amin(-1)
    inside = (side < 0).all(-1)
    return torch.where(inside, -distance, distance)


def flip_near_boundary(
    labels: torch.Tensor,
    points: torch.Tensor,
    G: torch.Tensor,
    K: torch.Tensor,
    image_size: tuple[int, int],
    distance: float,
    probability: float = 0.5,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Flip, with ``probability``, each label of ``labels (B, N)`` whose point is
    within ``distance`` m of the frustum's side faces (see
    :func:`frustum_boundary_distance`)."""
    near = frustum_boundary_distance(points, G, K, image_size).abs() < distance
    return labels ^ (near & _draw(labels, probability, generator))


def flip_far_edges(
    labels: torch.Tensor,
    points: torch.Tensor,
    G: torch.Tensor,
    K: torch.Tensor,
    image_size: tuple[int, int],
    probability: float = 0.5,
    min_depth: float = 20.0,
    margin: float = 64.0,
    z_min: float = Z_MIN,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Network-like errors: label inside, with ``probability``, each point deeper
    than ``min_depth`` m that projects outside the image but within ``margin``
    pixels of its borders (far points carry little context and sit where the
    classifier's receptive field straddles the edge)."""
    H, W = image_size
    X = transform_points(G, points)
    uv, in_front = project_points_masked(X, K, z_min)
    u, v = uv.unbind(-1)
    near_edge = (u > -margin) & (u < W + margin) & (v > -margin) & (v < H + margin)
    outside = (u < 0) | (u >= W) | (v < 0) | (v >= H)
    candidates = in_front & (X[..., 2] > min_depth) & near_edge & outside
    return labels | (candidates & _draw(labels, probability, generator))


def corrupt_labels(
    labels: torch.Tensor,
    points: torch.Tensor | None = None,
    G: torch.Tensor | None = None,
    K: torch.Tensor | None = None,
    image_size: tuple[int, int] | None = None,
    flip_rate: float = 0.0,
    boundary_distance: float = 0.0,
    far_edge_probability: float = 0.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Apply, in this order, the far-edge pattern, the boundary flips and the
    random flips to ``labels (B, N)`` bool; a zero parameter skips its corruption.
    The geometric ones need ``points``, ``G``, ``K`` and ``image_size``
    (``deepi2p evaluate --oracle true --label_noise p`` is ``flip_rate=p``)."""
    labels = labels.bool()
    geometric = boundary_distance > 0 or far_edge_probability > 0
    if geometric and any(a is None for a in (points, G, K, image_size)):
        raise ValueError("boundary and far-edge noise need points, G, K and image_size")
    if far_edge_probability > 0:
        labels = flip_far_edges(labels, points, G, K, image_size, far_edge_probability, generator=generator)
    if boundary_distance > 0:
        labels = flip_near_boundary(labels, points, G, K, image_size, boundary_distance, generator=generator)
    if flip_rate > 0:
        labels = flip_random(labels, flip_rate, generator)
    return labels


def grid_from_frustum(
    frustum: torch.Tensor,
    grid_truth: torch.Tensor,
    points: torch.Tensor,
    G: torch.Tensor,
    K: torch.Tensor,
    image_size: tuple[int, int],
    cell: int = GRID_CELL,
) -> torch.Tensor:
    """Grid labels ``(B, N)`` long of (corrupted) frustum labels ``frustum (B, N)``
    bool: a point labelled inside keeps its true cell ``grid_truth (B, N)`` (-1
    outside the frustum), a point flipped to inside gets the cell nearest its
    projection (it has no true cell), a point labelled outside gets -1."""
    grid = torch.where(frustum, grid_truth, torch.full_like(grid_truth, -1))
    flipped_in = frustum & (grid < 0)
    if flipped_in.any():
        grid = torch.where(flipped_in, nearest_grid_cells(points, G, K, image_size, cell), grid)
    return grid


def shift_cells(
    cells: torch.Tensor,
    image_size: tuple[int, int],
    probability: float,
    cell: int = GRID_CELL,
    generator: torch.Generator | None = None,
    coherent: bool = False,
) -> torch.Tensor:
    """Move, with ``probability``, each grid label of ``cells (B, N)`` long (-1: no
    cell, kept) to one of its eight neighbouring cells, drawn uniformly; a move
    across the image border is clamped back onto the grid (so a border cell
    moves less often).

    ``coherent``: every moved cell of a batch item moves the same way (one
    neighbour direction drawn per item), the trained grid head's pattern: on
    the demo model's labels a median 85% of a pair's wrong cells are off in the
    same column direction, as if the image were turned by a cell
    (benchmarks/RESULTS.md, "Grid-cell variants under label noise")."""
    H, W = image_size
    rows, cols = H // cell, W // cell
    offsets = torch.tensor([(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1) if dv or du], device=cells.device)
    shape = (cells.shape[0], 1) if coherent else cells.shape
    pick = torch.randint(0, 8, shape, generator=generator, device=cells.device).expand(cells.shape)
    dv, du = offsets[pick].unbind(-1)
    row = (torch.div(cells, cols, rounding_mode="floor") + dv).clamp(0, rows - 1)
    col = (cells % cols + du).clamp(0, cols - 1)
    moved = _draw(cells, probability, generator) & (cells >= 0)
    return torch.where(moved, row * cols + col, cells)
