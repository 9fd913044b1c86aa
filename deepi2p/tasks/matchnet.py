"""The 2D3D-MatchNet baseline of Table 1 (Feng et al., ICRA 2019) as a
LightningModule: its keypoints, descriptor branches and triplet loss are
:mod:`deepi2p.models.matchnet`'s."""

from __future__ import annotations

import math
import time

import numpy as np
import torch
from torch import nn
from torchmetrics import MeanMetric

from ..geometry import project_points_masked, transform_points
from ..models.matchnet import (
    Descriptors,
    ImagePatchNet,
    Keypoints,
    PointPatchNet,
    Triplets,
    detect_keypoints,
    image_patches,
    mutual_matches,
    point_patches,
    triplet_loss,
)
from ..solvers.base import PoseSolver
from ..solvers.clouds import iss_keypoints
from ..solvers.grid_pnp import MatchPnPSolver
from ..upgrade import as_instance
from .base import STAGES, RegistrationModule, Solved
from .schedule import Schedule, Solving


class MatchNet2D3D(RegistrationModule):
    """2D-3D keypoint matching in the spirit of 2D3D-MatchNet (Feng et al.).

    ``forward(batch) -> dict`` of per-pair lists: ``keypoints_3d`` (``(n_b,)``
    long ISS indices into ``points``), ``descriptors_3d`` (``(n_b, D)``),
    ``keypoints_2d`` (``(m_b, 2)`` float64 pixels of the detector),
    ``descriptors_2d`` (``(m_b, D)``), and ``seconds``, the time it took.
    :meth:`solve` matches the descriptors (mutual nearest neighbours, an
    optional ratio test) and runs RANSAC EPnP on the matches: the pose maps
    the point-cloud frame to the camera frame; a failed solve is the
    identity with ``success`` False and an infinite cost (the cost is the
    share of matches that are not RANSAC inliers). Its errors are logged as
    ``<stage>/2D3D-MatchNet/rte`` etc.

    Training: the ISS keypoints of each cloud that project (true pose, ``K``)
    into the image at depth above ``keypoints.min_depth`` and
    ``keypoints.border`` px inside its edges are anchors, the image patch at
    their projection the positive, :func:`~deepi2p.models.triplet_loss` with
    ``triplets.random_negatives`` extra random patches per image. Logged:
    ``train/loss``, ``<stage>/loss`` (the same loss on the
    validation / test pairs), ``<stage>/correspondences`` (anchors per pair)
    and ``<stage>/triplet_accuracy`` (share of anchors nearer their positive
    than every negative); validation and test also log
    ``<stage>/matches`` (mutual matches per pair) and
    ``<stage>/match_precision`` (share of them whose 3D keypoint projects
    within ``match_radius`` px of its 2D keypoint under the true pose).

    Args:
        descriptors: the branches and their patches (:class:`~deepi2p.models.Descriptors`).
        keypoints: the 3D and 2D keypoints (:class:`~deepi2p.models.Keypoints`).
        triplets: the training loss (:class:`~deepi2p.models.Triplets`).
        ratio: Lowe's ratio test on the matches (3D to 2D), ``None``: off.
        match_radius: a match is true within this many px of the truth (the
            logged ``match_precision``).
        solvers: the poses from the matches (default: one
            :class:`~deepi2p.solvers.MatchPnPSolver`, RANSAC EPnP, logged as
            ``2D3D-MatchNet``).
        solving: how many validation batches are solved, every how many
            epochs (all test batches are: :class:`~deepi2p.tasks.Solving`).
        schedule: Adam's rate and its step decay (:class:`~deepi2p.tasks.Schedule`).
    """

    loss_names = ("loss",)
    stat_names = ("correspondences", "triplet_accuracy", "matches", "match_precision")

    def __init__(
        self,
        descriptors: Descriptors = Descriptors(),
        keypoints: Keypoints = Keypoints(),
        triplets: Triplets = Triplets(),
        ratio: float | None = None,
        match_radius: float = 4.0,
        solvers: list[PoseSolver] | None = None,
        solving: Solving = Solving(),
        schedule: Schedule = Schedule(step_epochs=5),
    ) -> None:
        self.solvers = [
            as_instance(solver, PoseSolver) for solver in (solvers if solvers is not None else [MatchPnPSolver()])
        ]
        super().__init__([solver.name for solver in self.solvers], schedule, solving)
        self._save_hyperparameters(("solvers",))
        self.descriptors = d = as_instance(descriptors, Descriptors)
        self.keypoints = as_instance(keypoints, Keypoints)
        self.triplets = as_instance(triplets, Triplets)
        self.image_net = ImagePatchNet(d.patch_size, tuple(d.image_channels), d.dim)
        self.point_net = PointPatchNet(4 if d.use_intensity else 3, tuple(d.point_channels), d.dim)
        self.ratio = ratio
        self.match_radius = match_radius
        self.stats = nn.ModuleDict({f"{stage}_{name}": MeanMetric() for stage in STAGES for name in self.stat_names})

    # -- keypoints and descriptors

    def keypoints_3d(self, points: torch.Tensor) -> torch.Tensor:
        """ISS keypoint indices ``(n,)`` long of one cloud ``points (N, 3)``."""
        k = self.keypoints
        index = iss_keypoints(
            points.detach().double().cpu().numpy(), k.salient_radius, k.non_max_radius, max_keypoints=k.max_3d
        )
        return torch.from_numpy(index).to(points.device)

    def _point_patches(self, points: torch.Tensor, features: torch.Tensor | None, index: torch.Tensor) -> torch.Tensor:
        with torch.autocast(points.device.type, enabled=False):
            d = self.descriptors
            return point_patches(points, features if d.use_intensity else None, index, d.neighbors, d.patch_radius)

    def _image_patches(self, image: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        with torch.autocast(image.device.type, enabled=False):
            return image_patches(image, pixels.to(image.device), self.descriptors.patch_size)

    def describe_points(self, points: torch.Tensor, features: torch.Tensor | None, index: torch.Tensor) -> torch.Tensor:
        """Descriptors ``(n, D)`` of the keypoints ``index (n,)`` of one cloud
        ``points (N, 3)`` with ``features (N, C)`` (or ``None``)."""
        if len(index) == 0:
            return torch.zeros(0, self.image_net.head.out_features, device=points.device)
        return self.point_net(self._point_patches(points, features, index))

    def describe_pixels(self, image: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        """Descriptors ``(m, D)`` of the patches of ``image (3, H, W)`` at ``pixels (m, 2)``."""
        if len(pixels) == 0:
            return torch.zeros(0, self.image_net.head.out_features, device=image.device)
        return self.image_net(self._image_patches(image, pixels))

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, list]:
        """The test-time keypoints and descriptors of each pair (see the class)."""
        start = time.perf_counter()
        out: dict[str, list] = {"keypoints_3d": [], "descriptors_3d": [], "keypoints_2d": [], "descriptors_2d": []}
        features = batch.get("features")
        for b in range(len(batch["points"])):
            index = self.keypoints_3d(batch["points"][b])
            out["keypoints_3d"].append(index)
            out["descriptors_3d"].append(
                self.describe_points(batch["points"][b], None if features is None else features[b], index)
            )
            k = self.keypoints
            pixels = detect_keypoints(batch["image"][b], k.detector, k.max_2d, k.border)
            out["keypoints_2d"].append(pixels)
            out["descriptors_2d"].append(self.describe_pixels(batch["image"][b], torch.from_numpy(pixels)))
        out["seconds"] = time.perf_counter() - start
        return out

    # -- training

    def correspondences(
        self,
        batch: dict[str, torch.Tensor],
        keypoints: list[torch.Tensor] | None = None,
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per pair, the ISS keypoints ``(n_b,)`` (``keypoints``, else found
        here) that project under the true pose into the image (depth above
        ``keypoints.min_depth``, ``keypoints.border`` px inside), and their pixels ``(n_b, 2)``."""
        H, W = batch["image"].shape[-2:]
        border = self.keypoints.border
        pairs = []
        for b in range(len(batch["points"])):
            index = self.keypoints_3d(batch["points"][b]) if keypoints is None else keypoints[b]
            G, K = batch["G_gt"][b].double(), batch["K"][b].double()
            uv, front = project_points_masked(
                transform_points(G, batch["points"][b][index].double()), K, self.keypoints.min_depth
            )
            inside = front & (uv[:, 0] >= border) & (uv[:, 0] <= W - 1 - border)
            inside &= (uv[:, 1] >= border) & (uv[:, 1] <= H - 1 - border)
            pairs.append((index[inside], uv[inside].float()))
        return pairs

    def loss(
        self, batch: dict[str, torch.Tensor], keypoints: list[torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        """``loss`` (:func:`~deepi2p.models.triplet_loss` over the batch's correspondences,
        from ``keypoints`` when given), ``correspondences`` (anchors per pair)
        and ``triplet_accuracy``; each branch runs once on the whole batch's patches."""
        H, W = batch["image"].shape[-2:]
        B = len(batch["points"])
        device = batch["image"].device
        features = batch.get("features")
        border, t = self.keypoints.border, self.triplets
        lo = torch.tensor([border, border], dtype=torch.float32, device=device)
        span = torch.tensor([W - 1 - 2 * border, H - 1 - 2 * border], dtype=torch.float32, device=device)
        point_patches_, image_patches_, pixels, ids, pool_pixels, pool_ids = [], [], [], [], [], []
        for b, (index, uv) in enumerate(self.correspondences(batch, keypoints)):
            random = lo + torch.rand(t.random_negatives, 2, device=device) * span
            point_patches_.append(
                self._point_patches(batch["points"][b], None if features is None else features[b], index)
            )
            image_patches_.append(self._image_patches(batch["image"][b], torch.cat([uv.to(device), random])))
            pixels.append(uv.to(device))
            pool_pixels.append(random)
            ids.append(torch.full((len(uv),), b, device=device))
            pool_ids.append(torch.full((len(random),), b, device=device))
        n = sum(len(p) for p in pixels)
        if n < 2:  # nothing to learn from (and batch norm needs two patches)
            zero = sum(p.sum() for p in self.parameters()) * 0.0
            return {
                "loss": zero,
                "correspondences": torch.tensor(n / B, device=device),
                "triplet_accuracy": torch.tensor(math.nan, device=device),
            }
        point_descriptors = self.point_net(torch.cat(point_patches_))
        described = self.image_net(torch.cat(image_patches_))
        # each image's patches: its positives, then its random negatives
        is_positive = torch.cat([torch.arange(len(u) + t.random_negatives, device=device) < len(u) for u in pixels])
        loss, correct = triplet_loss(
            point_descriptors,
            described[is_positive],
            torch.cat(pixels),
            torch.cat(ids),
            described[~is_positive],
            torch.cat(pool_pixels),
            torch.cat(pool_ids),
            t.margin,
            t.negative_radius,
            t.negative_temperature,
        )
        return {
            "loss": loss,
            "correspondences": torch.tensor(n / B, device=device),
            "triplet_accuracy": correct.float().mean(),
        }

    def _log_stats(self, stage: str, stats: dict[str, torch.Tensor], weights: dict[str, int]) -> None:
        for name, value in stats.items():
            if weights[name] == 0 or not torch.isfinite(value):
                continue
            if stage == "train":
                self.log(f"train/{name}", value.float(), on_step=True, on_epoch=True, batch_size=weights[name])
                continue
            metric = self.stats[f"{stage}_{name}"]
            metric.update(value.detach().float(), weight=weights[name])
            self.log(f"{stage}/{name}", metric, on_step=False, on_epoch=True, batch_size=weights[name])

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        terms = self.loss(batch)
        B = len(batch["points"])
        self._log_losses("train", {"loss": terms["loss"]}, B)
        self._log_stats(
            "train",
            {k: terms[k] for k in ("correspondences", "triplet_accuracy")},
            {"correspondences": B, "triplet_accuracy": int(round(float(terms["correspondences"]) * B))},
        )
        return terms["loss"]

    def _evaluate(self, stage: str, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved | None:
        solving = self.should_solve(stage, batch_idx)
        # a solved batch's ISS keypoints (the test pipeline's, timed there) serve the loss too
        out = self(batch) if solving else None
        terms = self.loss(batch, out["keypoints_3d"] if solving else None)
        B = len(batch["points"])
        self._log_losses(stage, {"loss": terms["loss"]}, B)
        anchors = int(round(float(terms["correspondences"]) * B))
        stats = {k: terms[k] for k in ("correspondences", "triplet_accuracy")}
        weights = {"correspondences": B, "triplet_accuracy": anchors}
        solved = None
        if solving:
            matches, true = self.match_statistics(batch, out)
            device = batch["image"].device
            stats.update(
                matches=torch.tensor(matches / B, device=device),
                match_precision=torch.tensor(true / max(matches, 1), device=device),
            )
            weights.update(matches=B, match_precision=matches)
            solved = self.record_solve(stage, batch, out, batch_idx)
        self._log_stats(stage, stats, weights)
        return solved

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved | None:
        return self._evaluate("val", batch, batch_idx)

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> Solved | None:
        return self._evaluate("test", batch, batch_idx)

    # -- matching and pose

    def match(self, out: dict[str, list], b: int) -> torch.Tensor:
        """Pair ``b``'s matches ``(n, 2)`` long ``[3D keypoint, 2D keypoint]``
        (positions in ``out``'s lists): :func:`~deepi2p.models.mutual_matches` from 3D to 2D."""
        return mutual_matches(out["descriptors_3d"][b], out["descriptors_2d"][b], self.ratio)

    @torch.no_grad()
    def match_statistics(self, batch: dict[str, torch.Tensor], out: dict[str, list]) -> tuple[int, int]:
        """``(matches, true matches)`` over the batch: matches whose 3D keypoint
        projects under the true pose in front of the camera within
        ``match_radius`` px of its 2D keypoint."""
        total = true = 0
        for b in range(len(out["keypoints_3d"])):
            matches = self.match(out, b).cpu()
            if len(matches) == 0:
                continue
            G, K = batch["G_gt"][b].double().cpu(), batch["K"][b].double().cpu()
            points = batch["points"][b].double().cpu()[out["keypoints_3d"][b].cpu()[matches[:, 0]]]
            uv, front = project_points_masked(transform_points(G, points), K, 1e-6)
            error = (uv - torch.from_numpy(out["keypoints_2d"][b][matches[:, 1].numpy()])).norm(dim=-1)
            total += len(matches)
            true += int((front & (error < self.match_radius)).sum())
        return total, true

    @torch.no_grad()
    def solve(self, batch: dict[str, torch.Tensor], out: dict[str, list], batch_idx: int, labels=None):
        """Match each pair of ``out`` (:meth:`forward`'s) and solve it with
        every solver: ``({"matches": ...}, results, seconds)`` by solver name
        (:meth:`RegistrationModule.solve`); the seconds include
        :meth:`forward`'s keypoints and descriptors."""
        if labels is not None:
            raise ValueError("MatchNet2D3D matches keypoints: it has no labels for --oracle")
        start = time.perf_counter()
        matches = []
        for b in range(len(out["keypoints_3d"])):
            pairs = self.match(out, b).cpu().numpy()
            cloud = batch["points"][b].detach().double().cpu().numpy()
            matches.append(
                (
                    cloud[out["keypoints_3d"][b].cpu().numpy()[pairs[:, 0]]],
                    np.ascontiguousarray(out["keypoints_2d"][b][pairs[:, 1]], dtype=np.float64),
                )
            )
        given = {"matches": matches}
        results, seconds = self.run_solvers(batch, given)
        shared = time.perf_counter() - start - sum(seconds.values()) + out.get("seconds", 0.0)
        return given, results, {name: value + shared for name, value in seconds.items()}

    def predict_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> dict[str, torch.Tensor]:
        """``{"pose": (B, 4, 4)}``, point-cloud frame -> camera frame, and
        ``success (B,)`` bool."""
        _, results, _ = self.solve(batch, self(batch), batch_idx)
        result = results[self.solvers[0].name]
        return {"pose": result.pose, "success": result.success}
