"""The monocular-depth baselines of Table 1 as a LightningModule: a depth
network on the image (:mod:`deepi2p.models.depth`), its depth back-projected
to a cloud in the camera frame, and that cloud registered to the lidar cloud
(the paper's "MonoDepth2 + GT-ICP" and "MonoDepth2 + USIP" rows, with ISS +
FPFH standing in for USIP)."""

from __future__ import annotations

import time

import numpy as np
import torch
from kornia.losses import inverse_depth_smoothness_loss
from torch import nn
from torchmetrics import MeanMetric

from ..models.depth import DepthNet, back_project, depth_errors, photometric_loss
from ..solvers.base import SolverResult
from ..solvers.clouds import CloudRegistration, FeatureRANSAC, GroundTruthICP
from ..upgrade import as_instance
from .base import STAGES, RegistrationModule, Solved
from .schedule import Schedule, Solving


class MonoDepthRegistration(RegistrationModule):
    """Depth from the image, then cloud-to-cloud registration to the lidar.

    Training: ``supervised_weight`` times the log-depth L1 loss against the
    batch's ``depth (B, 1, H, W)`` (the data module's ``depth: true``; on the
    synthetic world the ray-cast depth) on the pixels with ``0 < d* <=
    max_depth``, plus, as MonoDepth2 trains without depth, ``photometric_weight``
    times :func:`~deepi2p.models.depth.photometric_loss` from the neighbouring frames and their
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
        depth_net: the depth network (:class:`~deepi2p.models.DepthNet`).
        registrations: cloud registrations scored on the predicted cloud.
        cloud_points: pixels of the predicted depth kept as the target cloud.
        cloud_max_depth: farthest predicted depth kept (m); the lidar points
            are within the preprocessing's ``max_range``.
        eval_max_depth: the depth metrics' cap (m).
        solving: how many validation batches are registered, every how many
            epochs (all test batches are: :class:`~deepi2p.tasks.Solving`).
        supervised_weight: weight of the depth-supervised loss (0: none, no
            depth needed in training).
        photometric_weight: weight of the self-supervised photometric loss
            (0: none; otherwise the batches need ``context_images`` and ``context_poses``).
        smoothness_weight: weight of the disparity smoothness, with the photometric loss.
        schedule: Adam's rate and its step decay (:class:`~deepi2p.tasks.Schedule`).
    """

    loss_names = ("loss", "depth_loss", "photometric_loss")

    def __init__(
        self,
        depth_net: DepthNet | None = None,
        registrations: list[CloudRegistration] | None = None,
        cloud_points: int = 8192,
        cloud_max_depth: float = 80.0,
        eval_max_depth: float = 80.0,
        solving: Solving = Solving(),
        supervised_weight: float = 1.0,
        photometric_weight: float = 0.0,
        smoothness_weight: float = 1e-3,
        schedule: Schedule = Schedule(step_epochs=4),
    ) -> None:
        registrations = [
            as_instance(r, CloudRegistration)
            for r in (registrations if registrations is not None else [GroundTruthICP(), FeatureRANSAC()])
        ]
        super().__init__([r.name for r in registrations], schedule, solving)
        self._save_hyperparameters(("depth_net", "registrations"))
        self.depth_net = as_instance(depth_net if depth_net is not None else DepthNet(), DepthNet)
        self.registrations = registrations
        self.cloud_points = cloud_points
        self.cloud_max_depth = cloud_max_depth
        self.eval_max_depth = eval_max_depth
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
