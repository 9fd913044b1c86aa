"""The network parts of the monocular-depth baselines of Table 1 (their
LightningModule is :class:`deepi2p.tasks.MonoDepthRegistration`): a depth
network on the image, its depth back-projected to a cloud in the camera frame,
and the losses and errors of that depth."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from kornia.geometry.depth import warp_frame_depth
from kornia.metrics import ssim
from torch import nn

from ..errors import SettingError
from .image_encoders import IMAGENET_MEAN, IMAGENET_STD, build_resnet


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ELU(inplace=True))


class DepthNet(nn.Module):
    """A MonoDepth2-shaped depth network: a torchvision ResNet encoder and a
    U-Net decoder (nearest upsampling, skip connections at strides 16, 8, 4
    and 2), a sigmoid disparity scaled to ``[1 / max_depth, 1 / min_depth]``.

    ``forward(image (B, 3, H, W) in [0, 1]) -> depth (B, 1, H, W)`` metres
    along the optical axis; H and W multiples of 32.

    Args:
        arch: ``resnet10``, ``resnet18`` or ``resnet34`` (as :class:`ResNetEncoder`).
        pretrained: start the encoder from ImageNet's weights.
        weights_path: a local torchvision state dict of ``arch`` for the encoder.
        decoder_channels: widths of the decoder's five stages, at strides 1,
            2, 4, 8 and 16.
        min_depth, max_depth: the range of the predicted depth (m).
    """

    def __init__(
        self,
        arch: str = "resnet10",
        pretrained: bool = False,
        weights_path: str | None = None,
        decoder_channels: tuple[int, int, int, int, int] = (16, 32, 64, 128, 256),
        min_depth: float = 0.5,
        max_depth: float = 120.0,
    ) -> None:
        super().__init__()
        if not 0 < min_depth < max_depth:
            raise SettingError(f"need 0 < min_depth < max_depth, got {min_depth} and {max_depth}", self)
        resnet = build_resnet(arch, pretrained, weights_path)
        self.stem = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu)
        self.stages = nn.ModuleList(
            [nn.Sequential(resnet.maxpool, resnet.layer1), resnet.layer2, resnet.layer3, resnet.layer4]
        )
        skips = [64, 64, 128, 256, 512]  # the basic-block ResNets' widths at strides 2 .. 32
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        d = list(decoder_channels)
        # stage i: reduce to d[i], upsample to stride 2^i, merge the encoder's features of that stride
        self.reduce = nn.ModuleList()
        self.merge = nn.ModuleList()
        for i in range(4, -1, -1):
            c_in = skips[4] if i == 4 else d[i + 1]
            self.reduce.append(_block(c_in, d[i]))
            self.merge.append(_block(d[i] + (skips[i - 1] if i > 0 else 0), d[i]))
        self.head = nn.Conv2d(d[0], 1, 3, padding=1)
        self.min_disparity, self.max_disparity = 1.0 / max_depth, 1.0 / min_depth
        # start at the range's geometric middle (10 m for 0.5-120 m), not at 1 m: the log loss
        # then spends its first steps on the scene, not on an offset
        middle = (1.0 / math.sqrt(min_depth * max_depth) - self.min_disparity) / (
            self.max_disparity - self.min_disparity
        )
        nn.init.constant_(self.head.bias, math.log(middle / (1.0 - middle)))
        self.min_depth, self.max_depth = min_depth, max_depth

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        H, W = image.shape[-2:]
        if H % 32 or W % 32:
            raise ValueError(f"DepthNet needs an image size in multiples of 32, got {H}x{W}")
        x = self.stem((image - self.mean) / self.std)
        features = [x]
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        # features: strides 2, 4, 8, 16, 32
        x = features[4]
        for k, (reduce, merge) in enumerate(zip(self.reduce, self.merge)):
            i = 4 - k
            x = F.interpolate(reduce(x), scale_factor=2.0, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = merge(x)
        disparity = self.min_disparity + (self.max_disparity - self.min_disparity) * torch.sigmoid(self.head(x).float())
        return 1.0 / disparity


def back_project(depth: torch.Tensor, K: torch.Tensor, max_depth: float) -> list[torch.Tensor]:
    """Each image's pixels with ``0 < depth <= max_depth`` as camera-frame
    points: ``depth (B, 1, H, W)``, ``K (B, 3, 3)`` -> B tensors ``(n_b, 3)``."""
    B, _, H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype), torch.arange(W, dtype=depth.dtype), indexing="ij")
    pixels = torch.stack([u + 0.5, v + 0.5, torch.ones_like(u)], -1).reshape(-1, 3).to(depth.device)
    clouds = []
    for b in range(B):
        z = depth[b, 0].reshape(-1)
        keep = (z > 0) & (z <= max_depth)
        rays = pixels[keep] @ torch.linalg.inv(K[b].to(depth.dtype)).T
        clouds.append(rays * z[keep, None])
    return clouds


def depth_errors(predicted: torch.Tensor, truth: torch.Tensor, max_depth: float) -> dict[str, torch.Tensor]:
    """Per image ``abs_rel`` (mean ``|d - d*| / d*``), ``rmse`` (m) and
    ``delta1`` (share with ``max(d / d*, d* / d) < 1.25``) over the pixels with
    ``0 < d* <= max_depth`` (the KITTI depth benchmark's cap is 80 m):
    ``(B,)`` each; an image without such pixels gives NaN."""
    valid = (truth > 0) & (truth <= max_depth)
    count = valid.flatten(1).sum(1).float()
    p, t = predicted.float(), truth.float().clamp_min(1e-6)
    abs_rel = torch.where(valid, (p - t).abs() / t, 0).flatten(1).sum(1) / count
    rmse = (torch.where(valid, (p - t) ** 2, 0).flatten(1).sum(1) / count).sqrt()
    ratio = torch.maximum(p / t, t / p.clamp_min(1e-6))
    delta1 = torch.where(valid, (ratio < 1.25).float(), 0).flatten(1).sum(1) / count
    return {"abs_rel": abs_rel, "rmse": rmse, "delta1": delta1}


def photometric_error(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """MonoDepth2's per-pixel photometric error of images ``(B, 3, H, W)``:
    ``0.85 (1 - SSIM) / 2 + 0.15 |a - b|``, channel means, ``(B, 1, H, W)``."""
    structure = ((1.0 - ssim(a, b, 3)) / 2.0).clamp(0, 1).mean(1, keepdim=True)
    return 0.85 * structure + 0.15 * (a - b).abs().mean(1, keepdim=True)


def photometric_loss(
    depth: torch.Tensor, image: torch.Tensor, context_images: torch.Tensor, context_poses: torch.Tensor, K: torch.Tensor
) -> torch.Tensor:
    """The self-supervised loss of MonoDepth2 with known poses: each context
    image ``(B, C, 3, H, W)`` warped into the image's view through ``depth
    (B, 1, H, W)`` and ``context_poses (B, C, 4, 4)`` (image camera -> context
    camera), the per-pixel minimum of the photometric errors over the
    contexts, averaged over the pixels that the warp reaches and where it
    beats the unwarped context (auto-masking: static frames and objects moving
    with the camera teach nothing)."""
    depth, image, K = depth.float(), image.float(), K.float()
    warped_errors, still_errors, reached = [], [], []
    ones = torch.ones_like(depth)
    for c in range(context_images.shape[1]):
        context, pose = context_images[:, c].float(), context_poses[:, c].float()
        warped_errors.append(photometric_error(warp_frame_depth(context, depth, pose, K), image))
        still_errors.append(photometric_error(context, image))
        reached.append(warp_frame_depth(ones, depth, pose, K) > 0.999)
    warped, _ = torch.cat(warped_errors, 1).min(1, keepdim=True)
    still, _ = torch.cat(still_errors, 1).min(1, keepdim=True)
    mask = (warped < still) & torch.cat(reached, 1).any(1, keepdim=True)
    return (warped * mask).sum() / mask.sum().clamp_min(1)
