"""KITTI raw drives read in place, as the raw release distributes them:

    ROOT/YYYY_MM_DD/calib_cam_to_cam.txt     P_rect_0X, R_rect_00 (cameras 00-03)
    ROOT/YYYY_MM_DD/calib_velo_to_cam.txt    R, T: velodyne -> camera 00 (unrectified)
    ROOT/YYYY_MM_DD/calib_imu_to_velo.txt    R, T: IMU / GPS (oxts) -> velodyne
    ROOT/YYYY_MM_DD/YYYY_MM_DD_drive_NNNN_sync/image_02/data/NNNNNNNNNN.png   (image_03: right)
    ROOT/YYYY_MM_DD/YYYY_MM_DD_drive_NNNN_sync/velodyne_points/data/NNNNNNNNNN.bin
    ROOT/YYYY_MM_DD/YYYY_MM_DD_drive_NNNN_sync/oxts/data/NNNNNNNNNN.txt

The poses come from the oxts records by the raw devkit's convention and are
expressed like the odometry poses (rectified camera 0 -> world), so a drive is
a :class:`~deepi2p.datasets.kitti.KittiOdometry` sequence to every pairing,
solver and metric.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import DatasetError, SettingError
from .kitti import KittiOdometry, _Camera, _Sequence, split_sequence
from .kitti_io import camera_from_projection, check_scan_size

log = logging.getLogger(__name__)

DRIVE_NAME = re.compile(r"(\d{4}_\d{2}_\d{2})_drive_\d{4}_(sync|extract)")
CALIB_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")
# the raw devkit's Earth radius (m) of its Mercator projection
EARTH_RADIUS = 6378137.0


def read_raw_calib(path: str | Path) -> dict[str, np.ndarray]:
    """One of the raw release's ``calib_*.txt`` files as a dict of float64
    vectors by key (``calib_time``, a date, is left out)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(
            f"{path}: calibration file not found (a raw drive's date folder holds {', '.join(CALIB_FILES)})"
        )
    calib = {}
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: not a text file (expected lines 'KEY: numbers')") from None
    for number, line in enumerate(lines, 1):
        key, colon, values = line.partition(":")
        if not line.strip() or key.strip() == "calib_time":
            continue
        try:
            if not colon:
                raise ValueError(f"no 'KEY:' in {line[:40]!r}")
            calib[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError as error:
            raise DatasetError(f"{path}:{number}: {error}") from None
    return calib


def _entry(calib: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in calib:
        raise DatasetError(f"{path}: no {key} line (found {', '.join(sorted(calib)) or 'nothing'})")
    if calib[key].size != size:
        raise DatasetError(f"{path}: {key} has {calib[key].size} numbers, expected {size}")
    return calib[key]


def _rigid(calib: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """The ``(4, 4)`` transform of a file's ``R`` (3 x 3, row-major) and ``T``."""
    G = np.eye(4)
    G[:3, :3] = _entry(calib, "R", 9, path).reshape(3, 3)
    G[:3, 3] = _entry(calib, "T", 3, path)
    return G


def raw_projection(calib: dict[str, np.ndarray], camera: int, path: Path) -> np.ndarray:
    """``P_rect_0<camera> (3, 4)`` of a ``calib_cam_to_cam.txt`` read by
    :func:`read_raw_calib` from ``path`` (named in the error when it lacks one)."""
    return _entry(calib, f"P_rect_0{camera}", 12, path).reshape(3, 4)


def raw_calibration(
    date_folder: str | Path, cameras: list[int]
) -> tuple[dict[int, np.ndarray], np.ndarray, np.ndarray]:
    """A day's calibration: ``P_rect_0c (3, 4)`` per camera, the velodyne ->
    rectified camera 0 transform ``R_rect_00 @ [R|T]_velo_to_cam (4, 4)``
    and the IMU -> velodyne transform ``(4, 4)``."""
    folder = Path(date_folder)
    cam_path, velo_path, imu_path = (folder / name for name in CALIB_FILES)
    cam = read_raw_calib(cam_path)
    R_rect = np.eye(4)
    R_rect[:3, :3] = _entry(cam, "R_rect_00", 9, cam_path).reshape(3, 3)
    P = {c: raw_projection(cam, c, cam_path) for c in cameras}
    velo_to_cam0 = R_rect @ _rigid(read_raw_calib(velo_path), velo_path)
    imu_to_velo = _rigid(read_raw_calib(imu_path), imu_path)
    return P, velo_to_cam0, imu_to_velo


def read_oxts(path: Path) -> np.ndarray:
    """The 30 values of one oxts record (``oxts/dataformat.txt``): latitude,
    longitude (deg), altitude (m), roll, pitch, yaw (rad), ..."""
    if not path.is_file():
        raise DatasetError(f"{path}: oxts record not found (each frame with an image and a scan needs one: its pose)")
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        raise DatasetError(f"{path}: not 30 numbers (an oxts record, oxts/dataformat.txt)") from None
    if values.size != 30 or not np.isfinite(values[:6]).all():
        raise DatasetError(
            f"{path}: {values.size} numbers{'' if values.size != 30 else ' (not finite)'}, "
            "expected 30 (oxts/dataformat.txt)"
        )
    return values


def oxts_poses(records: np.ndarray) -> np.ndarray:
    """IMU -> world poses ``(F, 4, 4)`` of oxts records ``(F, >= 6)`` by the raw
    devkit's convention: a Mercator projection scaled by the first record's
    latitude, the first record's position as the origin, rotation
    ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    lat, lon, alt = records[:, 0], records[:, 1], records[:, 2]
    scale = np.cos(np.radians(lat[0]))
    t = np.stack(
        [
            scale * EARTH_RADIUS * np.radians(lon),
            scale * EARTH_RADIUS * np.log(np.tan(np.radians(90.0 + lat) / 2.0)),
            alt,
        ],
        axis=1,
    )
    poses = np.tile(np.eye(4), (len(records), 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("xyz", records[:, 3:6]).as_matrix()
    poses[:, :3, 3] = t - t[0]
    return poses


class KittiRaw(KittiOdometry):
    """Image / point-cloud pairs of KITTI raw drives, read in place (the
    layout above; no conversion step).

    One item per (drive, camera, frame), as :class:`KittiOdometry`, whose
    arguments it takes: a sequence is a drive name such as
    ``2011_09_26_drive_0009_sync`` (``"2011_09_26_drive_0009_sync:4-7"``: its
    frames 4 to 7), ``root`` the folder of the date folders. A frame is one
    with an image of every camera the drive has and a scan; the cameras are
    those of ``cameras`` the drive has (``image_02``, ``image_03``). Scans are
    not de-skewed (as distributed: a scan sweeps for 0.1 s while the car
    moves). Every frame's oxts record is read at construction, and every
    scan's size checked, so a bad drive fails before the first sample.
    """

    def image_path(self, sequence: _Sequence, camera: int, frame: int) -> Path:
        return sequence.folder / f"image_0{camera}" / "data" / f"{frame:010d}.png"

    def scan_path(self, sequence: _Sequence, frame: int) -> Path:
        return sequence.folder / "velodyne_points" / "data" / f"{frame:010d}.bin"

    def _open_sequence(self, spec: str) -> _Sequence:
        if self.depth:
            raise SettingError("depth: KITTI raw drives have no depth maps in their layout", self)
        name, frame_range = split_sequence(spec)
        match = DRIVE_NAME.fullmatch(name)
        if match is None:
            raise DatasetError(f"{self.root}: {name!r} is not a raw drive name such as 2011_09_26_drive_0009_sync")
        date_folder = self.root / match.group(1)
        folder = date_folder / name
        if match.group(2) == "extract":
            raise DatasetError(f"{folder}: an _extract drive (unrectified images, text scans); read its _sync drive")
        if not folder.is_dir():
            raise DatasetError(f"{folder}: drive folder not found")
        scans_folder = folder / "velodyne_points" / "data"
        scans = {int(p.stem) for p in scans_folder.glob("*.bin") if p.stem.isdigit()}
        if not scans:
            raise DatasetError(f"{scans_folder}: no NNNNNNNNNN.bin scans")
        cameras = [c for c in self.cameras if (folder / f"image_0{c}" / "data").is_dir()]
        if len(cameras) < len(self.cameras):
            log.info(
                "%s: no images of camera %s; pairing camera %s",
                folder,
                sorted(set(self.cameras) - set(cameras)),
                cameras,
            )
        if not cameras:
            raise DatasetError(f"{folder / f'image_0{self.cameras[0]}' / 'data'}: image folder not found")
        images = set.intersection(
            *(
                {int(p.stem) for p in (folder / f"image_0{c}" / "data").glob("*.png") if p.stem.isdigit()}
                for c in cameras
            )
        )
        frames = sorted(scans & images)
        unpaired = len(images - scans), len(scans - images)
        if any(unpaired):
            log.warning(
                "%s: skipping %d frames with an image but no scan and %d with a scan but no image", folder, *unpaired
            )
        if not frames:
            raise DatasetError(f"{folder}: no frame has both an image and a scan")
        # the devkit's Mercator scale and origin: the drive's first frame, whatever the span
        first = frames[0]
        if frame_range is not None:
            frames = [f for f in frames if frame_range[0] <= f <= frame_range[1]]
            if not frames:
                raise DatasetError(f"{scans_folder}: no frames {frame_range[0]}..{frame_range[1]} (sequence {spec!r})")
        sequence = _Sequence(name, folder, np.asarray(frames), None, None, {})
        for frame in frames:
            check_scan_size(self.scan_path(sequence, frame))
        P, sequence.velo_to_cam0, imu_to_velo = raw_calibration(date_folder, cameras)
        records = np.stack([read_oxts(folder / "oxts" / "data" / f"{f:010d}.txt") for f in [first, *frames]])
        imu_poses = oxts_poses(records)[1:]
        sequence.cam0_poses = imu_poses @ np.linalg.inv(imu_to_velo) @ np.linalg.inv(sequence.velo_to_cam0)
        for c in cameras:
            K, velo_to_cam = camera_from_projection(P[c], sequence.velo_to_cam0)
            cam0_to_cam = velo_to_cam @ np.linalg.inv(sequence.velo_to_cam0)
            poses = sequence.cam0_poses @ np.linalg.inv(cam0_to_cam)
            sequence.cameras[c] = _Camera(
                K, velo_to_cam, cam0_to_cam, poses, self._nearby_candidates(poses[:, :3, 3], sequence.frames)
            )
        return sequence
