"""The sample dict every dataset returns, and the steps that build it.

One sample pairs an image with a point cloud (paper, Sec. 4.2). Keys, for one
sample (the default ``collate`` adds a leading batch dimension ``B``):

==================  ================  =======  ==========================================
key                 shape             dtype    meaning
==================  ================  =======  ==========================================
``image``           ``(3, H, W)``     float32  RGB in [0, 1], cropped and resized
``points``          ``(N, 3)``        float32  ``P = G_r P_raw``, the augmented cloud
``features``        ``(N, F)``        float32  per-point features: intensity (F = 1)
``K``               ``(3, 3)``        float32  intrinsics of ``image`` (after crop/scale)
``G_gt``            ``(4, 4)``        float32  target pose, point-cloud frame -> camera
``G_r``             ``(4, 4)``        float32  the perturbation applied to the raw cloud
``frustum_label``   ``(N,)``          bool     point projects inside ``image`` (z > 0.1)
``grid_label``      ``(N,)``          int64    32-px cell index, -1 outside the frustum
``nodes1``          ``(M1, 3)``       float32  farthest-point-sampled nodes of ``points``
``nodes2``          ``(M2, 3)``       float32  coarser nodes: the first ``M2`` of the same
                                               farthest point sampling
``sequence``        str                        KITTI sequence / Oxford traversal
``image_frame``     int                        frame (KITTI) or timestamp (Oxford) of image
``cloud_frame``     int                        frame (KITTI) or timestamp (Oxford) of cloud
==================  ================  =======  ==========================================

``G_gt = G_pc_cam @ inv(G_r)`` where ``G_pc_cam`` maps the raw cloud, expressed
in the camera frame of its own frame (so the '2D' yaw-about-y family is the
right augmentation), into the camera of the image. With ``M1 = 0`` (``M2 = 0``)
``nodes1`` (``nodes2``) is ``(0, 3)``: the model then samples its own nodes.

A mirrored training sample (``Augmentation.mirror``) is its pair seen in a mirror
on the image camera's y-z plane: the image (depth map, neighbouring views)
flipped left-right with ``K``'s principal point, the cloud mirrored in its own
camera frame and ``S G_pc_cam S`` (``S = diag(-1, 1, 1, 1)``) in place of ``G_pc_cam``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import fpsample
import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import DatasetError, SettingError
from ..geometry import (
    crop_intrinsics,
    flip_intrinsics,
    grid_labels,
    invert,
    make_pose,
    random_se3,
    random_yaw_pose,
    rotation_about_axis,
    scale_intrinsics,
    transform_points,
)
from .settings import Augmentation, Preprocessing

SAMPLE_KEYS = (
    "image",
    "points",
    "features",
    "K",
    "G_gt",
    "G_r",
    "frustum_label",
    "grid_label",
    "nodes1",
    "nodes2",
    "sequence",
    "image_frame",
    "cloud_frame",
)

Split = Literal["train", "val", "test"]
OnError = Literal["raise", "skip"]

log = logging.getLogger(__name__)

# A run of this many unreadable samples in a row means the dataset, not a
# file, is broken: stop skipping and say so.
MAX_CONSECUTIVE_SKIPS = 100

# S = diag(-1, 1, 1, 1): the mirror about a camera's vertical (y-z) plane, x -> -x
MIRROR_X = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))


@dataclass
class RawPair:
    """What a dataset reads for one index, before the shared processing.

    ``image (H0, W0, 3)`` uint8 RGB as stored (or a function that reads it,
    called only when ``image_path`` is not in the image cache), ``K (3, 3)`` its intrinsics,
    ``cloud (P, 4)`` float32 xyz + intensity in the sensor frame,
    ``cloud_to_camera (4, 4)`` from the sensor to the camera frame of the cloud's
    own frame (applied after sampling, to N points rather than P; identity when
    the cloud is stored in camera axes), ``G_pc_cam
    (4, 4)`` float64 from that camera frame to the image's camera; ``depth``,
    when the dataset serves depth, reads the image's ``(H0, W0)`` float32 depth
    map (metres along the optical axis, 0 where unknown); ``context`` the
    images of neighbouring frames with ``context_poses``, when it serves them.
    """

    image: np.ndarray | Callable[[], np.ndarray]
    image_path: Path
    K: np.ndarray
    cloud: np.ndarray
    cloud_path: Path
    G_pc_cam: np.ndarray
    sequence: str
    image_frame: int
    cloud_frame: int
    cloud_to_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    depth: Callable[[], np.ndarray] | None = None
    depth_path: Path | None = None
    # neighbouring frames' images (reader, path) and the poses from the image's
    # camera frame to theirs, (C, 4, 4): a self-supervised depth network's views
    context: tuple[tuple[Callable[[], np.ndarray], Path], ...] = ()
    context_poses: np.ndarray | None = None


class PairDataset(Dataset):
    """Base of the image / point-cloud pair datasets: crop and scale, point
    sampling, augmentation ``G_r``, labels and nodes, shared by KITTI and Oxford.

    Subclasses implement ``__len__`` and ``_read(index, rng) -> RawPair``.

    Randomness: in ``split="train"`` each call draws fresh numbers (from torch's
    generator, which the DataLoader seeds per worker and epoch); in ``val`` and
    ``test`` every draw (pairing, point sampling, ``G_r``) comes from a generator
    seeded with ``(seed, index)``, so every evaluation sees the same pairs.

    Args:
        split: ``train`` (random crop, jitter) or ``val`` / ``test`` (centred crop, fixed seeds).
        preprocessing: crop and scale, range, voxel grid, points, nodes
            (:class:`~deepi2p.datasets.Preprocessing`).
        augmentation: ``G_r``'s ranges and the training noise
            (:class:`~deepi2p.datasets.Augmentation`; its ``translation_range``
            set, not ``None``).
        seed: seed of the fixed validation / test draws.
        on_error: ``raise`` a :class:`DatasetError` on a bad file, or ``skip`` it
            (logged) and return the next readable sample.
    """

    def __init__(
        self, split: Split, preprocessing: Preprocessing, augmentation: Augmentation, seed: int, on_error: OnError
    ) -> None:
        if split not in ("train", "val", "test"):
            raise SettingError(f"split must be 'train', 'val' or 'test', not {split!r}", self)
        if on_error not in ("raise", "skip"):
            raise SettingError(f"on_error must be 'raise' or 'skip', not {on_error!r}", self)
        if augmentation.translation_range is None:
            raise SettingError(
                "augmentation.translation_range is None: the dataset sets it by pairing (Augmentation.for_pairing)",
                self,
            )
        self.split = split
        self.train = split == "train"
        self.preprocessing = preprocessing
        # image path -> (row-cropped, scaled image, stored (rows, columns))
        self._image_cache: dict[str, tuple[np.ndarray, tuple[int, int]]] = {}
        self._image_cache_bytes = 0
        self.augmentation = augmentation
        self.seed = seed
        self.on_error = on_error

    def _read(self, index: int, rng: np.random.Generator) -> RawPair:
        raise NotImplementedError

    def _generator(self, index: int) -> np.random.Generator:
        if self.train:
            return np.random.default_rng(int(torch.randint(0, 2**62, ()).item()))
        return np.random.default_rng((self.seed, index))

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        for attempt in range(min(len(self), MAX_CONSECUTIVE_SKIPS)):
            i = (index + attempt) % len(self)
            rng = self._generator(i)
            try:
                return self._build(self._read(i, rng), rng)
            except DatasetError as error:
                if self.on_error == "raise":
                    raise
                log.warning("skipping sample %d: %s", i, error)
        raise DatasetError(f"{MAX_CONSECUTIVE_SKIPS} consecutive samples from index {index} failed to load")

    def _build(self, raw: RawPair, rng: np.random.Generator) -> dict:
        # the coin is drawn only where mirroring is on: without it a sample draws what it always did
        mirror = self.train and self.augmentation.mirror > 0 and rng.random() < self.augmentation.mirror
        # the neighbouring views get the image's crop and colour jitter (one seed, drawn only then)
        jitter_seed = int(rng.integers(2**63)) if raw.context else None
        image, K, window = self._prepare_image(
            raw.image, torch.as_tensor(raw.K, dtype=torch.float64), raw.image_path, rng, jitter_seed
        )
        cloud = self._prepare_cloud(raw.cloud, raw.cloud_to_camera, raw.cloud_path, rng)
        features = torch.from_numpy(np.ascontiguousarray(cloud[:, 3:4]))

        # Sec. 4.2: P = G_r P_raw, G = G_pc_cam inv(G_r).
        generator = torch.Generator().manual_seed(int(rng.integers(2**63)))
        rotation, translation = self.augmentation.rotation_range, self.augmentation.translation_range
        if rotation[0] == rotation[2] == 0:
            # The '2D' family: random_yaw_pose skips random_se3's kornia calls.
            G_r = random_yaw_pose(1, rotation[1], translation, generator, torch.float64)[0]
        else:
            # detach: random_se3 goes through kornia's Se3, whose result requires grad.
            G_r = random_se3(1, rotation, translation, generator, torch.float64)[0].detach()
        if self.train and self.augmentation.tilt > 0:
            # drawn after G_r, so the yaw and translation are those of an untilted draw
            G_r = G_r @ tilt_pose(self.augmentation.tilt, generator)
        G_pc_cam = torch.as_tensor(raw.G_pc_cam, dtype=torch.float64)
        to_camera = torch.as_tensor(raw.cloud_to_camera, dtype=torch.float64)
        extra = {} if raw.depth is None else {"depth": self._prepare_depth(raw.depth, raw.depth_path, window)}
        if raw.context:
            extra["context_images"] = torch.stack(
                [self._context_image(read, path, window, jitter_seed) for read, path in raw.context]
            )
            extra["context_poses"] = torch.as_tensor(raw.context_poses, dtype=torch.float32)
        if mirror:
            # The world mirrored about the image camera's y-z plane, the cloud's
            # own camera frame with it (S G_pc_cam S, a rigid pose again), so
            # that G_r stays a perturbation about that frame's axes.
            image, K = image.flip(-1), flip_intrinsics(K, image.shape[-1])
            to_camera = MIRROR_X @ to_camera
            G_pc_cam = MIRROR_X @ G_pc_cam @ MIRROR_X
            extra.update({key: extra[key].flip(-1) for key in ("depth", "context_images") if key in extra})
            if raw.context:
                extra["context_poses"] = MIRROR_X.float() @ extra["context_poses"] @ MIRROR_X.float()
        G_gt = G_pc_cam @ invert(G_r)
        to_points = G_r @ to_camera
        points = transform_points(to_points.float(), torch.from_numpy(np.ascontiguousarray(cloud[:, :3])))
        K = K.float()
        G_gt = G_gt.float()
        grid = grid_labels(points, G_gt, K, self.preprocessing.image_size)
        nodes1, nodes2 = self._nodes(points.numpy(), rng)
        return {
            **extra,
            "image": image,
            "points": points,
            "features": features,
            "K": K,
            "G_gt": G_gt,
            "G_r": G_r.float(),
            "frustum_label": grid >= 0,
            "grid_label": grid,
            "nodes1": nodes1,
            "nodes2": nodes2,
            "sequence": raw.sequence,
            "image_frame": raw.image_frame,
            "cloud_frame": raw.cloud_frame,
        }

    def _prepare_image(
        self,
        image: np.ndarray | Callable[[], np.ndarray],
        K: torch.Tensor,
        path: Path,
        rng: np.random.Generator,
        jitter_seed: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[int, ...]]:
        """Row crop, scale, crop to ``image_size`` (random in train, centred
        otherwise), colour jitter in train (drawn from ``jitter_seed`` when
        given, else from ``rng``); K follows every step. Also returns
        the window ``(stored_rows, stored_columns, scaled_h, scaled_w, top,
        left)`` that a depth map follows."""
        p = self.preprocessing
        H, W = p.image_size
        image, (stored_rows, stored_columns) = self._scaled_image(image, path)
        rows = stored_rows - p.crop_top - p.crop_bottom
        scaled_h, scaled_w = image.shape[:2]
        K = crop_intrinsics(K, p.crop_top, 0)
        if (scaled_h, scaled_w) != (rows, stored_columns):
            # The exact ratios, not image_scale: sizes are rounded to whole pixels.
            K = scale_intrinsics(K, scaled_w / stored_columns, scaled_h / rows)
        if self.train:
            top, left = int(rng.integers(0, scaled_h - H + 1)), int(rng.integers(0, scaled_w - W + 1))
        else:
            top, left = (scaled_h - H) // 2, (scaled_w - W) // 2
        K = crop_intrinsics(K, top, left)
        tensor = self._crop(image, top, left, rng if jitter_seed is None else np.random.default_rng(jitter_seed))
        return tensor, K, (stored_rows, stored_columns, scaled_h, scaled_w, top, left)

    def _crop(self, image: np.ndarray, top: int, left: int, jitter: np.random.Generator) -> torch.Tensor:
        """The ``image_size`` window at ``(top, left)`` of a scaled image, colour
        jitter (from ``jitter``) in train: ``(3, H, W)`` in [0, 1]."""
        H, W = self.preprocessing.image_size
        image = image[top : top + H, left : left + W]
        if self.train and any(self.augmentation.color_jitter):
            image = color_jitter(image, self.augmentation.color_jitter, jitter)
        return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)

    def _context_image(
        self, read: Callable[[], np.ndarray], path: Path, window: tuple[int, ...], jitter_seed: int
    ) -> torch.Tensor:
        """A neighbouring frame's image through the image's window and colour
        jitter: ``(3, H, W)`` in [0, 1]."""
        stored_rows, stored_columns, _, _, top, left = window
        image, stored = self._scaled_image(read, path)
        if stored != (stored_rows, stored_columns):
            raise DatasetError(
                f"{path}: {stored[0]}x{stored[1]} image beside its neighbour's {stored_rows}x{stored_columns}"
            )
        return self._crop(image, top, left, np.random.default_rng(jitter_seed))

    def _prepare_depth(self, read: Callable[[], np.ndarray], path: Path, window: tuple[int, ...]) -> torch.Tensor:
        """The image's depth map through the image's row crop, scale (nearest:
        no depth is invented between a façade and the sky) and crop:
        ``(1, H, W)`` float32 metres, 0 where unknown."""
        p = self.preprocessing
        H, W = p.image_size
        stored_rows, stored_columns, scaled_h, scaled_w, top, left = window
        depth = read()
        if depth.shape != (stored_rows, stored_columns):
            raise DatasetError(
                f"{path}: depth map of {depth.shape[0]}x{depth.shape[1]} for an image of "
                f"{stored_rows}x{stored_columns} (rows x columns)"
            )
        depth = depth[p.crop_top : depth.shape[0] - p.crop_bottom]
        if depth.shape != (scaled_h, scaled_w):
            depth = cv2.resize(depth, (scaled_w, scaled_h), interpolation=cv2.INTER_NEAREST)
        return torch.from_numpy(np.ascontiguousarray(depth[top : top + H, left : left + W]))[None]

    def _scaled_image(
        self, image: np.ndarray | Callable[[], np.ndarray], path: Path
    ) -> tuple[np.ndarray, tuple[int, int]]:
        """The stored ``image`` (or the function that reads it) without the
        cropped rows, scaled, and the stored ``(rows, columns)``: from the
        image cache when ``path`` is in it, otherwise computed (and kept while
        the cache holds less than ``preprocessing.image_cache_mb``)."""
        cached = self._image_cache.get(str(path))
        if cached is not None:
            return cached
        p = self.preprocessing
        H, W = p.image_size
        if callable(image):
            image = image()
        rows = image.shape[0] - p.crop_top - p.crop_bottom
        scaled_h = int(round(rows * p.image_scale))
        scaled_w = int(round(image.shape[1] * p.image_scale))
        if scaled_h < H or scaled_w < W:
            raise DatasetError(
                f"{path}: image {image.shape[0]}x{image.shape[1]} (rows x columns) gives {scaled_h}x{scaled_w} after "
                f"dropping {p.crop_top} top / {p.crop_bottom} bottom rows and scaling by {p.image_scale}, "
                f"smaller than the {H}x{W} crop"
            )
        stored = (image.shape[0], image.shape[1])
        image = image[p.crop_top : image.shape[0] - p.crop_bottom]
        if (scaled_h, scaled_w) != image.shape[:2]:
            image = cv2.resize(image, (scaled_w, scaled_h), interpolation=cv2.INTER_LINEAR)
        entry = (np.ascontiguousarray(image), stored)
        if self._image_cache_bytes + image.nbytes <= p.image_cache_mb * 2**20:
            # its own pixels: a row-cropped view (no resize) would keep the
            # whole stored image alive beyond the counted bytes
            if entry[0].base is not None:
                entry = (entry[0].copy(), stored)
            self._image_cache[str(path)] = entry
            self._image_cache_bytes += image.nbytes
        return entry

    def _prepare_cloud(
        self, cloud: np.ndarray, to_camera: np.ndarray, path: Path, rng: np.random.Generator
    ) -> np.ndarray:
        """Range filter (in the camera frame), optional voxel grid, ``N`` points,
        jitter in train: ``(N, 4)`` float32, still in the sensor frame."""
        p, jitter = self.preprocessing, self.augmentation.point_jitter
        R = to_camera[:3, :3].astype(np.float32)
        t = to_camera[:3, 3].astype(np.float32)
        # Only camera x and z are needed for the range: no full transform of P points.
        x = cloud[:, 0] * R[0, 0] + cloud[:, 1] * R[0, 1] + cloud[:, 2] * R[0, 2] + t[0]
        z = cloud[:, 0] * R[2, 0] + cloud[:, 1] * R[2, 1] + cloud[:, 2] * R[2, 2] + t[2]
        candidates = np.flatnonzero(x * x + z * z < p.max_range**2)
        if len(candidates) == 0:
            raise DatasetError(f"{path}: no points within {p.max_range} m")
        if p.voxel_size > 0 and len(candidates) > 2 * p.num_points:
            cloud = voxel_downsample(cloud[candidates], p.voxel_size)
            candidates = np.arange(len(cloud))
        cloud = cloud[candidates[sample_indices(len(candidates), p.num_points, rng)]]
        if self.train and jitter > 0:
            noise = rng.normal(0.0, jitter, (len(cloud), 3)).astype(np.float32)
            cloud[:, :3] += np.clip(noise, -5 * jitter, 5 * jitter)
        return cloud

    def _nodes(self, points: np.ndarray, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        # Greedy FPS from one start: its first M2 picks are themselves an FPS of
        # M2 nodes, so one run serves both levels.
        m1, m2 = self.preprocessing.num_nodes1, self.preprocessing.num_nodes2
        count = max(m1, m2)
        if count == 0:
            empty = torch.zeros(0, 3, dtype=torch.float32)
            return empty, empty
        # Bucket height 7 suits ~20k points (fpsample's advice); it needs 2^h <= N.
        height = max(1, min(7, int(math.log2(len(points)))))
        index = fpsample.bucket_fps_kdline_sampling(points, count, h=height, start_idx=int(rng.integers(len(points))))
        nodes = torch.from_numpy(points[np.asarray(index, dtype=np.int64)])
        return nodes[:m1].clone(), nodes[:m2].clone()


def tilt_pose(degrees: float, generator: torch.Generator) -> torch.Tensor:
    """``(4, 4)`` float64: a turn about the camera's x axis, then its z axis,
    each by an angle uniform in +-``degrees``."""
    x, z = (torch.rand(2, generator=generator, dtype=torch.float64) * 2 - 1) * math.radians(degrees)
    R = rotation_about_axis(z, 2) @ rotation_about_axis(x, 0)
    return make_pose(R, torch.zeros(3, dtype=torch.float64))


def sample_indices(available: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` indices into ``available`` points: without repetition when there
    are enough, otherwise every point as often as fits plus a random remainder."""
    if available >= count:
        return rng.choice(available, count, replace=False)
    repeats = np.tile(np.arange(available), count // available)
    return np.concatenate([repeats, rng.choice(available, count - len(repeats), replace=False)])


def voxel_downsample(cloud: np.ndarray, voxel_size: float) -> np.ndarray:
    """Mean of the rows of ``cloud (P, C)`` (xyz first) falling in each voxel: ``(V, C)``."""
    cells = np.floor(cloud[:, :3] / voxel_size).astype(np.int64)
    cells -= cells.min(0)
    span = cells.max(0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inverse.reshape(-1), weights=column, minlength=len(counts)) for column in cloud.T], 1)
    return (sums / counts[:, None]).astype(np.float32)


def color_jitter(
    image: np.ndarray, strength: tuple[float, float, float, float], rng: np.random.Generator
) -> np.ndarray:
    """torchvision-style ColorJitter on ``(H, W, 3)`` uint8 RGB, as the reference
    code's augmentation: brightness, contrast, saturation factors in ``[1 - s, 1 + s]``,
    hue shift in ``[-h, h]`` of the colour wheel. Look-up tables keep it cheap."""
    brightness, contrast, saturation, hue = strength
    b = rng.uniform(1 - brightness, 1 + brightness)
    c = rng.uniform(1 - contrast, 1 + contrast)
    # Contrast blends with the mean grey of the brightened image.
    mean = b * cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).mean()
    levels = np.clip(np.arange(256) * b, 0, 255)
    image = cv2.LUT(image, np.clip(mean + (levels - mean) * c, 0, 255).astype(np.uint8))
    if saturation:
        s = rng.uniform(1 - saturation, 1 + saturation)
        gray = cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
        image = cv2.addWeighted(image, s, gray, 1 - s, 0)
    if hue:
        hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV_FULL)
        shift = int(round(rng.uniform(-hue, hue) * 256))
        hsv[..., 0] = cv2.LUT(hsv[..., 0], ((np.arange(256) + shift) % 256).astype(np.uint8))
        image = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)
    return image
