"""The data settings, declared once: how a pair becomes a sample
(:class:`Preprocessing`) and how training perturbs it (:class:`Augmentation`).

Every dataset, DataModule and ``deepi2p register`` takes these two; in YAML
they are mappings (``preprocessing: {num_points: 4096}``), on the command line
dotted options (``--data.init_args.preprocessing.num_points 4096``), each field
not given keeping the DataModule's default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from ..errors import SettingError


@dataclass(frozen=True)
class Preprocessing:
    """How an image and a cloud become a sample.

    Args:
        num_points: ``N``, points per sample (random sampling, repeated when short;
            the paper: 20480).
        image_size: ``(H, W)`` of the final crop, multiples of 32 (the grid cell).
        crop_top: rows dropped from the top of the stored image before scaling
            (KITTI: 50 rows of sky, where no lidar point lands).
        crop_bottom: rows dropped from the bottom (Oxford: 160 rows of the ego car).
        image_scale: resize factor applied after the row crop.
        max_range: keep points with ``sqrt(x^2 + z^2)`` below this (camera frame), m.
        voxel_size: when > 0, voxel-downsample a cloud of more than ``2 N``
            points first (m; the reference: 0.3 with KITTI accumulation, 0.2 on Oxford).
        num_nodes1: ``M1`` farthest-point-sampled nodes (0 disables).
        num_nodes2: ``M2`` nodes (0 disables).
        image_cache_mb: keep up to this many MB of row-cropped, scaled images
            in memory, per process (each loader worker holds its own; workers
            persist over epochs), so that each stored image is decoded once
            (0 disables). The demo config's 64 MB hold its training images, and the
            PNG decode is a large part of a sample's time (benchmarks/RESULTS.md,
            "Datasets and loading").
    """

    num_points: int = 20480
    image_size: tuple[int, int] = (160, 512)
    crop_top: int = 50
    crop_bottom: int = 0
    image_scale: float = 0.5
    max_range: float = 80.0
    voxel_size: float = 0.0
    num_nodes1: int = 128
    num_nodes2: int = 64
    image_cache_mb: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        if len(self.image_size) != 2 or self.image_size[0] % 32 or self.image_size[1] % 32 or min(self.image_size) < 32:
            raise SettingError(f"image_size {self.image_size} must be two multiples of 32 (the grid cell)", self)
        if self.num_points < 1:
            raise SettingError(f"num_points must be positive, not {self.num_points}", self)
        if min(self.num_nodes1, self.num_nodes2) < 0 or max(self.num_nodes1, self.num_nodes2) > self.num_points:
            raise SettingError(
                f"num_points {self.num_points} / num_nodes1 {self.num_nodes1} / num_nodes2 {self.num_nodes2}: "
                f"{max(self.num_nodes1, self.num_nodes2)} nodes requested from {self.num_points} points",
                self,
            )
        if min(self.crop_top, self.crop_bottom) < 0 or not self.image_scale > 0:
            raise SettingError(
                "crops must be >= 0 rows and image_scale > 0, "
                f"not {self.crop_top} / {self.crop_bottom} / {self.image_scale}",
                self,
            )
        if not self.image_cache_mb >= 0:
            raise SettingError(f"image_cache_mb must be >= 0, not {self.image_cache_mb}", self)
        if not self.max_range > 0 or self.voxel_size < 0:
            raise SettingError(
                f"max_range must be > 0 m and voxel_size >= 0 m, not {self.max_range} / {self.voxel_size}", self
            )


@dataclass(frozen=True)
class Augmentation:
    """The training perturbation ``G_r``, noise and mirroring. Validation and test
    draw ``G_r`` from the same ranges with fixed seeds, add no noise and mirror nothing.

    Args:
        rotation_range: half-ranges of ``G_r``'s angles about camera x, y, z
            (rad); ``(0, pi, 0)`` is the paper's yaw-only '2D' augmentation.
        translation_range: half-ranges of ``G_r``'s translation along camera
            x, y, z (m); ``None`` (KITTI): ``(0, 0, 0)`` for ``nearby`` pairs
            (the frames' own offset is the translation, as the reference code)
            and ``(10, 0, 10)`` for ``same_frame`` pairs.
        point_jitter: std of the Gaussian noise added to points in training
            (m), clipped at 5 sigma.
        color_jitter: brightness, contrast, saturation, hue jitter in training
            (0 disables each).
        mirror: probability that a training sample is mirrored about the camera's
            vertical (y-z) plane: the image flipped left-right, its principal point
            with it, and the cloud's camera-frame x negated, labels and pose to match
            (0 draws no coin: every sample as without the option).
        tilt: in training, ``G_r`` also turns the cloud by up to this many
            degrees about the camera's x and z axes (uniform; labels and pose
            follow), so that the lidar's axis in the cloud's frame, which
            KITTI's mount holds 0.6 deg from the camera's, does not say which
            way the camera faces (0 draws nothing).
    """

    rotation_range: tuple[float, float, float] = (0.0, math.pi, 0.0)
    translation_range: tuple[float, float, float] | None = None
    point_jitter: float = 0.01
    color_jitter: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.1)
    mirror: float = 0.0
    tilt: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation_range", _floats("rotation_range", self.rotation_range, 3))
        if self.translation_range is not None:
            object.__setattr__(self, "translation_range", _floats("translation_range", self.translation_range, 3))
        object.__setattr__(self, "color_jitter", _floats("color_jitter", self.color_jitter, 4))
        if self.point_jitter < 0:
            raise SettingError(f"point_jitter must be >= 0 m, not {self.point_jitter}", self)
        if not 0 <= self.mirror <= 1:
            raise SettingError(f"mirror is a probability in [0, 1], not {self.mirror}", self)
        if not 0 <= self.tilt <= 30:
            raise SettingError(f"tilt must be in [0, 30] degrees, not {self.tilt}", self)

    def for_pairing(self, pairing: str) -> Augmentation:
        """This augmentation with ``translation_range`` set for ``pairing``
        where it is ``None``."""
        if self.translation_range is not None:
            return self
        return replace(self, translation_range=(0.0, 0.0, 0.0) if pairing == "nearby" else (10.0, 0.0, 10.0))


def _floats(name: str, values, length: int) -> tuple[float, ...]:
    values = tuple(float(v) for v in values)
    if len(values) != length or any(v < 0 or not math.isfinite(v) for v in values):
        raise SettingError(f"{name} must be {length} half-ranges >= 0, not {values}")
    return values


def as_dict(settings: Preprocessing | Augmentation) -> dict:
    """Plain values (tuples as lists), as YAML and a checkpoint's
    hyper-parameters keep them."""
    return {f.name: list(v) if isinstance(v := getattr(settings, f.name), tuple) else v for f in fields(settings)}


# each dataset's defaults
KITTI_PREPROCESSING = Preprocessing()
OXFORD_PREPROCESSING = Preprocessing(image_size=(384, 640), crop_top=0, crop_bottom=160, max_range=50.0, voxel_size=0.2)
OXFORD_AUGMENTATION = Augmentation(translation_range=(10.0, 0.0, 10.0))
# a test sample of one's own image and cloud: nothing perturbed
NO_AUGMENTATION = Augmentation((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, (0.0, 0.0, 0.0, 0.0))
