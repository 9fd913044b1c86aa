"""One user-supplied image / point-cloud pair, for ``deepi2p register``.

The cloud is read from ``.bin`` (KITTI float32 x, y, z, reflectance), ``.npy``
(``(P, 3)`` or ``(P, 4)``) or ASCII / binary little-endian ``.ply`` (x, y, z and
an optional intensity property), rotated into camera axes (the 2D solvers
search yaw about the camera's vertical axis, so 'up' must be -y) and processed
like a test sample of the training data: same crop, scale, point count, nodes.

A scan of the car's own lidar has the camera near its origin. A larger cloud
(a lidar map) is re-centred on an approximate camera position, ``near``, and
turned by an approximate ``heading``, so that the camera sits where training
put it: at the origin, looking along the cloud's forward axis. A model trained
on single scans also needs the map's points spread like a scan's (dense near
the sensor, thinning with range; a map crop is as dense at 80 m as at 5 m):
:class:`VirtualScan` keeps, of each beam-and-azimuth bin of a lidar at
``near``, the map's nearest point.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import DatasetError, SettingError
from ..files import read_image
from ..geometry import rotation_about_y
from .kitti_io import read_velodyne
from .sample import PairDataset, RawPair
from .settings import KITTI_PREPROCESSING, NO_AUGMENTATION, Preprocessing

# Lidar axes (x forward, y left, z up) -> camera axes (x right, y down, z forward).
LIDAR_TO_CAMERA_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def hdl64e_elevations() -> tuple[float, ...]:
    """A Velodyne HDL-64E's 64 beam elevations in degrees (KITTI's lidar; the
    synthetic world's is the same): 32 from +2 to -8.33, 32 from -8.83 to -24.8."""
    from ..synth.sensors import beam_elevations

    return tuple(float(e) for e in np.round(np.degrees(beam_elevations(64)), 9))


@dataclass(frozen=True)
class VirtualScan:
    """A lidar's pattern, to re-sample a map as that lidar would scan it:
    its beams' ``elevations`` (degrees above the horizon; default a Velodyne
    HDL-64E's, :func:`hdl64e_elevations`) and ``columns`` azimuth bins over
    360 degrees. :meth:`uniform` makes evenly spaced beams."""

    elevations: tuple[float, ...] = field(default_factory=hdl64e_elevations)
    columns: int = 1024

    def __post_init__(self) -> None:
        beams = np.asarray(self.elevations, dtype=np.float64)
        if (
            beams.ndim != 1
            or len(np.unique(beams)) != len(beams)
            or len(beams) < 2
            or not np.isfinite(beams).all()
            or self.columns < 1
        ):
            raise SettingError(
                f"a virtual scan needs two or more distinct finite beam elevations and columns >= 1, "
                f"not {len(beams)} beams ({beams.min(initial=np.inf):g}..{beams.max(initial=-np.inf):g} deg) "
                f"and {self.columns} columns",
                self,
            )

    @classmethod
    def uniform(cls, beams: int, top: float, bottom: float, columns: int = 1024) -> VirtualScan:
        """``beams`` evenly from ``top`` to ``bottom`` degrees."""
        if beams < 2 or not top > bottom:
            raise SettingError(
                f"a virtual scan needs beams >= 2 and top > bottom, not {beams} beams from {top:g} to {bottom:g} deg"
            )
        return cls(tuple(float(e) for e in np.linspace(top, bottom, beams)), columns)

    def __str__(self) -> str:
        return (
            f"{len(self.elevations)} beams {max(self.elevations):+g}..{min(self.elevations):+g} deg, "
            f"{self.columns} columns"
        )

    def select(self, points: np.ndarray) -> np.ndarray:
        """Indices of the rows of ``points (P, 3+)`` (camera axes: x right,
        y down, z forward; the sensor at the origin) a scan keeps: each point
        goes to its nearest beam (none beyond half a spacing above the top
        beam or below the bottom one) and azimuth column, and each such bin
        keeps its nearest point. Sorted."""
        x, y, z = (np.asarray(points[:, i], dtype=np.float64) for i in range(3))
        horizontal = np.hypot(x, z)
        beams = np.sort(np.asarray(self.elevations, dtype=np.float64))  # ascending
        edges = np.concatenate(
            [[1.5 * beams[0] - 0.5 * beams[1]], (beams[:-1] + beams[1:]) / 2, [1.5 * beams[-1] - 0.5 * beams[-2]]]
        )
        # the elevation's tangent against the edges' (tan is monotonic within +-90 deg): no arctan per point
        with np.errstate(divide="ignore", invalid="ignore"):
            row = np.searchsorted(np.tan(np.radians(edges)), -y / horizontal, side="right") - 1
        candidates = np.flatnonzero((row >= 0) & (row < len(beams)))
        if len(candidates) == 0:
            return candidates
        x, y, z, horizontal = x[candidates], y[candidates], z[candidates], horizontal[candidates]
        column = np.floor((np.arctan2(x, z) + np.pi) * (self.columns / (2 * np.pi))).astype(np.int64) % self.columns
        bins = row[candidates] * self.columns + column
        distance = np.hypot(horizontal, y)
        # by bin, then by distance within it: one argsort of bin + distance / (max + 1)
        # (distance in [0, 1) of a bin; 8x faster than np.lexsort on 370k points)
        order = np.argsort(bins + distance / (distance.max() + 1.0))
        first = np.ones(len(order), dtype=bool)
        first[1:] = bins[order[1:]] != bins[order[:-1]]
        return np.sort(candidates[order[first]])


def read_points(path: str | Path) -> np.ndarray:
    """A point cloud file as ``(P, 4)``: x, y, z, intensity (0 when absent);
    float64 where the file stores doubles (a map in UTM coordinates keeps its
    centimetres), otherwise float32."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: point cloud file not found")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return read_velodyne(path)
    if suffix == ".npy":
        try:
            cloud = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as error:
            raise DatasetError(f"{path}: not a readable .npy array ({error})") from None
    elif suffix == ".ply":
        try:
            cloud = _read_ply(path)
        except (ValueError, IndexError, UnicodeDecodeError) as error:
            # malformed header numbers, a header cut short, non-ASCII bytes
            raise DatasetError(f"{path}: malformed PLY ({type(error).__name__}: {error})") from None
    else:
        raise DatasetError(f"{path}: unknown point cloud format {suffix!r} (use .bin, .npy or .ply)")
    if cloud.ndim != 2 or cloud.shape[1] not in (3, 4):
        raise DatasetError(f"{path}: array of shape {cloud.shape}, expected (P, 3) or (P, 4)")
    cloud = cloud.astype(np.float64 if cloud.dtype == np.float64 else np.float32)
    if cloud.shape[1] == 3:
        cloud = np.hstack([cloud, np.zeros((len(cloud), 1), cloud.dtype)])
    if len(cloud) == 0:
        raise DatasetError(f"{path}: no points")
    if not np.isfinite(cloud).all():
        raise DatasetError(f"{path}: NaN or infinite coordinates")
    return cloud


_PLY_TYPES = {
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
    "uchar": "u1",
    "uint8": "u1",
    "char": "i1",
    "int8": "i1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
}


def _read_ply(path: Path) -> np.ndarray:
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise DatasetError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    header = data[:end].decode("ascii", "replace").splitlines()
    body = data[data.index(b"\n", end) + 1 :]
    fmt, count, names, types, in_vertex = None, 0, [], [], False
    for line in header:
        words = line.split()
        if words[:1] == ["format"]:
            fmt = words[1]
        elif words[:2] == ["element", "vertex"]:
            count, in_vertex = int(words[2]), True
        elif words[:1] == ["element"]:
            in_vertex = False
        elif words[:1] == ["property"] and in_vertex:
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                raise DatasetError(f"{path}: unsupported vertex property {' '.join(words[1:])!r}")
            types.append(_PLY_TYPES[words[1]])
            names.append(words[2])
    if not {"x", "y", "z"} <= set(names):
        raise DatasetError(f"{path}: vertices have no x, y, z properties (found {names})")
    if fmt == "ascii":
        rows = np.loadtxt(body.decode("ascii").splitlines()[:count], ndmin=2)
        table = {name: rows[:, i] for i, name in enumerate(names)}
    elif fmt == "binary_little_endian":
        dtype = np.dtype([(name, "<" + t) for name, t in zip(names, types)])
        if len(body) < dtype.itemsize * count:
            raise DatasetError(
                f"{path}: truncated ({len(body)} bytes of vertex data, expected {dtype.itemsize * count})"
            )
        table = np.frombuffer(body, dtype=dtype, count=count)
    else:
        raise DatasetError(f"{path}: PLY format {fmt!r} not supported (ascii or binary_little_endian)")
    intensity_name = next((n for n in ("intensity", "reflectance", "scalar_intensity") if n in names), None)
    columns = [table["x"], table["y"], table["z"], table[intensity_name] if intensity_name else np.zeros(count)]
    # doubles (or text) stay float64: a map's large coordinates keep their precision
    double = fmt == "ascii" or any(types[names.index(axis)] == "f8" for axis in "xyz")
    return np.stack([np.asarray(c, dtype=np.float64 if double else np.float32) for c in columns], 1)


class SinglePair(PairDataset):
    """One image and one cloud, processed like a test sample.

    ``cloud_axes`` says how the cloud is oriented: ``lidar`` (x forward, y left,
    z up: KITTI's velodyne and most lidars) or ``camera`` (x right, y down,
    z forward). ``near (3,)``: the camera's approximate position in the cloud's
    frame (metres; default its origin); ``heading``: the approximate direction
    of its optical axis, degrees counter-clockwise seen from above from the
    cloud's forward axis (x for lidar axes, z for camera axes).
    ``preprocessing``: as the model was trained with; only points within its
    ``max_range`` of ``near`` (horizontally) are used.

    :attr:`to_sample` ``(4, 4)`` is the rigid transform from the file's cloud to
    the sample's (camera axes, ``near`` at the origin, turned by ``heading``),
    so a pose solved for the sample, ``G``, is ``G @ to_sample`` for the file's
    cloud. ``G_gt`` of the sample is meaningless (the pose is what is sought).
    ``cloud``: the points of ``points_path`` already read with :func:`read_points`.
    ``virtual_scan``: re-sample the points within ``max_range`` as this lidar
    pattern sees them from ``near`` (:class:`VirtualScan`; None: as they are).
    """

    def __init__(
        self,
        image_path: str | Path,
        points_path: str | Path,
        K: np.ndarray,
        cloud_axes: str = "lidar",
        preprocessing: Preprocessing = KITTI_PREPROCESSING,
        near: tuple[float, float, float] | None = None,
        heading: float = 0.0,
        cloud: np.ndarray | None = None,
        virtual_scan: VirtualScan | None = None,
    ) -> None:
        super().__init__("test", preprocessing, NO_AUGMENTATION, 0, "raise")
        if cloud_axes not in ("lidar", "camera"):
            raise SettingError(f"cloud_axes must be 'lidar' or 'camera', not {cloud_axes!r}", self)
        near = np.zeros(3) if near is None else np.asarray(near, dtype=np.float64)
        if near.shape != (3,) or not np.isfinite(near).all() or not np.isfinite(heading):
            raise SettingError(
                f"near must be 3 finite numbers (x y z, metres) and heading a finite angle, not {near} / {heading}",
                self,
            )
        self.image_path = Path(image_path)
        self.points_path = Path(points_path)
        self.K = np.asarray(K, dtype=np.float64)
        axes = LIDAR_TO_CAMERA_AXES if cloud_axes == "lidar" else np.eye(3)
        # the cloud's horizontal axes (lidar x, y; camera x, z)
        self._horizontal = [0, 1] if cloud_axes == "lidar" else [0, 2]
        # about camera y: turns the optical axis (-sin, 0, cos), in camera axes, onto +z
        turn = rotation_about_y(torch.tensor(np.deg2rad(heading), dtype=torch.float64)).numpy()
        self.near = near
        # the sample's points are the file's minus `near` (in float64), turned:
        # `rotation`; from the file's frame, `to_sample` = rotation @ shift
        self.rotation = np.eye(4)
        self.rotation[:3, :3] = turn @ axes
        self.to_sample = self.rotation.copy()
        self.to_sample[:3, 3] = -self.rotation[:3, :3] @ near
        # `cloud`: the file's points already read (read_points), e.g. one map for many images
        self.cloud = read_points(self.points_path) if cloud is None else cloud
        self.virtual_scan = virtual_scan
        self.cropped_points = 0  # points within max_range of near, before a virtual scan
        self._local = None
        self.image = read_image(self.image_path)

    def __len__(self) -> int:
        return 1

    def local_cloud(self) -> np.ndarray:
        """``(P', 4)`` float32: the file's points within ``max_range`` of ``near``
        along both horizontal axes (a superset of those the range filter keeps),
        minus ``near`` (still in the file's axes; :attr:`rotation` turns them
        into the sample's frame), only those of the virtual scan when one is
        given. Computed once: the sample and the figure share it."""
        if self._local is None:
            keep = (
                np.abs(self.cloud[:, self._horizontal] - self.near[self._horizontal]) <= self.preprocessing.max_range
            ).all(1)
            local = self.cloud[keep]
            local[:, :3] -= self.near
            self.cropped_points = len(local)
            if self.virtual_scan is not None:
                # the bins are taken in camera axes; the heading turns about the vertical and does not matter
                local = local[self.virtual_scan.select(local[:, :3] @ self.rotation[:3, :3].T)]
            self._local = local.astype(np.float32)
        return self._local

    def _read(self, index: int, rng: np.random.Generator) -> RawPair:
        return RawPair(
            image=self.image,
            image_path=self.image_path,
            K=self.K,
            cloud=self.local_cloud(),
            cloud_path=self.points_path,
            G_pc_cam=np.eye(4),
            sequence=self.image_path.stem,
            image_frame=0,
            cloud_frame=0,
            cloud_to_camera=self.rotation,
        )
