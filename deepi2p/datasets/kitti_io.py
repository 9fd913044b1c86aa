"""Readers for the files of the KITTI Odometry layout (see docs/conventions.md).

Each reader validates what it reads and raises :class:`DatasetError` naming the
file, never returning a silently wrong array.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError


def check_scan_size(path: Path) -> None:
    """A :class:`DatasetError` unless ``path`` is a file of whole points (16
    bytes each), without reading it: a reader checks every scan this way
    before it serves one."""
    if not path.is_file():
        raise DatasetError(f"{path}: scan file not found")
    size = path.stat().st_size
    if size == 0:
        raise DatasetError(f"{path}: empty scan file (0 bytes)")
    if size % 16:
        raise DatasetError(
            f"{path}: {size} bytes is not a multiple of 16 (4 float32 per point): truncated or not a KITTI .bin"
        )


def read_velodyne(path: str | Path) -> np.ndarray:
    """A scan ``(N, 4)`` float32 (x, y, z, reflectance, velodyne frame) from a ``.bin``."""
    path = Path(path)
    check_scan_size(path)
    scan = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    # the low words of float64 values read as float32 are mostly denormal-sized
    # noise; real float32 lidar values are 0 or far above 1e-20
    tiny = np.count_nonzero((np.abs(scan) < 1e-20) & (scan != 0))
    if tiny > 0.01 * scan.size:
        raise DatasetError(
            f"{path}: {tiny} values below 1e-20: looks like float64 data, not float32 x, y, z, reflectance"
        )
    # One float64 sum is finite exactly when every value is (the values are far
    # below float64's range): the cheap test, the count only on failure.
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(scan.sum(dtype=np.float64))
    if not finite:
        bad = int((~np.isfinite(scan).all(1)).sum())
        raise DatasetError(f"{path}: {bad} of {len(scan)} points are NaN or infinite")
    # float64 data read as float32 gives huge or denormal values; real lidar
    # coordinates stay within a few hundred metres.
    extent = max(-scan[:, :3].min(), scan[:, :3].max())
    if extent > 1e4:
        raise DatasetError(f"{path}: coordinates up to {extent:.3g} m: not float32 x, y, z, reflectance")
    return scan


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """``calib.txt`` as a dict of ``(3, 4)`` float64 matrices (P0..P3, Tr)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: calibration file not found")
    calib: dict[str, np.ndarray] = {}
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise DatasetError(
            f"{path}: not a text file (expected lines 'P0: 12 numbers', ..., 'Tr: 12 numbers')"
        ) from None
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, _, values = line.partition(":")
        try:
            numbers = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError as error:
            raise DatasetError(f"{path}:{number}: {error}") from None
        if numbers.size != 12:
            raise DatasetError(f"{path}:{number}: {key.strip()} has {numbers.size} numbers, expected 12 (3x4)")
        calib[key.strip()] = numbers.reshape(3, 4)
    return calib


def camera_from_calib(
    calib: dict[str, np.ndarray], camera: int = 2, path: str | Path = "calib.txt"
) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics ``K (3, 3)`` of ``image_<camera>`` and the pose ``(4, 4)`` from the
    velodyne frame to that camera's frame: ``T = [I | inv(K) P[:, 3]] @ Tr``."""
    key = f"P{camera}"
    for needed in (key, "Tr"):
        if needed not in calib:
            raise DatasetError(f"{path}: no {needed} line (found {', '.join(sorted(calib)) or 'nothing'})")
    return camera_from_projection(calib[key], np.vstack([calib["Tr"], [0.0, 0.0, 0.0, 1.0]]))


def camera_from_projection(P: np.ndarray, velo_to_cam0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics ``K (3, 3)`` of a rectified camera of projection ``P (3, 4)``
    and the velodyne -> camera transform ``(4, 4)``, such that
    ``K @ (T @ X)[:3] = P @ velo_to_cam0 @ X``."""
    K = P[:, :3].copy()
    T = np.eye(4)
    T[:3, 3] = np.linalg.solve(K, P[:, 3])
    return K, T @ velo_to_cam0


def read_poses(path: str | Path) -> np.ndarray:
    """``poses/XX.txt`` as ``(F, 4, 4)`` float64 cam0 -> world poses."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: poses file not found")
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (ValueError, UnicodeDecodeError) as error:
        raise DatasetError(f"{path}: not 12 numbers per line ({error})") from None
    if rows.shape[1] != 12:
        raise DatasetError(f"{path}: {rows.shape[1]} numbers per line, expected 12 (3x4 row-major)")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses
