"""The decoder of DeepI2P: node and image features back to every point."""

from __future__ import annotations

import torch
from torch import nn

from ..errors import SettingError
from .image_encoders import ImageFeatures
from .layers import shared_mlp
from .point_encoders import PointFeatures
from .point_ops import interpolate


class Decoder(nn.Module):
    """The point-wise decoder (Sec. 4.1, supp. B), coarse to fine.

    1. At the ``M2`` nodes: ``[I3, I2~, P3, P2]`` -> shared MLP.
    2. Inverse-distance interpolation (``k_interp`` nearest) to the ``M1``
       nodes, concatenated with ``[I1~, P1]`` -> shared MLP.
    3. Interpolation to all ``N`` points, concatenated with the per-point
       features of the encoder -> shared MLP: ``(B, C_out, N)``.

    ``forward(points (B, N, 3), point: PointFeatures, image: ImageFeatures,
    fused: (I1~ (B, C_I1, M1), I2~ (B, C_I2, M2))) -> (B, C_out, N)``.

    The encoders' widths are the model's (:meth:`bind`: their
    ``out_channels``); given here, they must agree with them.

    Args:
        point_channels: ``(C_P1, C_P2, C_P3)`` of the point encoder.
        image_channels: ``(C_I1, C_I2, C_I3)`` of the image encoder.
        channels: widths of the three MLPs; the last is :attr:`out_channels`.
        k_interp: neighbours of each interpolation (16 in the paper, 3 in its code).
    """

    def __init__(
        self,
        point_channels: tuple[int, int, int] | None = None,
        image_channels: tuple[int, int, int] | None = None,
        channels: tuple[int, int, int] = (512, 128, 256),
        k_interp: int = 16,
    ) -> None:
        super().__init__()
        self.given = (point_channels, image_channels)
        self.channels = tuple(channels)
        self.k_interp = k_interp
        self.out_channels = channels[2]
        if None not in self.given:
            self.bind(point_channels, image_channels)

    def bind(self, point_channels: tuple[int, ...], image_channels: tuple[int, ...]) -> None:
        """Fit the decoder to encoders of these output widths (the model's),
        or raise a :class:`~deepi2p.errors.SettingError` where a width it was given disagrees."""
        derived = (tuple(point_channels), tuple(image_channels))
        if any(given is not None and tuple(given) != value for given, value in zip(self.given, derived)):
            raise SettingError(
                f"(point_channels, image_channels) are {self.given}, the encoders give {derived}: "
                "leave them out (the model sets them)",
                self,
            )
        if hasattr(self, "node2_net"):
            return
        (p1, p2, p3), (i1, i2, i3), (d2, d1, d0) = *derived, self.channels
        self.point_channels, self.image_channels = derived
        self.node2_net = shared_mlp([i3 + i2 + p3 + p2, d2, d2])
        self.node1_net = shared_mlp([d2 + i1 + p1, d1, d1])
        self.point_net = shared_mlp([d1 + p1, d0, d0])

    def forward(
        self,
        points: torch.Tensor,
        point: PointFeatures,
        image: ImageFeatures,
        fused: tuple[torch.Tensor, torch.Tensor],
    ) -> torch.Tensor:
        fused1, fused2 = fused
        M2 = point.P2.shape[2]
        x = torch.cat(
            [image.I3.unsqueeze(2).expand(-1, -1, M2), fused2, point.P3.unsqueeze(2).expand(-1, -1, M2), point.P2], 1
        )
        x = self.node2_net(x)
        x = interpolate(x, point.nodes2, point.nodes1, self.k_interp)
        x = self.node1_net(torch.cat([x, fused1, point.P1], 1))
        # point_net's first 1x1 convolution (no bias) of [interpolated x, point
        # features] as its x columns applied at the M1 nodes before the
        # interpolation, which is linear: the same function and parameters at
        # M1 instead of N points for those columns.
        weight = self.point_net[0].weight
        width = x.shape[1]
        x = interpolate(nn.functional.conv1d(x, weight[:, :width]), point.nodes1, points, self.k_interp)
        return self.point_net[1:](x + nn.functional.conv1d(point.point_features, weight[:, width:]))
