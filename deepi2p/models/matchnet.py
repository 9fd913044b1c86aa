"""The 2D3D-MatchNet baseline of Table 1 (Feng et al., ICRA 2019): keypoints
in both modalities, a learned descriptor for each, descriptor matching and
RANSAC EPnP.

2D keypoints come from OpenCV's detectors on the image, 3D keypoints from ISS
on the lidar cloud (:func:`~deepi2p.solvers.clouds.iss_keypoints`). A
two-branch network describes them: a small CNN on the image patch around a
2D keypoint (:class:`ImagePatchNet`) and a PointNet on the nearest points
of a 3D keypoint (:class:`PointPatchNet`), both giving L2-normalised
descriptors of one width, trained with a triplet loss on the 3D keypoints
that project into the image under the true pose. At test time the
descriptors' mutual nearest neighbours are the 2D-3D matches and RANSAC EPnP
(:func:`~deepi2p.solvers.grid_pnp.pnp_ransac`) the pose. The descriptors are
not rotation invariant: like the original, the baseline is trained and scored
without the yaw perturbation.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchmetrics import MeanMetric

from ..components import as_instance
from ..errors import SettingError
from ..geometry import project_points_masked, transform_points
from ..solvers.base import PoseSolver
from ..solvers.clouds import iss_keypoints
from ..solvers.grid_pnp import MatchPnPSolver
from .registration_module import STAGES, RegistrationModule, Schedule, Solved

Detector = Literal["gftt", "sift", "fast"]


@dataclass(frozen=True)
class Descriptors:
    """The two branches and their patches.

    Args:
        dim: descriptor width ``D`` of both branches.
        patch_size: image patch side (px of the batch's image), a multiple
            of ``2 ** len(image_channels)``.
        image_channels: the image branch's conv widths (:class:`ImagePatchNet`).
        point_channels: the point branch's shared MLP widths (:class:`PointPatchNet`).
        neighbors: points per point patch (a 3D keypoint's nearest, itself included).
        patch_radius: the point patches' scale (m): offsets are divided by it.
        use_intensity: feed the points' ``features`` (lidar intensity) to the point branch.
    """

    dim: int = 64
    patch_size: int = 16
    image_channels: tuple[int, ...] = (32, 64, 128)
    point_channels: tuple[int, ...] = (64, 128, 256)
    neighbors: int = 32
    patch_radius: float = 2.0
    use_intensity: bool = True


@dataclass(frozen=True)
class Keypoints:
    """Where the descriptors are computed.

    Args:
        salient_radius, non_max_radius: ISS radii (m) of the 3D keypoints.
        max_3d: most ISS keypoints per cloud (the most salient).
        detector: the 2D keypoints' OpenCV detector (:func:`detect_keypoints`).
        max_2d: most 2D keypoints per image.
        border: no anchor and no 2D keypoint within this many px of the image's edge.
        min_depth: a training anchor's least depth in the camera (m).
    """

    salient_radius: float = 1.0
    non_max_radius: float = 1.0
    max_3d: int = 256
    detector: Detector = "gftt"
    max_2d: int = 512
    border: int = 4
    min_depth: float = 0.5


@dataclass(frozen=True)
class Triplets:
    """The training loss (:func:`triplet_loss`).

    Args:
        margin: the triplet loss's margin (descriptor distance, in [0, 2]).
        negative_radius: candidates within this many px of the positive
            (same image) are not negatives (px).
        negative_temperature: the smooth minimum's temperature of the
            negatives' distances; ``None``: the hardest.
        random_negatives: extra random image patches per image as negatives.
    """

    margin: float = 0.5
    negative_radius: float = 4.0
    negative_temperature: float | None = 0.1
    random_negatives: int = 64


class ImagePatchNet(nn.Module):
    """The image branch: a small CNN on square image patches.

    ``forward(patches (M, 3, P, P) in [0, 1]) -> (M, descriptor_dim)``
    unit-length descriptors (float32).

    Args:
        patch_size: patch side ``P`` (px), a multiple of ``2 ** len(channels)``.
        channels: widths of the conv stages; each is a 3 x 3 conv, batch norm,
            ReLU and a 2 x 2 max pool.
        descriptor_dim: descriptor width (the point branch's).
    """

    def __init__(
        self, patch_size: int = 16, channels: tuple[int, ...] = (32, 64, 128), descriptor_dim: int = 64
    ) -> None:
        super().__init__()
        side = patch_size // 2 ** len(channels)
        if side < 1 or patch_size % 2 ** len(channels):
            raise SettingError(
                f"patch_size {patch_size} is not a multiple of 2 ** {len(channels)} (one halving per stage)"
            )
        layers: list[nn.Module] = []
        for c_in, c_out in zip((3, *channels[:-1]), channels):
            layers += [
                nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
                nn.BatchNorm2d(c_out),
                nn.ReLU(inplace=True),
                nn.MaxPool2d(2),
            ]
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(channels[-1] * side * side, descriptor_dim)
        # centred per modality before the normalisation: no gap between the branches' descriptors
        self.centre = nn.BatchNorm1d(descriptor_dim, affine=False)
        self.patch_size = patch_size

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        x = self.features((patches - 0.5) / 0.25)
        return F.normalize(self.centre(self.head(x.flatten(1))).float(), dim=-1)


class PointPatchNet(nn.Module):
    """The point branch: a PointNet (shared MLP, max pool, MLP) on local point patches.

    ``forward(patches (M, k, in_channels)) -> (M, descriptor_dim)`` unit-length
    descriptors (float32). A patch is a keypoint's ``k`` nearest points,
    centred on the keypoint and divided by a fixed radius, each with its
    extra features (the lidar intensity).

    Args:
        in_channels: per point inputs: 3 coordinates plus the features.
        channels: widths of the shared MLP (1 x 1 convs, batch norm, ReLU)
            before the max pool.
        descriptor_dim: descriptor width (the image branch's).
    """

    def __init__(
        self, in_channels: int = 4, channels: tuple[int, ...] = (64, 128, 256), descriptor_dim: int = 64
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for c_in, c_out in zip((in_channels, *channels[:-1]), channels):
            layers += [nn.Conv1d(c_in, c_out, 1, bias=False), nn.BatchNorm1d(c_out), nn.ReLU(inplace=True)]
        self.mlp = nn.Sequential(*layers)
        self.head = nn.Sequential(
            nn.Linear(channels[-1], channels[-1]),
            nn.BatchNorm1d(channels[-1]),
            nn.ReLU(inplace=True),
            nn.Linear(channels[-1], descriptor_dim),
            nn.BatchNorm1d(descriptor_dim, affine=False),
        )
        self.in_channels = in_channels

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        x = self.mlp(patches.transpose(1, 2)).amax(-1)
        return F.normalize(self.head(x).float(), dim=-1)


def image_patches(image: torch.Tensor, pixels: torch.Tensor, size: int) -> torch.Tensor:
    """Bilinear ``size`` x ``size`` patches ``(M, 3, size, size)`` of ``image
    (3, H, W)`` centred on ``pixels (M, 2)`` (u, v; OpenCV's convention, pixel
    centres at integers, the convention of the batch's ``K``), one sample per
    pixel, zeros outside the image."""
    _, H, W = image.shape
    offsets = torch.arange(size, dtype=torch.float32, device=image.device) - (size - 1) / 2
    dv, du = torch.meshgrid(offsets, offsets, indexing="ij")
    u = pixels[:, 0, None, None].float() + du  # (M, size, size)
    v = pixels[:, 1, None, None].float() + dv
    # align_corners=False: pixel centre u sits at (2u + 1) / W - 1
    grid = torch.stack([(2 * u + 1) / W - 1, (2 * v + 1) / H - 1], -1)
    M = len(pixels)
    sampled = F.grid_sample(image[None].float(), grid.reshape(1, M * size, size, 2), align_corners=False)
    return sampled.reshape(3, M, size, size).transpose(0, 1)


def point_patches(
    points: torch.Tensor, features: torch.Tensor | None, index: torch.Tensor, k: int, radius: float
) -> torch.Tensor:
    """Local patches ``(M, k, 3 + C)`` of the keypoints ``points[index]``
    (``points (N, 3)`` m, ``index (M,)``): each keypoint's ``k`` nearest points
    (itself included), minus the keypoint, divided by ``radius``, with
    their ``features (N, C)`` (or none)."""
    points = points.float()
    centres = points[index]
    near = torch.cdist(centres, points).topk(min(k, len(points)), dim=-1, largest=False).indices  # (M, k)
    patch = (points[near] - centres[:, None]) / radius
    if features is not None and features.shape[-1]:
        patch = torch.cat([patch, features.float()[near]], -1)
    return patch


def detect_keypoints(
    image: torch.Tensor, detector: Detector = "gftt", max_keypoints: int = 512, border: int = 0
) -> np.ndarray:
    """OpenCV keypoints ``(m, 2)`` float64 pixels (u, v; pixel centres at
    integers) of ``image (3, H, W)`` in [0, 1], on its grayscale, at most
    ``max_keypoints``, none within ``border`` px of the image's edge:
    ``gftt`` Shi-Tomasi corners (``goodFeaturesToTrack``, quality 0.005, 2 px
    apart), ``sift`` SIFT's keypoints, ``fast`` FAST corners (threshold 10,
    the strongest kept)."""
    rgb = (image.detach().float().clamp(0, 1) * 255).round().byte().permute(1, 2, 0).cpu().numpy()
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    H, W = gray.shape
    if detector == "gftt":
        corners = cv2.goodFeaturesToTrack(gray, max_keypoints * 2, 0.005, 2)
        found = np.zeros((0, 2)) if corners is None else corners[:, 0].astype(np.float64)
    elif detector in ("sift", "fast"):
        if detector == "sift":
            keypoints = cv2.SIFT_create(nfeatures=max_keypoints * 2).detect(gray, None)
        else:
            keypoints = cv2.FastFeatureDetector_create(10).detect(gray, None)
        keypoints = sorted(keypoints, key=lambda kp: -kp.response)
        found = np.array([kp.pt for kp in keypoints], dtype=np.float64).reshape(-1, 2)
        # SIFT repeats a location with several orientations
        found = found[np.sort(np.unique(found.round(2), axis=0, return_index=True)[1])]
    else:
        raise ValueError(f"unknown detector {detector!r}: gftt, sift or fast")
    keep = (
        (found[:, 0] >= border)
        & (found[:, 0] <= W - 1 - border)
        & (found[:, 1] >= border)
        & (found[:, 1] <= H - 1 - border)
    )
    return found[keep][:max_keypoints]


def mutual_matches(a: torch.Tensor, b: torch.Tensor, ratio: float | None = None, mutual: bool = True) -> torch.Tensor:
    """Matches ``(n, 2)`` long ``[i, j]`` between descriptors ``a (A, D)`` and
    ``b (B, D)`` (Euclidean distance): ``b[j]`` is ``a[i]``'s nearest
    neighbour and, with ``mutual``, ``a[i]`` is ``b[j]``'s; with ``ratio``,
    also ``a[i]``'s nearest distance below ``ratio`` times its second nearest
    (Lowe's test; needs two ``b``). Sorted by ``i``."""
    if len(a) == 0 or len(b) == 0:
        return torch.zeros(0, 2, dtype=torch.long, device=a.device)
    distance = torch.cdist(a.float(), b.float())
    nearest = distance.argmin(1)
    keep = torch.ones(len(a), dtype=torch.bool, device=a.device)
    if mutual:
        keep &= distance.argmin(0)[nearest] == torch.arange(len(a), device=a.device)
    if ratio is not None and len(b) >= 2:
        two = distance.topk(2, dim=1, largest=False).values
        keep &= two[:, 0] < ratio * two[:, 1]
    i = keep.nonzero()[:, 0]
    return torch.stack([i, nearest[i]], 1)


def _soft_min(distance: torch.Tensor, excluded: torch.Tensor, temperature: float | None) -> torch.Tensor:
    """Row-wise minimum of ``distance`` over the entries not ``excluded``
    (``inf`` where every entry is), smoothed by ``-t log sum exp(-d / t)``
    with ``temperature`` ``t`` (``None``: the plain minimum)."""
    distance = distance.masked_fill(excluded, math.inf)
    if temperature is None:
        return distance.amin(1)
    # rows with no candidate: a finite stand-in, so that no NaN flows back
    empty = excluded.all(1, keepdim=True)
    smooth = -temperature * torch.logsumexp(-distance.masked_fill(empty, 0.0) / temperature, 1)
    return smooth.masked_fill(empty[:, 0], math.inf)


def triplet_loss(
    point_descriptors: torch.Tensor,
    image_descriptors: torch.Tensor,
    pixels: torch.Tensor,
    image_ids: torch.Tensor,
    pool_descriptors: torch.Tensor,
    pool_pixels: torch.Tensor,
    pool_ids: torch.Tensor,
    margin: float,
    negative_radius: float,
    temperature: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Hardest-negative triplet loss of ``n`` 2D-3D correspondences, both ways.

    Correspondence ``i`` is the 3D keypoint of ``point_descriptors[i]`` and
    the image patch of ``image_descriptors[i]`` (``(n, D)`` each) at pixel
    ``pixels[i]`` of image ``image_ids[i]`` in the batch. A point's negative
    is its nearest image patch among the positives and the extra
    ``pool_descriptors (r, D)`` (at ``pool_pixels (r, 2)`` of ``pool_ids
    (r,)``), a patch's the nearest point descriptor among the other
    correspondences; candidates in the same image within ``negative_radius``
    px of the positive's pixel are never negatives. Per direction
    ``relu(margin + d(anchor, positive) - d(anchor, negative))``, distances
    Euclidean. With ``temperature`` ``t``, the negative's distance is the
    smooth minimum ``-t log sum exp(-d / t)`` over the candidates (at most
    the hardest one's, so the loss is at least the hard one's; every
    near-hardest candidate gets a gradient, which keeps the branches from
    stalling at ``d(positive) = d(negative)`` early in training).

    Returns ``(loss, correct)``: the mean of both directions over the
    correspondences, and ``(n,)`` bool, the points whose positive is nearer
    than their hardest negative. An anchor without a candidate negative adds
    zero loss (and counts as correct).
    """
    positive = (point_descriptors - image_descriptors).norm(dim=-1)
    all_pixels = torch.cat([pixels, pool_pixels]).float()
    all_ids = torch.cat([image_ids, pool_ids])
    # near[i, j]: candidate j is too close to correspondence i to be its negative
    near = (image_ids[:, None] == all_ids[None]) & (torch.cdist(pixels.float(), all_pixels) < negative_radius)
    distance = torch.cdist(point_descriptors, torch.cat([image_descriptors, pool_descriptors]))
    n = len(pixels)
    terms = []
    for negative in (_soft_min(distance, near, temperature), _soft_min(distance[:, :n].T, near[:, :n], temperature)):
        valid = torch.isfinite(negative)
        terms.append(torch.where(valid, F.relu(margin + positive - negative.masked_fill(~valid, 0.0)), 0.0))
    loss = torch.cat(terms).mean() if n else point_descriptors.sum() * 0.0
    return loss, positive < distance.detach().masked_fill(near, math.inf).amin(1)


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
    their projection the positive, :func:`triplet_loss` with
    ``triplets.random_negatives`` extra random patches per image. Logged:
    ``train/loss``, ``<stage>/loss`` (the same loss on the
    validation / test pairs), ``<stage>/correspondences`` (anchors per pair)
    and ``<stage>/triplet_accuracy`` (share of anchors nearer their positive
    than every negative); validation and test also log
    ``<stage>/matches`` (mutual matches per pair) and
    ``<stage>/match_precision`` (share of them whose 3D keypoint projects
    within ``match_radius`` px of its 2D keypoint under the true pose).

    Args:
        descriptors: the branches and their patches (:class:`Descriptors`).
        keypoints: the 3D and 2D keypoints (:class:`Keypoints`).
        triplets: the training loss (:class:`Triplets`).
        ratio: Lowe's ratio test on the matches (3D to 2D), ``None``: off.
        match_radius: a match is true within this many px of the truth (the
            logged ``match_precision``).
        solvers: the poses from the matches (default: one
            :class:`~deepi2p.solvers.MatchPnPSolver`, RANSAC EPnP, logged as
            ``2D3D-MatchNet``).
        max_solve_batches: solve at most this many validation batches per
            epoch (all test batches are solved).
        schedule: Adam's rate and its step decay (:class:`~deepi2p.models.Schedule`).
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
        max_solve_batches: int | None = None,
        schedule: Schedule = Schedule(step_epochs=5),
    ) -> None:
        self.solvers = [
            as_instance(solver, PoseSolver) for solver in (solvers if solvers is not None else [MatchPnPSolver()])
        ]
        super().__init__([solver.name for solver in self.solvers], schedule)
        self._save_hyperparameters(("solvers",))
        self.descriptors = d = as_instance(descriptors, Descriptors)
        self.keypoints = as_instance(keypoints, Keypoints)
        self.triplets = as_instance(triplets, Triplets)
        self.image_net = ImagePatchNet(d.patch_size, tuple(d.image_channels), d.dim)
        self.point_net = PointPatchNet(4 if d.use_intensity else 3, tuple(d.point_channels), d.dim)
        self.ratio = ratio
        self.match_radius = match_radius
        self.max_solve_batches = max_solve_batches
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
        """``loss`` (:func:`triplet_loss` over the batch's correspondences,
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
        (positions in ``out``'s lists): :func:`mutual_matches` from 3D to 2D."""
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
