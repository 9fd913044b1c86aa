"""The sensor rig: KITTI-like colour cameras (image_2, image_3) and an HDL-64E-like
spinning lidar, their calibration and ray grids, and the windows of those
grids that a primitive's bounds can reach (for :func:`raycast.cast`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# KITTI raw 2011_09_26 calibration, as its Odometry calib.txt writes it, for
# 1241 x 376 images: the rectified intrinsics, the 4th columns of P1..P3 (the
# baselines of cameras 1..3 to camera 0, times K) and Tr (velodyne -> cam 0).
KITTI_SIZE = (1241, 376)
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
KITTI_P_OFFSETS = np.array(
    [[0.0, 0.0, 0.0], [-387.5744, 0.0, 0.0], [44.85728, 0.2163791, 0.002745884], [-339.5242, 2.199936, 0.002729905]]
)
KITTI_TR = np.array(
    [
        [2.347736981471e-04, -9.999441545438e-01, -1.056347781105e-02, -2.796816941295e-03],
        [1.044940741659e-02, 1.056535364138e-02, -9.998895741176e-01, -7.510879138296e-02],
        [9.999453885620e-01, 1.243653783865e-04, 1.045130299567e-02, -2.721327964059e-01],
    ]
)
# HDL-64E: an upper block of lasers from +2 to -8.33 deg and a lower, sparser one down to -24.8 deg.
UPPER_BLOCK, LOWER_BLOCK = (2.0, -8.33), (-8.83, -24.8)
# Near plane (metres) that boxes are clipped to before their pixel window is computed.
_NEAR = 0.05


@dataclass(frozen=True)
class Calibration:
    """``P (4, 3, 4)``: projection matrices of cameras 0..3 (rectified frame of
    camera 0 to pixels); ``Tr (3, 4)``: velodyne -> rectified camera 0."""

    P: np.ndarray
    Tr: np.ndarray

    @property
    def K(self) -> np.ndarray:
        """Intrinsics ``(3, 3)`` of camera 2 (all four share them)."""
        return self.P[2, :, :3]

    def cam_from_velo(self, camera: int = 2) -> np.ndarray:
        """``(4, 4)``: velodyne frame -> camera ``camera``'s frame, ``[I | inv(K) P_c[:, 3]] @ Tr``."""
        T = np.eye(4)
        T[:3, 3] = np.linalg.solve(self.K, self.P[camera, :, 3])
        return T @ np.vstack([self.Tr, [0.0, 0.0, 0.0, 1.0]])


def kitti_calibration(width: int, height: int) -> Calibration:
    """KITTI's calibration for a ``width x height`` image: the focal length
    scales with the width (the horizontal field of view stays KITTI's), the
    principal point keeps its relative position, and the baselines in metres
    are KITTI's."""
    scale = np.diag([width / KITTI_SIZE[0], width / KITTI_SIZE[0], 1.0])
    K = scale @ KITTI_K
    K[1, 2] = KITTI_K[1, 2] * height / KITTI_SIZE[1]
    baselines = np.linalg.solve(KITTI_K, KITTI_P_OFFSETS.T).T
    P = np.stack([np.column_stack([K, K @ b]) for b in baselines])
    return Calibration(P, KITTI_TR.copy())


def beam_elevations(beams: int) -> np.ndarray:
    """Elevation angles ``(beams,)`` in radians, descending (row 0 looks highest)."""
    upper = beams // 2
    return np.radians(np.concatenate([np.linspace(*UPPER_BLOCK, upper), np.linspace(*LOWER_BLOCK, beams - upper)]))


def column_azimuths(columns: int, phase: float) -> np.ndarray:
    """Azimuths ``(columns,)`` in radians of a clockwise sweep starting behind the
    vehicle; ``phase`` in [0, 1) shifts the firing instants by part of a column."""
    return np.pi - (np.arange(columns) + 0.5 + phase) * (2 * np.pi / columns)


def lidar_directions(elevation: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """Unit rays ``(3, beams, columns)`` float32 in the velodyne frame (x forward, y left, z up)."""
    ce, se = np.cos(elevation)[:, None], np.sin(elevation)[:, None]
    ca, sa = np.cos(azimuth)[None], np.sin(azimuth)[None]
    return np.stack([ce * ca, ce * sa, np.broadcast_to(se, (len(elevation), len(azimuth)))]).astype(np.float32)


def camera_directions(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit rays ``(3, height, width)`` float32 in the camera frame through the
    pixel centres, which sit at integer ``(u, v)`` (the OpenCV convention)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).reshape(3, -1)).reshape(3, height, width)
    return (rays / np.linalg.norm(rays, axis=0)).astype(np.float32)


def _corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The 8 corners ``(n, 8, 3)`` of boxes ``lo, hi (n, 3)``; corner ``k`` takes
    hi on axis ``a`` when bit ``a`` of k is set."""
    bits = (np.arange(8)[:, None] >> np.arange(3)) & 1
    return np.where(bits[None].astype(bool), hi[:, None], lo[:, None])


def lidar_windows(
    lo: np.ndarray, hi: np.ndarray, T_world_velo: np.ndarray, elevation: np.ndarray, phase: float, columns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Beam x column windows of the boxes ``lo, hi (n, 3)`` (world).

    Returns ``rects (m, 4)`` int (row0, row1, col0, col1, half-open) and
    ``which (m,)``, the box each window belongs to: a box seen across the
    sweep's start gets two windows, boxes no ray can reach get none.
    """
    R, origin = T_world_velo[:3, :3], T_world_velo[:3, 3]
    # Elevation bounds in the world frame: the top is seen steepest from the
    # footprint's nearest point when above the sensor, from its farthest when below.
    gap = np.maximum(np.maximum(lo[:, :2] - origin[:2], origin[:2] - hi[:, :2]), 0.0)
    d_min = np.hypot(gap[:, 0], gap[:, 1])
    far = np.maximum(np.abs(lo[:, :2] - origin[:2]), np.abs(hi[:, :2] - origin[:2]))
    d_max = np.hypot(far[:, 0], far[:, 1])
    top, bottom = hi[:, 2] - origin[2], lo[:, 2] - origin[2]
    up = np.arctan2(top, np.where(top > 0, d_min, d_max))
    down = np.arctan2(bottom, np.where(bottom < 0, d_min, d_max))
    # The vehicle's roll and pitch tilt the beams by at most this much against the world.
    tilt = np.arccos(np.clip(R[2, 2], -1.0, 1.0)) + 1e-4
    row0 = np.searchsorted(-elevation, -(up + tilt), side="left")
    row1 = np.searchsorted(-elevation, -(down - tilt), side="right")
    # Azimuth bounds in the velodyne frame: a convex solid off the z axis spans the azimuths of its corners.
    corners = (_corners(lo, hi) - origin) @ R
    centre_azimuth = np.arctan2(corners[..., 1].mean(1), corners[..., 0].mean(1))
    relative = np.angle(np.exp(1j * (np.arctan2(corners[..., 1], corners[..., 0]) - centre_azimuth[:, None])))
    step = 2 * np.pi / columns
    first = np.ceil((np.pi - (centre_azimuth + relative.max(1) + 1e-4)) / step - 0.5 - phase).astype(np.int64)
    last = np.floor((np.pi - (centre_azimuth + relative.min(1) - 1e-4)) / step - 0.5 - phase).astype(np.int64) + 1
    around = (d_min < 0.5) | (last - first >= columns)
    first, last = np.where(around, 0, first), np.where(around, columns, last)
    shift = np.floor_divide(first, columns) * columns
    first, last = first - shift, last - shift
    rects = np.concatenate(
        [
            np.stack([row0, row1, first, np.minimum(last, columns)], 1),
            np.stack([row0, row1, np.zeros_like(first), last - columns], 1),
        ]
    )
    which = np.concatenate([np.arange(len(lo)), np.arange(len(lo))])
    keep = (rects[:, 0] < rects[:, 1]) & (rects[:, 2] < rects[:, 3])
    return rects[keep], which[keep]


_EDGES = np.array([(a, a | 1 << axis) for a in range(8) for axis in range(3) if not a >> axis & 1])


def camera_windows(
    lo: np.ndarray, hi: np.ndarray, T_cam_world: np.ndarray, K: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel windows of the boxes ``lo, hi (n, 3)`` (world) for a camera at
    ``T_cam_world (4, 4)``; same outputs as :func:`lidar_windows`.

    The window bounds the projection of the box clipped to the half space in
    front of the camera: its corners there plus the points where its edges
    cross the near plane.
    """
    corners = _corners(lo, hi) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    a, b = corners[:, _EDGES[:, 0]], corners[:, _EDGES[:, 1]]
    za, zb = a[..., 2:], b[..., 2:]
    crosses = (za - _NEAR) * (zb - _NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        cut = a + (b - a) * np.where(crosses, (_NEAR - za) / (zb - za), 0.0)
    points = np.concatenate([corners, cut], 1)
    valid = np.concatenate([corners[..., 2] >= _NEAR, crosses[..., 0]], 1)
    z = np.where(valid, points[..., 2], 1.0)
    u = np.where(valid, K[0, 0] * points[..., 0] / z + K[0, 2], np.nan)
    v = np.where(valid, K[1, 1] * points[..., 1] / z + K[1, 2], np.nan)
    seen = valid.any(1)
    which = np.flatnonzero(seen)
    u, v = u[seen], v[seen]
    # One pixel of margin against rounding; pixel j's ray passes through u = j.
    rects = np.stack(
        [
            np.ceil(np.nanmin(v, 1)) - 1,
            np.floor(np.nanmax(v, 1)) + 2,
            np.ceil(np.nanmin(u, 1)) - 1,
            np.floor(np.nanmax(u, 1)) + 2,
        ],
        1,
    )
    rects = np.clip(rects, 0, [height, height, width, width]).astype(np.int64)
    keep = (rects[:, 0] < rects[:, 1]) & (rects[:, 2] < rects[:, 3])
    return rects[keep], which[keep]
