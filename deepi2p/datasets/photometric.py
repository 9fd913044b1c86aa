"""Photometric augmentation of training images on the batch (kornia): what a
real camera does to an image that a rendered one does not, drawn at random so
that the network learns not to rely on it.

A data module applies it in ``on_after_batch_transfer`` to ``batch["image"]``
of training batches only (on the GPU when training there); labels do not
change, since nothing moves a pixel.
"""

from __future__ import annotations

import kornia.augmentation as K
import torch
from torch import nn

from ..errors import SettingError


class PhotometricAugmentation:
    """Exposure, white balance, vignetting, blur, sensor noise, JPEG and cut-out.

    Args:
        exposure: largest gain of the exposure (drawn in ``[1 / exposure,
            exposure]``, then clipped to [0, 1]: a bright sky saturates as
            KITTI's does) and gamma spread (``[1 / (1 + g), 1 + g]`` with
            ``g = exposure - 1``), with probability 0.8. 1 disables it.
        white_balance: probability of a black-body white balance shift.
        vignetting: probability of a darkening Gaussian illumination field.
        blur: probability of a Gaussian (sigma 0.1-1.2 px) or, a quarter of
            those times, a motion blur.
        noise: std of the Gaussian sensor noise (0 disables it), drawn half the time.
        jpeg: probability of JPEG compression at quality 40-95.
        cutout: probability of erasing one rectangle (2-15% of the image).
    """

    def __init__(
        self,
        exposure: float = 2.0,
        white_balance: float = 0.5,
        vignetting: float = 0.3,
        blur: float = 0.5,
        noise: float = 0.03,
        jpeg: float = 0.3,
        cutout: float = 0.5,
    ) -> None:
        if exposure < 1.0:
            raise SettingError(f"exposure must be >= 1 (1 disables it), not {exposure}", self)
        for name, p in (
            ("white_balance", white_balance),
            ("vignetting", vignetting),
            ("blur", blur),
            ("jpeg", jpeg),
            ("cutout", cutout),
        ):
            if not 0.0 <= p <= 1.0:
                raise SettingError(f"{name} is a probability in [0, 1], not {p}", self)
        if noise < 0:
            raise SettingError(f"noise must be >= 0, not {noise}", self)
        self.settings = dict(
            exposure=exposure,
            white_balance=white_balance,
            vignetting=vignetting,
            blur=blur,
            noise=noise,
            jpeg=jpeg,
            cutout=cutout,
        )
        g = exposure - 1.0
        steps = []
        if exposure > 1.0:
            steps.append(K.RandomGamma(gamma=(1.0 / (1.0 + g), 1.0 + g), gain=(1.0 / exposure, exposure), p=0.8))
        if white_balance:
            steps.append(K.RandomPlanckianJitter(mode="blackbody", p=white_balance))
        if vignetting:
            steps.append(
                K.RandomGaussianIllumination(
                    gain=(0.05, 0.3), center=(0.3, 0.7), sigma=(0.3, 1.0), sign=(-1.0, -1.0), p=vignetting
                )
            )
        if blur:
            steps.append(K.RandomGaussianBlur(5, (0.1, 1.2), p=0.75 * blur))
            steps.append(K.RandomMotionBlur(5, (-90.0, 90.0), (-1.0, 1.0), p=0.25 * blur))
        if noise:
            steps.append(K.RandomGaussianNoise(std=noise, p=0.5))
        self.steps = nn.Sequential(*steps)
        # JPEG needs [0, 1] input, so it comes after the clamp.
        self.jpeg = K.RandomJPEG(jpeg_quality=(40.0, 95.0), p=jpeg) if jpeg else None
        self.cutout = K.RandomErasing(scale=(0.02, 0.15), ratio=(0.3, 3.3), p=cutout) if cutout else None

    @torch.no_grad()
    def __call__(self, image: torch.Tensor) -> torch.Tensor:
        """``image (B, 3, H, W)`` in [0, 1] -> the augmented batch, same shape, in [0, 1]."""
        out = self.steps(image.float()).clamp_(0.0, 1.0)
        if self.jpeg is not None:
            out = self.jpeg(out).clamp_(0.0, 1.0)
        if self.cutout is not None:
            out = self.cutout(out)
        return out.to(image.dtype)

    def config(self) -> dict:
        """``class_path`` and ``init_args``, as YAML and a checkpoint's hyper-parameters keep it."""
        return {"class_path": f"{type(self).__module__}.{type(self).__name__}", "init_args": dict(self.settings)}
