"""KITTI Odometry image / point-cloud pairs, read from the layout as distributed
(docs/conventions.md): ``sequences/XX/{velodyne,image_2,image_3,calib.txt}`` and
``poses/XX.txt``.
"""

from __future__ import annotations

import functools
import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import DatasetError, SettingError
from ..files import read_depth, read_image, save_atomic
from ..upgrade import as_instance
from .kitti_io import (
    camera_from_calib,
    read_calib,
    read_poses,
    read_velodyne,
)
from .sample import OnError, PairDataset, RawPair, Split
from .settings import KITTI_PREPROCESSING, Augmentation, Preprocessing

Pairing = Literal["nearby", "same_frame"]

log = logging.getLogger(__name__)


def sequence_names(sequences: list[str | int]) -> list[str]:
    """KITTI sequence folder names: numbers as two digits (YAML reads an
    unquoted ``00`` or ``07`` as the integer 0 or 7, but ``08`` as a string)."""
    names = []
    for s in sequences:
        if isinstance(s, bool) or not isinstance(s, (str, int)):
            raise SettingError(f"a sequence is a folder name such as '00', not {s!r}")
        names.append(f"{s:02d}" if isinstance(s, int) else s)
    return names


def split_sequence(name: str) -> tuple[str, tuple[int, int] | None]:
    """A sequence name and the frames it selects: ``"00"`` is every frame of
    folder 00, ``"00:4-7"`` frames 4 to 7 of it (inclusive)."""
    folder, colon, span = name.partition(":")
    if not colon:
        return name, None
    first, dash, last = span.partition("-")
    if not (folder and dash and first.isdigit() and last.isdigit() and int(first) <= int(last)):
        raise SettingError(
            f"sequence {name!r}: expected a folder name, or NAME:FIRST-LAST for frames FIRST..LAST, e.g. '00:0-3'"
        )
    return folder, (int(first), int(last))


def overlapping_sequences(a: list[str | int], b: list[str | int]) -> list[str]:
    """The sequences (with frame ranges) of ``a`` that share a frame with one
    of ``b``: the same folder, and frame ranges that meet (no range: every frame).

    >>> overlapping_sequences(["08", "00:0-3"], ["00:4-7", "09"])
    []
    >>> overlapping_sequences(["00:0-5"], ["00:4-7"])
    ['00:0-5']
    """

    def spans(names: list[str | int]) -> list[tuple[str, str, tuple[int, int] | None]]:
        return [(name, *split_sequence(name)) for name in sequence_names(names)]

    def meet(x: tuple[int, int] | None, y: tuple[int, int] | None) -> bool:
        return x is None or y is None or (x[0] <= y[1] and y[0] <= x[1])

    others = spans(b)
    return [name for name, folder, span in spans(a) if any(folder == f and meet(span, s) for _, f, s in others)]


@dataclass
class _Camera:
    K: np.ndarray  # (3, 3) intrinsics of image_<c>
    velo_to_cam: np.ndarray  # (4, 4) velodyne -> camera c of the same frame
    cam0_to_cam: np.ndarray  # (4, 4) rectified camera 0 -> camera c (the P_c offset)
    poses: np.ndarray | None  # (F, 4, 4) camera c -> world, indexed by frame position
    candidates: np.ndarray | None  # (F, 2 * gap + 1) bool, image frame p + d - gap pairs with cloud p


@dataclass
class _Sequence:
    name: str
    folder: Path
    frames: np.ndarray  # (F,) frame numbers, sorted
    cam0_poses: np.ndarray | None  # (F, 4, 4) cam0 -> world, indexed by frame position
    velo_to_cam0: np.ndarray  # (4, 4) Tr
    cameras: dict[int, _Camera]


class KittiOdometry(PairDataset):
    """Image / point-cloud pairs of KITTI Odometry (paper, Sec. 4.2 and Sec. 6).

    One item per (sequence, camera, cloud frame ``i``). The scan of frame ``i`` is
    expressed in the camera-``c`` frame of frame ``i`` (through ``calib.txt``), so
    ``G_pc_cam`` is the identity for ``same_frame`` and, for ``nearby``, the relative
    pose from camera ``c`` at frame ``i`` to camera ``c`` at the image's frame ``j``
    (from ``poses/XX.txt``). Samples are dicts documented in
    :mod:`deepi2p.datasets.sample`: ``image (3, 160, 512)``, ``points (N, 3)``, ...

    Args:
        root: folder holding ``sequences/`` (and ``poses/`` for ``nearby`` or accumulation).
        sequences: sequence names, e.g. ``["00", "01"]`` (numbers name the
            two-digit folders: ``[0, 7]`` is ``["00", "07"]``); ``"00:4-7"``
            is frames 4 to 7 of sequence 00.
        split: ``train``, ``val`` or ``test`` (see :class:`~deepi2p.datasets.sample.PairDataset`).
        pairing: ``nearby``, the paper's protocol: the image of a frame ``j`` whose
            camera lies within ``max_translation`` of frame ``i``'s (and at most
            ``max_frame_gap`` frames away, as the reference code); or ``same_frame``,
            CorrI2P's: the image of frame ``i`` itself, with ``G_r`` adding a random
            translation (+-10 m along camera x and z by default).
        cameras: which colour cameras to pair with, 2 (left) and / or 3 (right);
            each camera gives one item per frame.
        max_translation: largest camera distance of a ``nearby`` pair (m).
        max_frame_gap: largest frame distance of a ``nearby`` pair.
        accumulation_offsets: frame offsets of the neighbouring scans merged into
            the cloud of frame ``i`` with the poses, e.g. ``[-18, -12, -6, 6, 12, 18]``
            as the reference code; offsets past the sequence's ends are dropped.
        preprocessing: crop and scale, range, voxel grid, points, nodes
            (:class:`~deepi2p.datasets.Preprocessing`; KITTI's: 50 rows of sky
            dropped, 370-376 rows minus 50 scaled by 0.5 leave 160-163, the
            paper's 20480 points; the reference's voxel grid with
            accumulation is 0.3 m).
        augmentation: ``G_r``'s ranges and the training noise
            (:class:`~deepi2p.datasets.Augmentation`); a ``translation_range``
            of ``None`` is ``(0, 0, 0)`` for ``nearby`` (the frames' own offset
            is the translation, as the reference) and ``(10, 0, 10)`` for
            ``same_frame``.
        cache_dir: when set, decoded images and (accumulated) camera-frame clouds are
            kept there as ``.npy`` and read back instead of the PNG / scans; delete
            it when the data changes.
        seed: seed of the fixed validation / test draws.
        on_error: ``raise`` a :class:`DatasetError` naming the bad file, or ``skip``
            (logged): frames without an image are dropped at construction, unreadable
            samples replaced by the next one.
        draws: list every pair this many times; in ``val`` / ``test`` each copy
            draws its own fixed perturbation and points (seeded by its index),
            so a split of few frames scores more pairs.
        depth: also serve the image's depth map ``depth (1, H, W)`` (metres,
            0 where unknown), read from ``sequences/XX/depth_<camera>/NNNNNN.png``
            (KITTI's uint16 PNG, metres x 256; ``deepi2p synth --depth`` writes
            them), cropped and scaled with the image: what a monocular depth
            network trains on.
        context_offsets: also serve the images of these neighbouring frames
            (e.g. ``[-1, 1]``; an offset past the sequence's end is mirrored)
            as ``context_images (C, 3, H, W)``, through the image's crop and
            colour jitter, and ``context_poses (C, 4, 4)`` from the image's
            camera frame to theirs (from ``poses/XX.txt``): the views of a
            self-supervised depth network.
    """

    def __init__(
        self,
        root: str | Path,
        sequences: list[str | int],
        split: Split = "train",
        pairing: Pairing = "nearby",
        cameras: list[int] = [2, 3],
        max_translation: float = 10.0,
        max_frame_gap: int = 40,
        accumulation_offsets: list[int] = [],
        preprocessing: Preprocessing = KITTI_PREPROCESSING,
        augmentation: Augmentation = Augmentation(),
        cache_dir: str | Path | None = None,
        seed: int = 0,
        on_error: OnError = "raise",
        draws: int = 1,
        depth: bool = False,
        context_offsets: list[int] = [],
    ) -> None:
        if draws < 1:
            raise SettingError(f"draws must be >= 1, not {draws}", self)
        if pairing not in ("nearby", "same_frame"):
            raise SettingError(f"pairing must be 'nearby' or 'same_frame', not {pairing!r}", self)
        augmentation = as_instance(augmentation, Augmentation).for_pairing(pairing)
        super().__init__(split, as_instance(preprocessing, Preprocessing), augmentation, seed, on_error)
        self.root = Path(root)
        self.pairing = pairing
        self.cameras = list(cameras)
        self.max_translation = max_translation
        self.max_frame_gap = max_frame_gap
        self.accumulation_offsets = sorted(set(accumulation_offsets) - {0})
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.depth = depth
        self.context_offsets = [int(o) for o in context_offsets]
        if 0 in self.context_offsets:
            raise SettingError("context_offsets name other frames: 0 is the image itself", self)
        if not self.root.is_dir():
            raise DatasetError(
                f"{self.root}: KITTI root folder not found (the folder holding sequences/XX/; "
                "set data.init_args.root, or generate a world in this layout with `deepi2p synth`)"
            )
        if not sequences:
            raise SettingError("no sequences given", self)
        for camera in self.cameras:
            if camera not in (2, 3):
                raise SettingError(f"cameras must be 2 and / or 3 (the colour cameras), not {camera}", self)
        self.sequences = [self._open_sequence(name) for name in sequence_names(sequences)]
        self.items = [
            (s, camera, position)
            for s, sequence in enumerate(self.sequences)
            for camera in sequence.cameras
            for position in range(len(sequence.frames))
        ] * draws

    def __len__(self) -> int:
        return len(self.items)

    def _open_sequence(self, spec: str) -> _Sequence:
        name, frame_range = split_sequence(spec)
        folder = self.root / "sequences" / name
        if not folder.is_dir():
            raise DatasetError(f"{folder}: sequence folder not found")
        velodyne = folder / "velodyne"
        if not velodyne.is_dir():
            raise DatasetError(f"{velodyne}: velodyne folder not found")
        frames = sorted(int(p.stem) for p in velodyne.glob("*.bin") if p.stem.isdigit())
        if not frames:
            raise DatasetError(f"{velodyne}: no NNNNNN.bin scans")
        scan_count = len(frames)
        for camera in self.cameras:
            images = folder / f"image_{camera}"
            if not images.is_dir():
                raise DatasetError(f"{images}: image folder not found")
            present = {int(p.stem) for p in images.glob("*.png") if p.stem.isdigit()}
            missing = [f for f in frames if f not in present]
            if missing:
                first = images / f"{missing[0]:06d}.png"
                if self.on_error == "raise":
                    raise DatasetError(f"{first}: image not found ({len(missing)} scans of {velodyne} have no image)")
                log.warning("%s: image not found; skipping %d frames without an image", first, len(missing))
                frames = [f for f in frames if f in present]
        if frame_range is not None:
            frames = [f for f in frames if frame_range[0] <= f <= frame_range[1]]
            if not frames:
                raise DatasetError(f"{velodyne}: no frames {frame_range[0]}..{frame_range[1]} (sequence {spec!r})")
        calib_path = folder / "calib.txt"
        calib = read_calib(calib_path)
        cameras = {}
        for camera in self.cameras:
            K, velo_to_cam = camera_from_calib(calib, camera, calib_path)
            velo_to_cam0 = np.vstack([calib["Tr"], [0.0, 0.0, 0.0, 1.0]])
            cameras[camera] = _Camera(K, velo_to_cam, velo_to_cam @ np.linalg.inv(velo_to_cam0), None, None)
        frames = np.asarray(frames)
        cam0_poses = None
        if self.pairing == "nearby" or self.accumulation_offsets or self.context_offsets:
            poses_path = self.root / "poses" / f"{name}.txt"
            all_poses = read_poses(poses_path)
            if len(all_poses) != scan_count or frames.max() >= len(all_poses):
                raise DatasetError(
                    f"{poses_path}: {len(all_poses)} poses for {scan_count} scans in {velodyne} (frames "
                    f"{frames.min()}..{frames.max()}): expected one pose per frame"
                )
            cam0_poses = all_poses[frames]
            for cam in cameras.values():
                cam.poses = cam0_poses @ np.linalg.inv(cam.cam0_to_cam)
                cam.candidates = self._nearby_candidates(cam.poses[:, :3, 3], frames)
        return _Sequence(name, folder, frames, cam0_poses, velo_to_cam0, cameras)

    def _nearby_candidates(self, centres: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """``(F, 2 gap + 1)`` mask: column ``d`` marks position ``p + d - gap`` as an
        image for cloud ``p`` (camera centres closer than ``max_translation``)."""
        gap = self.max_frame_gap
        count = len(centres)
        offsets = np.arange(-gap, gap + 1)
        other = np.arange(count)[:, None] + offsets[None, :]
        valid = (other >= 0) & (other < count)
        other_c = np.clip(other, 0, count - 1)
        near = np.linalg.norm(centres[other_c] - centres[:, None], axis=-1) < self.max_translation
        within = np.abs(frames[other_c] - frames[:, None]) <= gap
        return valid & near & within

    def _read(self, index: int, rng: np.random.Generator) -> RawPair:
        s, camera, position = self.items[index]
        sequence = self.sequences[s]
        cam = sequence.cameras[camera]
        if self.pairing == "nearby":
            choices = np.flatnonzero(cam.candidates[position]) - self.max_frame_gap + position
            image_position = int(rng.choice(choices))
            G_pc_cam = np.linalg.inv(cam.poses[image_position]) @ cam.poses[position]
        else:
            image_position = position
            G_pc_cam = np.eye(4)
        cloud_frame = int(sequence.frames[position])
        image_frame = int(sequence.frames[image_position])
        image_path = self.image_path(sequence, camera, image_frame)
        cloud_path = self.scan_path(sequence, cloud_frame)
        depth_path = sequence.folder / f"depth_{camera}" / f"{image_frame:06d}.png"
        context, context_poses = self._context(sequence, camera, image_position)
        return RawPair(
            image=lambda: self._cached(sequence, f"image_{camera}", image_frame, lambda: read_image(image_path)),
            image_path=image_path,
            K=cam.K,
            cloud=self._cached(
                sequence, f"cloud_{self._cloud_key()}", cloud_frame, lambda: self._cloud(sequence, position)
            ),
            cloud_to_camera=cam.velo_to_cam,
            cloud_path=cloud_path,
            G_pc_cam=G_pc_cam,
            sequence=sequence.name,
            image_frame=image_frame,
            cloud_frame=cloud_frame,
            **({"depth": lambda: read_depth(depth_path), "depth_path": depth_path} if self.depth else {}),
            context=context,
            context_poses=context_poses,
        )

    def _context(self, sequence: _Sequence, camera: int, position: int):
        """The readers of the images ``context_offsets`` away from ``position``
        and the poses from its camera frame to theirs (see the class)."""
        if not self.context_offsets:
            return (), None
        cam, count = sequence.cameras[camera], len(sequence.frames)
        readers, poses = [], []
        for offset in self.context_offsets:
            other = position + offset if 0 <= position + offset < count else position - offset
            other = min(max(other, 0), count - 1)
            path = self.image_path(sequence, camera, int(sequence.frames[other]))
            readers.append((functools.partial(read_image, path), path))
            poses.append(np.linalg.inv(cam.poses[other]) @ cam.poses[position])
        return tuple(readers), np.stack(poses)

    def _cloud(self, sequence: _Sequence, position: int) -> np.ndarray:
        """The scan of ``position`` with its accumulated neighbours, in the velodyne
        frame of that frame: ``(P, 4)`` float32."""
        frame = sequence.frames[position]
        parts = [read_velodyne(self.scan_path(sequence, frame))]
        for offset in self.accumulation_offsets:
            other = np.searchsorted(sequence.frames, frame + offset)
            if other >= len(sequence.frames) or sequence.frames[other] != frame + offset:
                continue
            # velodyne_j -> cam0_j -> world -> cam0_i -> velodyne_i
            cam0_j_to_i = np.linalg.inv(sequence.cam0_poses[position]) @ sequence.cam0_poses[other]
            velo_j_to_i = np.linalg.inv(sequence.velo_to_cam0) @ cam0_j_to_i @ sequence.velo_to_cam0
            scan = read_velodyne(self.scan_path(sequence, frame + offset))
            parts.append(transform_cloud(velo_j_to_i, scan))
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def _cloud_key(self) -> str:
        return hashlib.sha1(repr(self.accumulation_offsets).encode()).hexdigest()[:8]

    def image_path(self, sequence: _Sequence, camera: int, frame: int) -> Path:
        """The image of ``frame`` from colour camera ``camera`` (2 or 3)."""
        return sequence.folder / f"image_{camera}" / f"{frame:06d}.png"

    def scan_path(self, sequence: _Sequence, frame: int) -> Path:
        """The velodyne scan of ``frame``."""
        return sequence.folder / "velodyne" / f"{frame:06d}.bin"

    def _cached(self, sequence: _Sequence, kind: str, frame: int, load) -> np.ndarray:
        if self.cache_dir is None:
            return load()
        root_key = hashlib.sha1(str(self.root.resolve()).encode()).hexdigest()[:8]
        path = self.cache_dir / f"kitti_{root_key}" / sequence.name / kind / f"{frame:06d}.npy"
        if path.is_file():
            try:
                return np.load(path)
            except (ValueError, OSError) as error:
                log.warning("%s: unreadable cache entry (%s); reading it again", path, error)
        array = load()
        save_atomic(path, array)
        return array


def transform_cloud(G: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """``G (4, 4)`` applied to the xyz of ``cloud (P, C)`` (xyz, then features),
    features kept."""
    A = np.eye(cloud.shape[1], dtype=np.float32)
    A[:3, :3] = G[:3, :3].T
    b = np.zeros(cloud.shape[1], dtype=np.float32)
    b[:3] = G[:3, 3]
    return cloud @ A + b
