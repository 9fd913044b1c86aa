"""The network parts of the 2D3D-MatchNet baseline of Table 1 (Feng et al.,
ICRA 2019; its LightningModule is :class:`deepi2p.tasks.MatchNet2D3D`):
keypoints in both modalities, a learned descriptor for each, descriptor
matching and RANSAC EPnP.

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
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import SettingError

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
