"""``deepi2p prepare-oxford``: build the Oxford layout read by :class:`~deepi2p.datasets.oxford.Oxford`
from the raw RobotCar release (paper, Sec. 6: a cloud every 2 m from 100 m of
accumulated front pushbroom scans, 0.1 m voxels; night traversals skipped).

Raw files, per traversal, as the robotcar-dataset-sdk reads them::

    RAW/<traversal>/lms_front/<ts>.bin      float64 little-endian, (N, 3) per scan: x, y, reflectance (laser frame)
    RAW/<traversal>/lms_front.timestamps    "<ts> <chunk>" a line
    RAW/<traversal>/vo/vo.csv               source_timestamp, destination_timestamp, x, y, z, roll, pitch, yaw
    RAW/<traversal>/gps/ins.csv             INS poses (northing, easting, down, roll, pitch, yaw), used without VO
    RAW/<traversal>/stereo/centre/<ts>.png  centre camera, GBRG Bayer
    RAW/<traversal>/stereo.timestamps       "<ts> <chunk>" a line
    RAW/<traversal>/tags.csv                optional; a 'night' tag skips the traversal
    EXTRINSICS/lms_front.txt, stereo.txt (and ins.txt for INS): "x y z roll pitch yaw",
                                            the sensor's pose in the vehicle frame

Poses of a traversal are relative to its first kept camera frame. Outputs are
written atomically and skipped when present, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from tqdm import tqdm

from ..errors import DatasetError
from ..files import save_atomic, write_atomic
from .oxford import LAYOUT_FILES, ROBOTCAR_TO_CV
from .sample import voxel_downsample

PROG = "deepi2p prepare-oxford"

log = logging.getLogger(__name__)


def build_se3_transform(xyzrpy: np.ndarray) -> np.ndarray:
    """``(4, 4)`` from ``x, y, z, roll, pitch, yaw`` with ``R = Rz(yaw) Ry(pitch) Rx(roll)``
    (robotcar-dataset-sdk's ``build_se3_transform``)."""
    G = np.eye(4)
    G[:3, :3] = Rotation.from_euler("xyz", xyzrpy[3:6]).as_matrix()
    G[:3, 3] = xyzrpy[:3]
    return G


def read_extrinsics(path: Path) -> np.ndarray:
    """A sensor's pose in the vehicle frame (sensor -> vehicle) from ``x y z roll pitch yaw``."""
    if not path.is_file():
        raise DatasetError(f"{path}: extrinsics file not found")
    values = path.read_text().split()
    try:
        numbers = np.array([float(v) for v in values[:6]])
    except ValueError as error:
        raise DatasetError(f"{path}: {error}") from None
    if len(numbers) != 6:
        raise DatasetError(f"{path}: {len(numbers)} numbers, expected 6 (x y z roll pitch yaw)")
    return build_se3_transform(numbers)


def read_timestamps(path: Path) -> np.ndarray:
    """First column of a ``.timestamps`` file, ``(T,)`` int64, increasing."""
    if not path.is_file():
        raise DatasetError(f"{path}: timestamps file not found")
    try:
        stamps = np.array([int(line.split()[0]) for line in path.read_text().splitlines() if line.strip()], np.int64)
    except ValueError as error:
        raise DatasetError(f"{path}: {error}") from None
    if len(stamps) == 0:
        raise DatasetError(f"{path}: no timestamps")
    if np.any(np.diff(stamps) <= 0):
        raise DatasetError(f"{path}: timestamps not increasing")
    return stamps


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    if not path.is_file():
        raise DatasetError(f"{path}: not found")
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    if len(rows) < 2:
        raise DatasetError(f"{path}: no data rows")
    header = [name.strip() for name in rows[0]]
    try:
        # INS rows carry text fields (status, UTM zone); keep the numeric table aligned.
        table = np.array([[_number(v) for v in row] for row in rows[1:]], dtype=np.float64)
    except ValueError as error:
        raise DatasetError(f"{path}: {error}") from None
    return header, table


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def read_vo(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle poses ``(T, 4, 4)`` (vehicle -> first frame) at timestamps ``(T,)`` by
    chaining ``vo.csv``'s relative poses: each row places its source frame in its
    destination frame, the previous row's source."""
    _, table = _read_csv(path)
    if table.shape[1] < 8:
        raise DatasetError(
            f"{path}: {table.shape[1]} columns, expected 8 (source, destination, x, y, z, roll, pitch, yaw)"
        )
    stamps = np.concatenate([table[:1, 1], table[:, 0]]).astype(np.int64)
    poses = [np.eye(4)]
    for row in table:
        poses.append(poses[-1] @ build_se3_transform(row[2:8]))
    return stamps, np.stack(poses)


def read_ins(path: Path, ins_to_vehicle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle poses ``(T, 4, 4)`` (vehicle -> first frame) at timestamps ``(T,)`` from
    ``ins.csv`` (northing, easting, down, roll, pitch, yaw of the INS)."""
    header, table = _read_csv(path)
    names = ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw")
    missing = [name for name in names if name not in header]
    if missing:
        raise DatasetError(f"{path}: no column {', '.join(missing)} in the header")
    columns = table[:, [header.index(name) for name in names]]
    vehicle_to_ins = np.linalg.inv(ins_to_vehicle)
    poses = np.stack([build_se3_transform(row[1:]) @ vehicle_to_ins for row in columns])
    return columns[:, 0].astype(np.int64), np.linalg.inv(poses[0]) @ poses


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses ``(Q, 4, 4)`` at ``query (Q,)``, linear in translation and slerp in rotation
    between the known ``poses (T, 4, 4)`` at ``stamps (T,)`` (queries inside their span)."""
    slerp = Slerp(stamps.astype(np.float64), Rotation.from_matrix(poses[:, :3, :3]))
    out = np.tile(np.eye(4), (len(query), 1, 1))
    out[:, :3, :3] = slerp(query.astype(np.float64)).as_matrix()
    for axis in range(3):
        out[:, axis, 3] = np.interp(query, stamps, poses[:, axis, 3])
    return out


def read_lms_scan(path: Path) -> np.ndarray:
    """One front pushbroom scan ``(N, 3)``: x, y, reflectance in the laser frame."""
    size = path.stat().st_size
    if size % 24:
        raise DatasetError(f"{path}: {size} bytes is not a multiple of 24 (3 float64 per point): truncated")
    # Point-major (x, y, R) triples, as the sdk's build_pointcloud reshapes them.
    scan = np.fromfile(path, dtype="<f8").reshape(-1, 3)
    if not np.isfinite(scan).all():
        raise DatasetError(f"{path}: NaN or infinite values")
    return scan


def demosaic(path: Path) -> np.ndarray:
    """A raw GBRG Bayer centre-camera PNG as ``(H, W, 3)`` uint8 BGR (for ``cv2.imwrite``)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise DatasetError(f"{path}: unreadable or not a single-channel Bayer image")
    # OpenCV names Bayer patterns by the second row: GBRG is its 'GR'.
    return cv2.cvtColor(raw, cv2.COLOR_BayerGR2BGR)


def is_night(folder: Path, camera_stamps: np.ndarray, threshold: float, samples: int = 5) -> bool:
    """A 'night' tag in ``tags.csv``, or the mean brightness of a few frames below ``threshold``."""
    tags = folder / "tags.csv"
    if tags.is_file() and "night" in tags.read_text().lower().replace(",", " ").split():
        return True
    if threshold <= 0:
        return False
    picks = camera_stamps[np.linspace(0, len(camera_stamps) - 1, min(samples, len(camera_stamps))).astype(int)]
    paths = [folder / "stereo" / "centre" / f"{ts}.png" for ts in picks]
    means = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED).mean() / 255.0 for p in paths if p.is_file()]
    return bool(means) and float(np.mean(means)) < threshold


def select_every(poses: np.ndarray, distance: float) -> list[int]:
    """Indices of ``poses (T, 4, 4)`` at least ``distance`` m from the previous pick."""
    picks = [0]
    for i in range(1, len(poses)):
        if np.linalg.norm(poses[i, :3, 3] - poses[picks[-1], :3, 3]) >= distance:
            picks.append(i)
    return picks


def prepare_traversal(raw: Path, out: Path, extrinsics: Path, args: argparse.Namespace) -> bool:
    """Prepare one traversal; False when it is skipped as a night drive."""
    camera_stamps = read_timestamps(raw / "stereo.timestamps")
    lidar_stamps = read_timestamps(raw / "lms_front.timestamps")
    if is_night(raw, camera_stamps, args.night_brightness):
        log.warning("%s: night traversal, skipped", raw)
        return False
    laser_to_vehicle = read_extrinsics(extrinsics / "lms_front.txt")
    camera_to_vehicle = read_extrinsics(extrinsics / "stereo.txt")
    source = args.poses
    if source == "auto":
        source = "vo" if (raw / "vo" / "vo.csv").is_file() else "ins"
    if source == "vo":
        pose_stamps, vehicle_poses = read_vo(raw / "vo" / "vo.csv")
    else:
        pose_stamps, vehicle_poses = read_ins(raw / "gps" / "ins.csv", read_extrinsics(extrinsics / "ins.txt"))

    # Keep camera frames the poses cover, after the first seconds (VO / INS settle).
    start = max(pose_stamps[0], camera_stamps[0] + int(args.skip_seconds * 1e6))
    covered = (camera_stamps >= start) & (camera_stamps <= pose_stamps[-1])
    images = raw / "stereo" / "centre"
    present = np.array([(images / f"{ts}.png").is_file() for ts in camera_stamps])
    if (covered & ~present).any():
        log.warning("%s: %d camera frames have no image, left out", images, int((covered & ~present).sum()))
    camera_stamps = camera_stamps[covered & present]
    if len(camera_stamps) == 0:
        raise DatasetError(f"{raw}: no camera frame with an image inside the span of the {source} poses")
    lidar_stamps = lidar_stamps[(lidar_stamps >= pose_stamps[0]) & (lidar_stamps <= pose_stamps[-1])]

    # Poses in RobotCar axes, sensor -> the first kept camera frame.
    camera_poses = interpolate_poses(pose_stamps, vehicle_poses, camera_stamps) @ camera_to_vehicle
    origin = np.linalg.inv(camera_poses[0])
    camera_poses = origin @ camera_poses
    lidar_poses = origin @ interpolate_poses(pose_stamps, vehicle_poses, lidar_stamps) @ laser_to_vehicle

    out.mkdir(parents=True, exist_ok=True)
    for ts in tqdm(camera_stamps, desc=f"{raw.name} images", unit="img", disable=args.quiet):
        target = out / "stereo" / "centre" / f"{ts}.jpg"
        if not target.is_file():
            _, data = cv2.imencode(".jpg", demosaic(images / f"{ts}.png"), [cv2.IMWRITE_JPEG_QUALITY, 95])
            write_atomic(target, data.tobytes())

    picks = select_every(camera_poses, args.cloud_interval)
    margin = math.ceil(0.5 * args.accumulation / args.cloud_interval)
    centres = picks[margin : len(picks) - margin]
    scans: dict[int, np.ndarray] = {}
    cloud_stamps = []
    for k, centre in enumerate(tqdm(centres, desc=f"{raw.name} clouds", unit="cloud", disable=args.quiet)):
        ts = int(camera_stamps[centre])
        target = out / "lms_front" / f"{ts}.npy"
        cloud_stamps.append(ts)
        if target.is_file():
            continue
        first = np.searchsorted(lidar_stamps, camera_stamps[picks[k]], side="left")
        last = np.searchsorted(lidar_stamps, camera_stamps[picks[k + 2 * margin]], side="right")
        for old in [s for s in scans if s < first]:
            del scans[old]
        cloud = accumulate(
            raw / "lms_front", lidar_stamps, lidar_poses, range(first, last), camera_poses[centre], scans, args.voxel
        )
        save_atomic(target, cloud)

    # The pose files last: their presence marks the traversal done.
    index = {int(ts): i for i, ts in enumerate(camera_stamps)}
    save_atomic(out / "pc_timestamps.npy", np.asarray(cloud_stamps, dtype=np.int64))
    save_atomic(out / "pc_poses.npy", camera_poses[[index[ts] for ts in cloud_stamps]].reshape(-1, 4, 4))
    save_atomic(out / "camera_timestamps.npy", camera_stamps.astype(np.int64))
    save_atomic(out / "camera_poses.npy", camera_poses)
    return True


def accumulate(
    folder: Path,
    stamps: np.ndarray,
    laser_poses: np.ndarray,
    window: range,
    camera_pose: np.ndarray,
    scans: dict[int, np.ndarray],
    voxel: float,
) -> np.ndarray:
    """Scans ``window`` of ``stamps`` (laser -> origin ``laser_poses``) merged in the
    OpenCV frame of the camera at ``camera_pose``, voxel-averaged: ``(4, N)`` float32."""
    parts = []
    previous = None
    for i in window:
        # A standing car repeats the same line: skip scans that barely moved
        # (the reference code's voxel / 16).
        if previous is not None and np.linalg.norm(laser_poses[i, :3, 3] - laser_poses[previous, :3, 3]) < voxel / 16:
            continue
        if i not in scans:
            path = folder / f"{stamps[i]}.bin"
            if not path.is_file():
                raise DatasetError(f"{path}: scan listed in lms_front.timestamps not found")
            scans[i] = read_lms_scan(path)
        scan = scans[i]
        to_camera = ROBOTCAR_TO_CV @ np.linalg.solve(camera_pose, laser_poses[i])
        xyz = np.column_stack([scan[:, 0], scan[:, 1], np.zeros(len(scan))]) @ to_camera[:3, :3].T + to_camera[:3, 3]
        parts.append(np.column_stack([xyz, scan[:, 2]]))
        previous = i
    if not parts:
        raise DatasetError(
            f"{folder}: no scans between timestamps {stamps[window.start]} and {stamps[window.stop - 1]}"
        )
    cloud = voxel_downsample(np.concatenate(parts).astype(np.float32), voxel) if voxel > 0 else np.concatenate(parts)
    return np.ascontiguousarray(cloud.T, dtype=np.float32)


def find_traversals(raw: Path) -> list[str]:
    return sorted(p.name for p in raw.iterdir() if p.is_dir() and (p / "lms_front").is_dir())


def run(args: argparse.Namespace) -> int:
    if not args.raw.is_dir():
        raise DatasetError(f"{args.raw}: raw folder not found")
    if args.cloud_interval <= 0 or args.accumulation <= 0:
        raise DatasetError("--cloud-interval and --accumulation must be positive")
    extrinsics = args.extrinsics or args.raw / "extrinsics"
    if not extrinsics.is_dir():
        raise DatasetError(f"{extrinsics}: extrinsics folder not found (give --extrinsics)")
    names = args.traversals or find_traversals(args.raw)
    if not names:
        raise DatasetError(f"{args.raw}: no traversal folders with lms_front/")
    prepared = []
    for name in names:
        folder = args.raw / name
        if not folder.is_dir():
            raise DatasetError(f"{folder}: traversal folder not found")
        out = args.out / name
        if all((out / f).is_file() for f in LAYOUT_FILES):
            log.info("%s: already prepared", out)
            prepared.append(name)
        elif prepare_traversal(folder, out, extrinsics, args):
            prepared.append(name)
    # by default the last traversal tests and the one before it validates
    # (given three or more): validation chooses checkpoints, never on the test's
    test = args.test if args.test is not None else prepared[-1:] if len(prepared) > 1 else []
    val = args.val if args.val is not None else prepared[-2:-1] if len(prepared) > 2 else []
    for option, names in (("--val", val), ("--test", test)):
        unknown = sorted(set(names) - set(prepared))
        if unknown:
            raise DatasetError(f"{option} names traversals that were not prepared: {', '.join(unknown)}")
    shared = sorted(set(val) & set(test))
    if shared:
        raise DatasetError(
            f"--val and --test share {', '.join(shared)}: validation chooses checkpoints, so keep it apart from test"
        )
    for name, names in (
        ("train", [n for n in prepared if n not in val and n not in test]),
        ("val", val),
        ("test", test),
    ):
        write_atomic(args.out / f"{name}.txt", "".join(f"{n}\n" for n in names).encode())
    if not val:
        log.warning("no validation traversal (fewer than three prepared): val.txt is empty")
    log.info(
        "%d traversals prepared in %s (%d for validation, %d for test)", len(prepared), args.out, len(val), len(test)
    )
    return 0
