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

    def bind(
        self, point_channels: tuple[int, ...], image_channels: tuple[int, ...], image_size: tuple[int, int]
    ) -> None:
        """Fit this fusion to encoders of these output widths and images of
        ``image_size`` (what the model it joins derives them from), or raise a
        :class:`~deepi2p.errors.SettingError` where a width or size it was
        given disagrees; a fusion without weights fits any."""


class AttentionFusion(Fusion):
    """The attention of DeepI2P (Sec. 4.1): the global image feature ``I3``,
    stacked with each node's feature, goes through a shared MLP that scores
    every position of the image feature map, ``S (H_att W_att) x M``; the
    node's image feature is the ``S``-weighted sum of the map. Done at both
    levels: ``(P1, I1)`` at stride 16 and ``(P2, I2)`` at stride 32.

    The scores are a softmax over image positions (a weighted average); the
    reference code averages unnormalised scores instead, which only rescales.

    The image size and the encoders' widths are the model's
    (:meth:`~Fusion.bind`: the data's image size, the encoders'
    ``out_channels``); given here, they must agree with it.

    Args:
        image_size: ``(H, W)`` of the input image, which fixes the number of
            scored positions ``(H/16)(W/16)`` and ``(H/32)(W/32)``.
        node_channels: ``(C_P1, C_P2)`` of the point encoder.
        global_channels: ``C_I3`` of the image encoder.
        hidden: width of the hidden layer of the scoring MLPs (256 in the reference).
    """

    def __init__(
        self,
        image_size: tuple[int, int] | None = None,
        node_channels: tuple[int, int] | None = None,
        global_channels: int | None = None,
        hidden: int = 256,
    ) -> None:
        super().__init__()
        self.given = (image_size, node_channels, global_channels)
        self.hidden = hidden
        if None not in self.given:
            self._build(tuple(image_size), tuple(node_channels), global_channels)

    def _build(self, image_size: tuple[int, int], node_channels: tuple[int, int], global_channels: int) -> None:
        H, W = image_size
        if H % 32 or W % 32:
            raise SettingError(f"image size {H}x{W} is not a multiple of 32", self)
        self.image_size, self.node_channels, self.global_channels = (H, W), node_channels, global_channels
        self.feature_sizes = ((H // 16, W // 16), (H // 32, W // 32))
        self.score1 = shared_mlp([node_channels[0] + global_channels, self.hidden, (H // 16) * (W // 16)], False)
        self.score2 = shared_mlp([node_channels[1] + global_channels, self.hidden, (H // 32) * (W // 32)], False)

    def bind(
        self, point_channels: tuple[int, ...], image_channels: tuple[int, ...], image_size: tuple[int, int]
    ) -> None:
        derived = (tuple(image_size), tuple(point_channels[:2]), image_channels[2])
        if any(given is not None and tuple(given) != value for given, value in zip(self.given[:2], derived[:2])) or (
            self.given[2] not in (None, derived[2])
        ):
            raise SettingError(
                f"(image_size, node_channels, global_channels) are {self.given}, the data and the encoders give "
                f"{derived}: leave them out (the model sets them)",
                self,
            )
        if not hasattr(self, "score1"):
            self._build(*derived)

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
