"""The monocular-depth baselines of Table 1: a depth network on the image, its
depth back-projected to a cloud in the camera frame, and that cloud registered
to the lidar cloud (the paper's "MonoDepth2 + GT-ICP" and "MonoDepth2 + USIP"
rows, with ISS + FPFH standing in for USIP)."""

from __future__ import annotations

import math
import time

import numpy as np
import torch
import torch.nn.functional as F
from kornia.geometry.depth import warp_frame_depth
from kornia.losses import inverse_depth_smoothness_loss
from kornia.metrics import ssim
from torch import nn
from torchmetrics import MeanMetric

from ..components import as_instance
from ..errors import SettingError
from ..solvers.base import SolverResult
from ..solvers.clouds import CloudRegistration, FeatureRANSAC, GroundTruthICP
from .image_encoders import IMAGENET_MEAN, IMAGENET_STD, build_resnet
from .registration_module import STAGES, RegistrationModule, Schedule, Solved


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


class MonoDepthRegistration(RegistrationModule):
    """Depth from the image, then cloud-to-cloud registration to the lidar.

    Training: ``supervised_weight`` times the log-depth L1 loss against the
    batch's ``depth (B, 1, H, W)`` (the data module's ``depth: true``; on the
    synthetic world the ray-cast depth) on the pixels with ``0 < d* <=
    max_depth``, plus, as MonoDepth2 trains without depth, ``photometric_weight``
    times :func:`photometric_loss` from the neighbouring frames and their
    poses (the data module's ``context_offsets``, e.g. ``[-1, 1]``) and
    ``smoothness_weight`` times kornia's edge-aware smoothness of the mean-
    normalised disparity. Validation and test log
    ``<stage>/depth_abs_rel``, ``depth_rmse`` and ``depth_delta1`` (image
    means, capped at ``eval_max_depth``) and, for each of ``registrations``,
    the pose errors as ``<stage>/<registration>/rte`` etc.: the predicted
    depth within ``cloud_max_depth`` back-projected (at most
    ``cloud_points`` of its pixels, a fixed random subset) is the target, the
    batch's points the source, the true pose the start (used only by
    :class:`GroundTruthICP`, which also keeps only the points it puts in view).

    Args:
        depth_net: the depth network (:class:`DepthNet`).
        registrations: cloud registrations scored on the predicted cloud.
        cloud_points: pixels of the predicted depth kept as the target cloud.
        cloud_max_depth: farthest predicted depth kept (m); the lidar points
            are within the preprocessing's ``max_range``.
        eval_max_depth: the depth metrics' cap (m).
        max_solve_batches: register at most this many validation batches per
            epoch (all test batches are registered).
        supervised_weight: weight of the depth-supervised loss (0: none, no
            depth needed in training).
        photometric_weight: weight of the self-supervised photometric loss
            (0: none; otherwise the batches need ``context_images`` and ``context_poses``).
        smoothness_weight: weight of the disparity smoothness, with the photometric loss.
        schedule: Adam's rate and its step decay (:class:`~deepi2p.models.Schedule`).
    """

    loss_names = ("loss", "depth_loss", "photometric_loss")

    def __init__(
        self,
        depth_net: DepthNet | None = None,
        registrations: list[CloudRegistration] | None = None,
        cloud_points: int = 8192,
        cloud_max_depth: float = 80.0,
        eval_max_depth: float = 80.0,
        max_solve_batches: int | None = None,
        supervised_weight: float = 1.0,
        photometric_weight: float = 0.0,
        smoothness_weight: float = 1e-3,
        schedule: Schedule = Schedule(step_epochs=4),
    ) -> None:
        registrations = [
            as_instance(r, CloudRegistration)
            for r in (registrations if registrations is not None else [GroundTruthICP(), FeatureRANSAC()])
        ]
        super().__init__([r.name for r in registrations], schedule)
        self._save_hyperparameters(("depth_net", "registrations"))
        self.depth_net = as_instance(depth_net if depth_net is not None else DepthNet(), DepthNet)
        self.registrations = registrations
        self.cloud_points = cloud_points
        self.cloud_max_depth = cloud_max_depth
        self.eval_max_depth = eval_max_depth
        self.max_solve_batches = max_solve_batches
        if supervised_weight <= 0 and photometric_weight <= 0:
            raise ValueError(
                "supervised_weight or photometric_weight must be positive: nothing would train the network"
            )
        self.supervised_weight = supervised_weight
        self.photometric_weight = photometric_weight
        self.smoothness_weight = smoothness_weight
        self.depth_metrics = nn.ModuleDict(
            {f"{stage}_{name}": MeanMetric() for stage in STAGES for name in ("abs_rel", "rmse", "delta1")}
        )

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """``depth (B, 1, H, W)`` in metres."""
        return self.depth_net(batch["image"])

    def depth_loss(self, depth: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
        """Mean ``|log d - log d*|`` over the pixels with ``0 < d* <= max_depth``."""
        valid = (truth > 0) & (truth <= self.depth_net.max_depth)
        if not valid.any():
            return depth.sum() * 0.0
        return (depth[valid].log() - truth[valid].log()).abs().mean()

    def training_losses(self, depth: torch.Tensor, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``loss`` (the weighted sum) and the terms in use, of ``depth (B, 1, H, W)``."""
        terms, total = {}, depth.sum() * 0.0
        if self.supervised_weight > 0:
            if "depth" not in batch:
                raise KeyError(
                    "MonoDepthRegistration with supervised_weight > 0 trains on depth maps: "
                    "set the data module's depth: true"
                )
            terms["depth_loss"] = self.depth_loss(depth, batch["depth"])
            total = total + self.supervised_weight * terms["depth_loss"]
        if self.photometric_weight > 0:
            if "context_images" not in batch:
                raise KeyError(
                    "MonoDepthRegistration with photometric_weight > 0 needs neighbouring frames: "
                    "set the data module's context_offsets, e.g. [-1, 1]"
                )
            terms["photometric_loss"] = photometric_loss(
                depth, batch["image"], batch["context_images"], batch["context_poses"], batch["K"]
            )
            smooth = inverse_depth_smoothness_loss(
                1.0 / depth.float() / (1.0 / depth.float()).mean((2, 3), keepdim=True), batch["image"]
            )
            total = total + self.photometric_weight * terms["photometric_loss"] + self.smoothness_weight * smooth
        return {"loss": total, **terms}

    def _step(self, batch: dict[str, torch.Tensor], stage: str) -> tuple[torch.Tensor, torch.Tensor | None]:
        depth = self(batch)
        # validation and test score the depth (when the data has it) and the poses; their
        # losses only where the batch has what the training objective needs
        trainable = (self.supervised_weight == 0 or "depth" in batch) and (
            self.photometric_weight == 0 or "context_images" in batch
        )
        if stage != "train" and not trainable:
            return depth, None
        losses = self.training_losses(depth, batch)
        self._log_losses(stage, losses, depth.shape[0])
        return depth, losses["loss"]

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")[1]

    def _evaluate(self, stage: str, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved | None:
        depth, _ = self._step(batch, stage)
        errors = depth_errors(depth.detach(), batch["depth"], self.eval_max_depth) if "depth" in batch else {}
        for name, values in errors.items():
            values = values[torch.isfinite(values)]
            if len(values):
                metric = self.depth_metrics[f"{stage}_{name}"]
                metric.update(values)
                self.log(f"{stage}/depth_{name}", metric, on_step=False, on_epoch=True, batch_size=len(values))
        if not self.should_solve(stage, batch_idx):
            return None
        return self.record_solve(stage, batch, depth.detach(), batch_idx)

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved | None:
        return self._evaluate("val", batch, batch_idx)

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved | None:
        return self._evaluate("test", batch, batch_idx)

    @torch.no_grad()
    def solve(self, batch: dict[str, torch.Tensor], out: torch.Tensor, batch_idx: int, labels=None):
        """Register the back-projected depth ``out`` to the batch's points with
        every registration: ``({}, results, seconds)``, the interface of
        :meth:`DeepI2P.solve` for ``deepi2p evaluate``."""
        if labels is not None:
            raise ValueError("MonoDepthRegistration registers clouds: it has no labels for --oracle")
        clouds = back_project(out.float().cpu(), batch["K"].float().cpu(), self.cloud_max_depth)
        generator = np.random.default_rng(batch_idx)
        targets = []
        for cloud in clouds:
            if len(cloud) > self.cloud_points:
                cloud = cloud[np.sort(generator.choice(len(cloud), self.cloud_points, replace=False))]
            targets.append(cloud.double().numpy())
        points = batch["points"].detach().double().cpu().numpy()
        G_gt = batch["G_gt"].detach().double().cpu().numpy()
        K = batch["K"].detach().double().cpu().numpy()
        image_size = tuple(batch["image"].shape[-2:])
        results, seconds = {}, {}
        for registration in self.registrations:
            start = time.perf_counter()
            poses, fitness = zip(
                *(registration(points[b], targets[b], G_gt[b], K[b], image_size) for b in range(len(points)))
            )
            seconds[registration.name] = time.perf_counter() - start
            pose = torch.from_numpy(np.stack(poses)).float().to(out.device)
            fitness = torch.tensor(fitness, dtype=torch.float32, device=out.device)
            solved = torch.tensor([registration.accepts(f) for f in fitness.tolist()], device=out.device)
            results[registration.name] = SolverResult(pose, 1.0 - fitness, solved)
        return {}, results, seconds

    def predict_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> dict[str, torch.Tensor]:
        """``{"depth": (B, 1, H, W)}``."""
        return {"depth": self(batch)}
