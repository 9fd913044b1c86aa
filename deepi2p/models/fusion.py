"""Fusion of image features into the point-cloud nodes (paper Sec. 4.1, Fig. 3)."""

from __future__ import annotations

import torch
from torch import nn

from ..errors import SettingError
from .image_encoders import ImageFeatures
from .layers import shared_mlp
from .point_encoders import PointFeatures


class Fusion(nn.Module):
    """Base class (and LightningCLI registry) of image-to-node fusion.

    ``forward(image: ImageFeatures, points: PointFeatures) -> (I1~ (B, C_I1, M1),
    I2~ (B, C_I2, M2))``: one image feature per node at each level.
    """

    def check(
        self, point_channels: tuple[int, ...], image_channels: tuple[int, ...], image_size: tuple[int, int]
    ) -> None:
        """Raise ``ValueError`` unless this fusion fits encoders of these output
        widths and images of ``image_size``; a fusion without weights fits any."""


class AttentionFusion(Fusion):
    """The attention of DeepI2P (Sec. 4.1): the global image feature ``I3``,
    stacked with each node's feature, goes through a shared MLP that scores
    every position of the image feature map, ``S (H_att W_att) x M``; the
    node's image feature is the ``S``-weighted sum of the map. Done at both
    levels: ``(P1, I1)`` at stride 16 and ``(P2, I2)`` at stride 32.

    The scores are a softmax over image positions (a weighted average); the
    reference code averages unnormalised scores instead, which only rescales.

    Args:
        image_size: ``(H, W)`` of the input image, which fixes the number of
            scored positions ``(H/16)(W/16)`` and ``(H/32)(W/32)``.
        node_channels: ``(C_P1, C_P2)`` of the point encoder.
        global_channels: ``C_I3`` of the image encoder.
        hidden: width of the hidden layer of the scoring MLPs (256 in the reference).
    """

    def __init__(
        self,
        image_size: tuple[int, int] = (160, 512),
        node_channels: tuple[int, int] = (64, 256),
        global_channels: int = 512,
        hidden: int = 256,
    ) -> None:
        super().__init__()
        H, W = image_size
        if H % 32 or W % 32:
            raise SettingError(f"image size {H}x{W} is not a multiple of 32", self)
        self.image_size = (H, W)
        self.node_channels = tuple(node_channels)
        self.global_channels = global_channels
        self.feature_sizes = ((H // 16, W // 16), (H // 32, W // 32))
        self.score1 = shared_mlp([node_channels[0] + global_channels, hidden, (H // 16) * (W // 16)], False)
        self.score2 = shared_mlp([node_channels[1] + global_channels, hidden, (H // 32) * (W // 32)], False)

    def check(
        self, point_channels: tuple[int, ...], image_channels: tuple[int, ...], image_size: tuple[int, int]
    ) -> None:
        expected = (self.node_channels, self.global_channels, self.image_size)
        actual = (tuple(point_channels[:2]), image_channels[2], tuple(image_size))
        if expected != actual:
            raise SettingError(
                f"AttentionFusion has (node_channels, global_channels, image_size) = {expected}, "
                f"the encoders and the model give {actual}: set them to agree"
            )

    def forward(self, image: ImageFeatures, points: PointFeatures) -> tuple[torch.Tensor, torch.Tensor]:
        for level, (feature_map, size) in enumerate(zip((image.I1, image.I2), self.feature_sizes), 1):
            if tuple(feature_map.shape[2:]) != size:
                raise ValueError(
                    f"I{level} is {tuple(feature_map.shape[2:])}, AttentionFusion was built for "
                    f"{size} (image_size={self.image_size}): set image_size to the input images' size"
                )
        fused1 = self._attend(image.I1, image.I3, points.P1, self.score1)
        fused2 = self._attend(image.I2, image.I3, points.P2, self.score2)
        return fused1, fused2

    @staticmethod
    def _attend(feature_map, global_feature, nodes, score) -> torch.Tensor:
        M = nodes.shape[2]
        stacked = torch.cat([nodes, global_feature.unsqueeze(2).expand(-1, -1, M)], 1)
        weights = score(stacked).softmax(1)  # (B, H_att W_att, M)
        return feature_map.flatten(2) @ weights


class NoFusion(Fusion):
    """No attention (Table 2, "noAtten."): every node gets the same image
    feature, the plain average of the map at its level. It is the attention
    with uniform weights, so the decoder and its widths stay unchanged."""

    def forward(self, image: ImageFeatures, points: PointFeatures) -> tuple[torch.Tensor, torch.Tensor]:
        fused1 = image.I1.mean((2, 3)).unsqueeze(2).expand(-1, -1, points.P1.shape[2])
        fused2 = image.I2.mean((2, 3)).unsqueeze(2).expand(-1, -1, points.P2.shape[2])
        return fused1, fused2
