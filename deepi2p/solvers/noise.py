"""Oracle labels corrupted on purpose: the noise models of the solver studies.

Ground-truth frustum labels make a solver's failure the solver's fault; these
corruptions put the network's typical errors back, one controlled kind at a
time (``shared/notes/solver-prototype.md``, "Noise model"):

- :func:`flip_random`: each label flipped independently with probability ``p``;
- :func:`flip_near_boundary`: with probability 0.5, each label of a point within
  ``d`` m (camera frame) of the frustum's side planes;
- :func:`flip_far_edges`: a network-like pattern, far points just outside the
  image edges falsely labelled inside (the classifier's hardest case).

Every function takes and returns ``(B, N)`` bool labels and draws from the given
``torch.Generator``, so a corruption is reproducible.
"""

from __future__ import annotations

import torch

from ..geometry import Z_MIN, project_points_masked, transform_points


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
    through ``G (B, 4, 4)``, ``K (B, 3, 3)`` to the side planes of the image's
    frustum: negative inside (the distance to the nearest side), positive outside
    (the largest distance past a side, a lower bound of the distance to the cone).

    The four sides are the planes through the camera centre and an image border:
    ``u = 0`` is ``K[0] . X = 0``, ``u = W`` is ``(K[0] - W K[2]) . X = 0``, the same
    for ``v`` with ``K[1]`` and ``H``; their half-spaces meet in the forward cone.
    """
    H, W = image_size
    X = transform_points(G, points)
    k0, k1, k2 = K[:, 0], K[:, 1], K[:, 2]
    outward = torch.stack([-k0, k0 - W * k2, -k1, k1 - H * k2], 1)  # (B, 4, 3)
    outward = outward / outward.norm(dim=-1, keepdim=True)
    return (X @ outward.transpose(-1, -2).to(X.dtype)).amax(-1)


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
    within ``distance`` m of the frustum's side planes (see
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
