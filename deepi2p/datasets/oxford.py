"""Oxford RobotCar image / point-cloud pairs, read from the preprocessed layout of
the reference implementation (written by ``deepi2p prepare-oxford``)::

    ROOT/train.txt, val.txt, test.txt       traversal names of each split, one a line
    ROOT/<traversal>/pc_timestamps.npy      (P,) int64 cloud timestamps (us)
    ROOT/<traversal>/pc_poses.npy           (P, 4, 4) camera -> origin, RobotCar axes
    ROOT/<traversal>/camera_timestamps.npy  (C,) int64 image timestamps (us)
    ROOT/<traversal>/camera_poses.npy       (C, 4, 4) camera -> origin, RobotCar axes
    ROOT/<traversal>/stereo/centre/<ts>.jpg centre camera, 960 x 1280 RGB
    ROOT/<traversal>/lms_front/<ts>.npy     (4, N) float32: xyz in the (OpenCV) camera
                                            frame at <ts>, reflectance

Poses use RobotCar's axes (x forward, y right, z down); clouds are already in the
OpenCV camera frame (x right, y down, z forward), ``X_cv = ROBOTCAR_TO_CV @ X``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from ..files import read_image
from .sample import OnError, PairDataset, RawPair, Split
from .settings import (
    OXFORD_AUGMENTATION,
    OXFORD_PREPROCESSING,
    Augmentation,
    Preprocessing,
)

# Intrinsics of the Bumblebee XB3 centre camera for the full 960 x 1280 frame.
OXFORD_K = np.array([[964.828979, 0.0, 643.788025], [0.0, 964.828979, 484.407990], [0.0, 0.0, 1.0]])

# RobotCar axes (x forward, y right, z down) -> OpenCV camera axes.
ROBOTCAR_TO_CV = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

LAYOUT_FILES = ("pc_timestamps.npy", "pc_poses.npy", "camera_timestamps.npy", "camera_poses.npy")


class Oxford(PairDataset):
    """Image / point-cloud pairs of Oxford RobotCar (paper, Sec. 6; supp. C.1).

    One item per cloud (built every ``cloud_interval`` m from 100 m of pushbroom
    scans). Its image is drawn among the centre-camera frames whose camera lies
    within ``max_translation`` of the cloud's. Samples are dicts documented in
    :mod:`deepi2p.datasets.sample`: ``image (3, 384, 640)``, ``points (N, 3)``, ...;
    ``image_frame`` and ``cloud_frame`` are the timestamps (us).

    Args:
        root: the prepared folder (``deepi2p prepare-oxford --out``).
        split: ``train``, ``val`` or ``test``: reads ``train.txt``, ``val.txt`` or ``test.txt``.
        traversals: traversal names overriding the split's list.
        max_translation: largest camera distance of a pair (m).
        cloud_interval: distance between consecutive clouds (m), bounds the search.
        preprocessing: crop and scale, range, voxel grid, points, nodes
            (:class:`~deepi2p.datasets.Preprocessing`; Oxford's: the 160 rows
            of the ego car dropped from the bottom of the 960-row frame, 800 x
            1280 scaled to 400 x 640, the reference's 0.2 m voxel grid).
        augmentation: ``G_r``'s ranges and the training noise
            (:class:`~deepi2p.datasets.Augmentation`; +-10 m along x and z).
        seed, on_error: as :class:`~deepi2p.datasets.kitti.KittiOdometry`.
    """

    def __init__(
        self,
        root: str | Path,
        split: Split = "train",
        traversals: list[str] | None = None,
        max_translation: float = 10.0,
        cloud_interval: float = 2.0,
        preprocessing: Preprocessing = OXFORD_PREPROCESSING,
        augmentation: Augmentation = OXFORD_AUGMENTATION,
        seed: int = 0,
        on_error: OnError = "raise",
    ) -> None:
        super().__init__(split, preprocessing, augmentation.for_pairing("same_frame"), seed, on_error)
        self.root = Path(root)
        self.max_translation = max_translation
        self.window = math.ceil(max_translation / cloud_interval)
        if not self.root.is_dir():
            raise DatasetError(
                f"{self.root}: Oxford root folder not found (set data.init_args.root; "
                "build it from the raw RobotCar release with `deepi2p prepare-oxford`)"
            )
        if traversals is None:
            traversals = read_traversal_list(self.root / f"{split}.txt")
        if not traversals:
            raise DatasetError(f"{self.root}: no traversals for split {split!r}")
        self.traversals = [_Traversal(self.root / name) for name in traversals]
        self.items = [
            (t, p) for t, traversal in enumerate(self.traversals) for p in range(len(traversal.pc_timestamps))
        ]

    def __len__(self) -> int:
        return len(self.items)

    def _read(self, index: int, rng: np.random.Generator) -> RawPair:
        t, p = self.items[index]
        traversal = self.traversals[t]
        stamps = traversal.pc_timestamps
        # Clouds are cloud_interval apart, so cameras within max_translation lie
        # between the clouds `window` steps before and after.
        first = np.searchsorted(traversal.camera_timestamps, stamps[max(0, p - self.window)], side="left")
        last = np.searchsorted(traversal.camera_timestamps, stamps[min(len(stamps) - 1, p + self.window)], side="right")
        pc_pose = traversal.pc_poses[p]
        distance = np.linalg.norm(traversal.camera_poses[first:last, :3, 3] - pc_pose[:3, 3], axis=-1)
        choices = first + np.flatnonzero(distance < self.max_translation)
        cloud_path = traversal.folder / "lms_front" / f"{stamps[p]}.npy"
        if len(choices) == 0:
            raise DatasetError(f"{cloud_path}: no camera frame within {self.max_translation} m of the cloud")
        c = int(rng.choice(choices))
        G_pc_cam = ROBOTCAR_TO_CV @ np.linalg.inv(traversal.camera_poses[c]) @ pc_pose @ ROBOTCAR_TO_CV.T
        image_stamp = int(traversal.camera_timestamps[c])
        image_path = traversal.folder / "stereo" / "centre" / f"{image_stamp}.jpg"
        return RawPair(
            image=read_image(image_path),
            image_path=image_path,
            K=OXFORD_K,
            cloud=read_cloud(cloud_path),
            cloud_to_camera=np.eye(4),
            cloud_path=cloud_path,
            G_pc_cam=G_pc_cam,
            sequence=traversal.folder.name,
            image_frame=image_stamp,
            cloud_frame=int(stamps[p]),
        )


class _Traversal:
    """The timestamps and poses of one prepared traversal, checked against each other."""

    def __init__(self, folder: Path) -> None:
        if not folder.is_dir():
            raise DatasetError(f"{folder}: traversal folder not found")
        self.folder = folder
        arrays = {}
        for name in LAYOUT_FILES:
            path = folder / name
            if not path.is_file():
                raise DatasetError(f"{path}: not found (prepare the traversal with deepi2p prepare-oxford)")
            try:
                arrays[name] = np.load(path)
            except (ValueError, OSError) as error:
                raise DatasetError(f"{path}: unreadable ({error})") from None
        for kind in ("pc", "camera"):
            stamps, poses = arrays[f"{kind}_timestamps.npy"], arrays[f"{kind}_poses.npy"]
            if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(stamps):
                raise DatasetError(
                    f"{folder / f'{kind}_poses.npy'}: shape {poses.shape}, expected ({len(stamps)}, 4, 4) "
                    f"to match {kind}_timestamps.npy"
                )
            if np.any(np.diff(stamps) <= 0):
                raise DatasetError(f"{folder / f'{kind}_timestamps.npy'}: timestamps not increasing")
        if len(arrays["camera_timestamps.npy"]) == 0:
            raise DatasetError(f"{folder / 'camera_timestamps.npy'}: no camera frames")
        self.pc_timestamps = arrays["pc_timestamps.npy"].astype(np.int64)
        self.pc_poses = arrays["pc_poses.npy"].astype(np.float64)
        self.camera_timestamps = arrays["camera_timestamps.npy"].astype(np.int64)
        self.camera_poses = arrays["camera_poses.npy"].astype(np.float64)


def read_traversal_list(path: Path) -> list[str]:
    """Traversal names of ``train.txt`` / ``val.txt`` / ``test.txt``, one a line."""
    if not path.is_file():
        raise DatasetError(
            f"{path}: traversal list not found (deepi2p prepare-oxford writes one per split; "
            "or write the split's traversal names into it, one a line)"
        )
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def read_cloud(path: Path) -> np.ndarray:
    """A prepared cloud ``lms_front/<ts>.npy`` (4, N) as ``(N, 4)`` float32."""
    if not path.is_file():
        raise DatasetError(f"{path}: cloud not found")
    try:
        cloud = np.load(path)
    except (ValueError, OSError) as error:
        raise DatasetError(f"{path}: unreadable ({error})") from None
    if cloud.ndim != 2 or cloud.shape[0] != 4:
        raise DatasetError(f"{path}: shape {cloud.shape}, expected (4, N): x, y, z, reflectance")
    if cloud.shape[1] == 0:
        raise DatasetError(f"{path}: empty cloud")
    if not np.isfinite(cloud).all():
        raise DatasetError(f"{path}: NaN or infinite values")
    return np.ascontiguousarray(cloud.T, dtype=np.float32)
