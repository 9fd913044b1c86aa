"""Point-cloud encoders: points (+ intensity, normals) -> node and global features."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..errors import SettingError
from .layers import shared_mlp
from .point_ops import farthest_point_sampling, gather_features, gather_points, knn


@dataclass
class PointFeatures:
    """What a point encoder returns (paper Sec. 4.1, Fig. 3).

    ``point_features (B, C1, N)`` per point, ``P1 (B, C1, M1)`` at ``nodes1 (B, M1, 3)``,
    ``P2 (B, C2, M2)`` at ``nodes2 (B, M2, 3)``, global ``P3 (B, C3)``.
    """

    point_features: torch.Tensor
    P1: torch.Tensor
    P2: torch.Tensor
    P3: torch.Tensor
    nodes1: torch.Tensor
    nodes2: torch.Tensor


class PointEncoder(nn.Module):
    """Base class (and LightningCLI registry) of point-cloud encoders.

    ``forward(points (B, N, 3), features (B, N, F), nodes1 (B, M1, 3) | None,
    nodes2 (B, M2, 3) | None) -> PointFeatures``. :attr:`out_channels` is
    ``(C1, C2, C3)``.
    """

    out_channels: tuple[int, int, int]


class SONetEncoder(PointEncoder):
    """The SO-Net / PointNet++ style encoder of DeepI2P (Sec. 4.1, supp. B).

    1. ``M1`` nodes by farthest point sampling; each point joins its nearest
       node, and a PointNet on its decentred coordinates and features, max-pooled
       per node, gives ``P1`` (C1 = 64 in the paper).
    2. ``M2`` nodes (a farthest point sampling of the ``M1``); a PointNet on the ``k`` nearest
       ``M1`` nodes of each (decentred coordinates + ``P1``), max-pooled over the
       ``k``, gives ``P2`` (C2 = 256).
    3. A PointNet on the ``M2`` nodes (coordinates + ``P2``) and a max gives the
       global ``P3`` (C3 = 512).

    Nodes given by the loader (batch keys ``nodes1``, ``nodes2``) are used as
    they are; otherwise they are sampled here.

    Args:
        in_features: F, extra features per point (1: intensity; 4 with normals).
        num_nodes: ``(M1, M2)``; the paper uses (128, 64), its code (128, 128).
        k: neighbours of each ``M2`` node among the ``M1`` nodes (16).
        channels: ``(C1, C2, C3)``.
        absolute_xyz: also feed each point's own coordinates to the first
            PointNet. Which points are inside is a function of position in the
            cloud frame, and this lets the decoder express it directly; the
            reference code feeds positions only to the global PointNet
            (``False``), leaving node features translation invariant.
    """

    def __init__(
        self,
        in_features: int = 1,
        num_nodes: tuple[int, int] = (128, 64),
        k: int = 16,
        channels: tuple[int, int, int] = (64, 256, 512),
        absolute_xyz: bool = True,
    ) -> None:
        super().__init__()
        c1, c2, c3 = channels
        if num_nodes[1] > num_nodes[0]:
            raise SettingError(
                f"M2 ({num_nodes[1]}) must not exceed M1 ({num_nodes[0]}): nodes2 are sampled from nodes1", self
            )
        self.num_nodes = tuple(num_nodes)
        self.k = k
        self.out_channels = (c1, c2, c3)
        self.absolute_xyz = absolute_xyz
        self.point_net = shared_mlp([3 * (1 + absolute_xyz) + in_features, c1 // 2, c1, c1])
        self.node_net = shared_mlp([3 + c1, c2 // 2, c2, c2])
        self.global_net = shared_mlp([3 + c2, c3, c3])

    def forward(
        self,
        points: torch.Tensor,
        features: torch.Tensor,
        nodes1: torch.Tensor | None = None,
        nodes2: torch.Tensor | None = None,
    ) -> PointFeatures:
        B, N, _ = points.shape
        if nodes1 is None:
            nodes1 = gather_points(points, farthest_point_sampling(points, self.num_nodes[0]))
            if nodes2 is None:
                # The first M2 samples of a farthest point sampling are one of M2.
                nodes2 = nodes1[:, : self.num_nodes[1]]
        if nodes2 is None:
            nodes2 = gather_points(nodes1, farthest_point_sampling(nodes1, self.num_nodes[1]))

        # Point-to-node grouping (SO-Net): each point to its nearest node, decentred.
        _, nearest = knn(points, nodes1, 1)
        nearest = nearest.squeeze(-1)
        local = points - gather_points(nodes1, nearest)
        inputs = [local, points, features] if self.absolute_xyz else [local, features]
        point_features = self.point_net(torch.cat(inputs, -1).transpose(1, 2))
        C1 = point_features.shape[1]
        # Features are post-ReLU (>= 0), so a zero start is neutral for the max,
        # and a node no point chose (possible with loader nodes) stays zero.
        P1 = point_features.new_zeros(B, C1, nodes1.shape[1]).scatter_reduce(
            2, nearest.unsqueeze(1).expand(-1, C1, -1), point_features, reduce="amax"
        )

        k = min(self.k, nodes1.shape[1])
        _, neighbours = knn(nodes2, nodes1, k)
        offsets = (gather_points(nodes1, neighbours) - nodes2.unsqueeze(2)).permute(0, 3, 1, 2)
        grouped = torch.cat([offsets, gather_features(P1, neighbours)], 1)
        M2 = nodes2.shape[1]
        P2 = self.node_net(grouped.flatten(2)).view(B, -1, M2, k).amax(-1)

        P3 = self.global_net(torch.cat([nodes2.transpose(1, 2), P2], 1)).amax(-1)
        return PointFeatures(point_features, P1, P2, P3, nodes1, nodes2)
