"""Point-set operations in plain torch (CPU and GPU, no custom CUDA):
farthest point sampling, k nearest neighbours, gathering and inverse-distance
interpolation. Points are ``(B, N, 3)``, features ``(B, C, N)``."""

from __future__ import annotations

import torch


@torch.no_grad()
def farthest_point_sampling(points: torch.Tensor, num: int) -> torch.Tensor:
    """Indices ``(B, num)`` of ``num`` farthest-point samples of ``points (B, N, 3)``.

    Starts from point 0, so the same cloud always gives the same nodes (a
    validation pass is reproducible). Loops over the ``num`` samples only.

    >>> pts = torch.tensor([[[0., 0, 0], [1, 0, 0], [10, 0, 0], [9, 0, 0]]])
    >>> farthest_point_sampling(pts, 2)
    tensor([[0, 2]])
    """
    B, N, _ = points.shape
    if num > N:
        raise ValueError(f"cannot sample {num} nodes from {N} points")
    index = torch.zeros(B, num, dtype=torch.long, device=points.device)
    distance = torch.full((B, N), float("inf"), dtype=points.dtype, device=points.device)
    farthest = torch.zeros(B, dtype=torch.long, device=points.device)
    batch = torch.arange(B, device=points.device)
    for i in range(num):
        index[:, i] = farthest
        centre = points[batch, farthest].unsqueeze(1)
        distance = torch.minimum(distance, (points - centre).square().sum(-1))
        farthest = distance.argmax(-1)
    return index


def gather_points(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``points (B, N, D)`` at ``index (B, *)`` -> ``(B, *, D)``."""
    B, D = points.shape[0], points.shape[-1]
    flat = index.reshape(B, -1, 1).expand(-1, -1, D)
    return points.gather(1, flat).reshape(*index.shape, D)


def gather_features(features: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``features (B, C, M)`` at ``index (B, *)`` -> ``(B, C, *)``."""
    B, C = features.shape[:2]
    flat = index.reshape(B, 1, -1).expand(-1, C, -1)
    return features.gather(2, flat).reshape(B, C, *index.shape[1:])


def knn(query: torch.Tensor, reference: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest ``reference (B, M, 3)`` points of each ``query (B, Q, 3)``:
    distances ``(B, Q, k)`` (ascending) and indices ``(B, Q, k)`` into ``M``."""
    distance = torch.cdist(query, reference)
    return distance.topk(k, dim=-1, largest=False)


def interpolate(
    features: torch.Tensor, reference: torch.Tensor, query: torch.Tensor, k: int, eps: float = 1e-8
) -> torch.Tensor:
    """Inverse-distance interpolation of ``features (B, C, M)`` located at
    ``reference (B, M, 3)`` onto ``query (B, Q, 3)`` from the ``k`` nearest
    references, giving ``(B, C, Q)``.

    The weights are scattered into a dense ``(B, Q, M)`` matrix and applied by
    one batched product: ``M`` is a few hundred nodes, while gathering
    ``(B, C, Q, k)`` neighbour features for 20480 points would take gigabytes.

    >>> f = torch.tensor([[[0., 10.]]])
    >>> ref = torch.tensor([[[0., 0, 0], [1, 0, 0]]])
    >>> interpolate(f, ref, torch.tensor([[[0.25, 0, 0]]]), k=2)
    tensor([[[2.5000]]])
    """
    k = min(k, reference.shape[1])
    distance, index = knn(query, reference, k)
    weight = 1.0 / (distance + eps)
    weight = weight / weight.sum(-1, keepdim=True)
    dense = torch.zeros(*query.shape[:2], reference.shape[1], dtype=features.dtype, device=features.device)
    dense.scatter_(2, index, weight.to(features.dtype))
    return features @ dense.transpose(1, 2)
