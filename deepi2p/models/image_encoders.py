"""Image encoders: an image -> feature maps at strides 16 and 32 and a global feature."""

from __future__ import annotations

import socket
from dataclasses import dataclass
from pathlib import Path
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Iterator, Literal
from urllib.error import URLError
from urllib.parse import urlparse

import torch
import torchvision
from torch import nn


# torchvision's ImageNet statistics: the normalisation belongs to the encoder
# (CONVENTIONS.md), since the loader hands over images in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

def _resnet10(weights=None) -> torchvision.models.ResNet:
    """torchvision's ResNet with one basic block per stage (no ImageNet weights):
    the layout of ResNet-18 at ~55% of its cost, for CPU-sized models."""
    return torchvision.models.ResNet(torchvision.models.resnet.BasicBlock, [1, 1, 1, 1])


_ARCHS = {
    "resnet10": (_resnet10, None),
    "resnet18": (torchvision.models.resnet18, torchvision.models.ResNet18_Weights.IMAGENET1K_V1),
    "resnet34": (torchvision.models.resnet34, torchvision.models.ResNet34_Weights.IMAGENET1K_V1),
}


@dataclass
class ImageFeatures:
    """What an image encoder returns (paper Sec. 4.1): ``I1 (B, C1, H/16, W/16)``,
    ``I2 (B, C2, H/32, W/32)`` and the global ``I3 (B, C3)``."""

    I1: torch.Tensor
    I2: torch.Tensor
    I3: torch.Tensor


class ImageEncoder(nn.Module):
    """Base class (and LightningCLI registry) of image encoders.

    ``forward(image (B, 3, H, W) in [0, 1]) -> ImageFeatures``; :attr:`out_channels`
    is ``(C1, C2, C3)``.
    """

    out_channels: tuple[int, int, int]


class WeightsUnavailableError(RuntimeError):
    """ImageNet weights that are neither in the torch hub cache nor downloadable
    (an offline machine); the message says where to put the file."""


# Set while a checkpoint rebuilds its model: its weights replace ImageNet's.
_REBUILDING = ContextVar("deepi2p_rebuilding_from_checkpoint", default=False)


@contextmanager
def without_pretrained_weights() -> Iterator[None]:
    """Within it, :class:`ResNetEncoder` starts from random weights whatever
    ``pretrained`` / ``weights_path`` say: a checkpoint being loaded holds the
    trained weights, and loading it must not fetch ImageNet's (nor fail offline)."""
    token = _REBUILDING.set(True)
    try:
        yield
    finally:
        _REBUILDING.reset(token)


def imagenet_state_dict(arch: str, timeout: float = 10.0) -> dict[str, torch.Tensor]:
    """torchvision's ImageNet weights of ``arch``, from the torch hub cache or
    downloaded with a ``timeout`` (s) per socket operation, so that an offline
    machine fails at once with a message instead of hanging."""
    weights = _ARCHS[arch][1]
    if weights is None:
        raise ValueError(f"torchvision has no ImageNet weights for {arch}: use pretrained=False")
    cached = Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(weights.url).path).name
    if cached.is_file():
        return torch.load(cached, map_location="cpu", weights_only=True)
    previous = socket.getdefaulttimeout()
    socket.setdefaulttimeout(timeout)
    try:
        return weights.get_state_dict(progress=False)
    except (URLError, OSError) as error:
        raise WeightsUnavailableError(
            f"could not download the ImageNet weights of {arch} from {weights.url} ({error}). "
            f"Offline: copy that file to {cached}, or set the image encoder's weights_path (a local copy) or pretrained: false."
        ) from error
    finally:
        socket.setdefaulttimeout(previous)


def build_resnet(arch: str, pretrained: bool = False, weights_path: str | None = None,
                 download_timeout: float = 10.0) -> torchvision.models.ResNet:
    """torchvision's ResNet ``arch`` (``resnet10``, ``resnet18``, ``resnet34``)
    with the weights of ``weights_path`` (a local state dict), else ImageNet's
    when ``pretrained`` (:func:`imagenet_state_dict`), else random; random
    too while a checkpoint rebuilds its model (:func:`without_pretrained_weights`)."""
    if arch not in _ARCHS:
        raise ValueError(f"arch must be one of {sorted(_ARCHS)}, got {arch!r}")
    resnet = _ARCHS[arch][0](weights=None)
    rebuilding = _REBUILDING.get()
    if weights_path is not None and not rebuilding:
        resnet.load_state_dict(torch.load(weights_path, map_location="cpu", weights_only=True))
    elif pretrained and not rebuilding:
        resnet.load_state_dict(imagenet_state_dict(arch, download_timeout))
    return resnet


class ResNetEncoder(ImageEncoder):
    """torchvision ResNet-34 (the paper's), ResNet-18 or a ResNet-10 as the image encoder.

    ``I1`` is the output of ``layer3`` (stride 16, 256 channels), ``I2`` of
    ``layer4`` (stride 32, 512 channels), ``I3`` its global average (512).

    Args:
        arch: ``"resnet34"``, ``"resnet18"`` or ``"resnet10"`` (one block per
            stage, no ImageNet weights; the CPU demo's).
        pretrained: start from torchvision's ImageNet weights (hub cache or a
            download that fails fast offline, see :func:`imagenet_state_dict`).
        weights_path: a local torchvision state-dict file of ``arch``, used
            instead of the download.
        channels: ``(C1, C2, C3)``; when given, 1x1 convolutions (and a linear
            layer for ``I3``) project the ResNet features to these widths, for
            small models. ``None`` keeps (256, 512, 512).
        download_timeout: seconds per socket operation of the download.
    """

    def __init__(
        self,
        arch: Literal["resnet10", "resnet18", "resnet34"] = "resnet34",
        pretrained: bool = False,
        weights_path: str | None = None,
        channels: tuple[int, int, int] | None = None,
        download_timeout: float = 10.0,
    ) -> None:
        super().__init__()
        resnet = build_resnet(arch, pretrained, weights_path, download_timeout)
        self.stem = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu, resnet.maxpool, resnet.layer1, resnet.layer2)
        self.layer3 = resnet.layer3
        self.layer4 = resnet.layer4
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if channels is None:
            self.project1 = self.project2 = self.project3 = nn.Identity()
            self.out_channels = (256, 512, 512)
        else:
            c1, c2, c3 = channels
            self.project1 = nn.Conv2d(256, c1, 1)
            self.project2 = nn.Conv2d(512, c2, 1)
            self.project3 = nn.Linear(512, c3)
            self.out_channels = (c1, c2, c3)

    def forward(self, image: torch.Tensor) -> ImageFeatures:
        x = self.stem((image - self.mean) / self.std)
        s16 = self.layer3(x)
        s32 = self.layer4(s16)
        return ImageFeatures(self.project1(s16), self.project2(s32), self.project3(s32.mean((2, 3))))
