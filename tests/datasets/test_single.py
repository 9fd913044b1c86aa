"""VirtualScan and SinglePair (deepi2p.datasets.single): a map's virtual scan, a map sample equal to the scan's."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepi2p.datasets import Preprocessing
from tests.datasets.helpers import write_map


def ground_and_walls(camera_axes: bool) -> np.ndarray:
    """A dense 'map' around a sensor at the origin: flat ground 1.73 m below it
    out to 80 m (1.5 M random points, as dense at 80 m as at 5 m), a wall 10 m
    ahead and a second one, wider, 20 m ahead; ``(P, 4)`` in camera axes
    (x right, y down, z forward) or lidar axes."""
    x, z = np.random.default_rng(0).uniform(-80.0, 80.0, (2, 1_500_000))
    ground = np.stack([x, np.full_like(x, 1.73), z], 1)
    u, v = (a.ravel() for a in np.meshgrid(np.arange(-4.0, 4.0, 0.05), np.arange(-2.0, 1.7, 0.05)))
    near_wall = np.stack([u, v, np.full_like(u, 10.0)], 1)
    far_wall = np.stack([3 * u, v, np.full_like(u, 20.0)], 1)
    xyz = np.vstack([ground, near_wall, far_wall])
    if not camera_axes:  # camera (x right, y down, z forward) -> lidar (x forward, y left, z up)
        xyz = np.stack([xyz[:, 2], -xyz[:, 0], -xyz[:, 1]], 1)
    return np.hstack([xyz, np.arange(len(xyz))[:, None]])  # the 4th column names each point


def test_a_virtual_scan_keeps_the_nearest_point_of_each_beam_and_azimuth():
    from deepi2p.datasets.single import VirtualScan

    scan = VirtualScan.uniform(64, 2.0, -24.8)  # evenly spaced beams: each bin's edges are known below
    cloud = ground_and_walls(camera_axes=True)
    # every point's bin, range and distance along the ground, by hand
    spacing = 26.8 / 63
    all_horizontal = np.hypot(cloud[:, 0], cloud[:, 2])
    all_row = np.rint((2.0 - np.degrees(np.arctan2(-cloud[:, 1], all_horizontal))) / spacing)
    all_column = np.floor((np.arctan2(cloud[:, 0], cloud[:, 2]) + np.pi) * 1024 / (2 * np.pi))
    all_range = np.linalg.norm(cloud[:, :3], axis=1)
    chosen = scan.select(cloud[:, :3])
    kept, horizontal, row, column = cloud[chosen], all_horizontal[chosen], all_row[chosen], all_column[chosen]
    x, y, z = kept[:, 0], kept[:, 1], kept[:, 2]
    # one point per (beam, azimuth) bin, none above the top beam or below the bottom one
    assert len(np.unique(row * 1024 + column)) == len(kept)
    assert row.min() >= 0 and row.max() <= 63
    # the near wall hides the far wall behind it: no far-wall point in the near wall's angles
    far = np.isclose(z, 20.0) & (np.abs(x) < 7.5)
    assert far.sum() == 0 and (np.isclose(z, 20.0) & (np.abs(x) > 8.5)).sum() > 0
    # far ground points lie on rings, one per beam (there 10-20% of the range apart), not spread
    # over the ground: a bin's nearest ground point is at its lower edge, h / tan(-(elevation - spacing / 2))
    ring = 1.73 / np.tan(np.radians(-(2.0 - (row + 0.5) * spacing)))
    far_ground = np.isclose(y, 1.73) & (ring > 40)
    assert far_ground.sum() > 1000
    np.testing.assert_allclose(horizontal[far_ground], ring[far_ground], rtol=0.02)
    assert np.median(horizontal[horizontal < 80]) < 12 < 40 < np.median(all_horizontal[all_horizontal < 80])
    # each kept point is the nearest of the cloud's points in its bin (checked against a slower count)
    crowded = 0
    for k in np.random.default_rng(0).choice(len(kept), 100, replace=False):
        same = (all_row == row[k]) & (all_column == column[k])
        crowded += same.sum() > 1
        assert all_range[chosen[k]] == pytest.approx(all_range[same].min(), rel=1e-12)
    assert crowded > 50  # most of those bins held several points
    with pytest.raises(ValueError, match="beams >= 2"):
        VirtualScan.uniform(1, 2.0, -24.8)
    with pytest.raises(ValueError, match="distinct finite beam elevations"):
        VirtualScan((1.0, 1.0))


def test_the_default_virtual_scan_is_the_hdl64e_of_kitti(kitti_sample):
    from deepi2p.datasets.kitti_io import read_velodyne
    from deepi2p.datasets.single import LIDAR_TO_CAMERA_AXES, VirtualScan

    scan = VirtualScan()
    beams = np.sort(scan.elevations)[::-1]
    assert len(beams) == 64 and beams[0] == 2.0 and beams[-1] == -24.8
    np.testing.assert_allclose(np.diff(beams)[:31], -10.33 / 31)  # the upper block's third of a degree
    # a real HDL-64E scan scanned again from its own origin keeps its spread of ranges (KITTI's ~2000
    # columns become 1024); evenly spaced rows over the same span would merge the upper block's beams
    # and lose the far points they see (its 90th percentile of range: 30.1 m -> 24.2 m for frame 4)
    for frame in (2, 4, 6):
        points = read_velodyne(kitti_sample / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin")[:, :3].astype(
            np.float64
        )
        horizontal = np.hypot(points[:, 0], points[:, 1])
        for pattern, tolerance in ((scan, 0.12), (VirtualScan.uniform(64, 2.0, -24.8), None)):
            kept = horizontal[pattern.select(points @ LIDAR_TO_CAMERA_AXES.T)]
            ratio = np.percentile(kept, 90) / np.percentile(horizontal, 90)
            assert 0.35 * len(points) < len(kept) < 0.5 * len(points)
            if tolerance is not None:
                assert abs(ratio - 1) < tolerance and abs(np.median(kept) / np.median(horizontal) - 1) < 0.05
            else:
                assert ratio < 0.9


def test_a_map_sample_takes_the_virtual_scan_in_either_cloud_axes(kitti_sample, tmp_path):
    from deepi2p.datasets.single import SinglePair, VirtualScan

    K = np.array([[100.0, 0, 128], [0, 100.0, 32], [0, 0, 1]])
    image = kitti_sample / "sequences" / "00" / "image_2" / "000000.png"
    settings = dict(
        preprocessing=Preprocessing(
            num_points=2048, image_size=(64, 256), image_scale=0.25, num_nodes1=16, num_nodes2=8, max_range=60.0
        )
    )
    near = np.array([1000.0, 2000.0, 30.0])  # the sensor in a map's frame (lidar axes: z up)
    kept = {}
    for axes in ("camera", "lidar"):
        cloud = ground_and_walls(camera_axes=axes == "camera")
        shift = near if axes == "lidar" else near[[1, 2, 0]] * [1, -1, 1]
        cloud[:, :3] += shift
        pair = SinglePair(
            image, tmp_path / "map.npy", K, axes, near=shift, cloud=cloud, virtual_scan=VirtualScan(), **settings
        )
        kept[axes] = np.sort(pair.local_cloud()[:, 3])
        assert len(pair.local_cloud()) < pair.cropped_points / 20
        plain = SinglePair(image, tmp_path / "map.npy", K, axes, near=shift, cloud=cloud, **settings)
        assert len(plain.local_cloud()) == pair.cropped_points
    # the same points (named by the 4th column) whichever axes the map is stored in
    np.testing.assert_array_equal(kept["camera"], kept["lidar"])


def test_a_map_sample_is_the_scan_sample_and_poses_map_back(kitti_sample, tmp_path):
    from deepi2p.datasets.kitti_io import read_calib
    from deepi2p.datasets.single import SinglePair

    sequence = kitti_sample / "sequences" / "00"
    K = read_calib(sequence / "calib.txt")["P2"][:, :3]
    M = write_map(kitti_sample, tmp_path / "map.npy", -75.0)
    settings = dict(
        preprocessing=Preprocessing(
            num_points=2048, image_size=(64, 256), image_scale=0.25, num_nodes1=16, num_nodes2=8
        )
    )
    image = sequence / "image_2" / "000000.png"
    from_scan = SinglePair(image, sequence / "velodyne" / "000000.bin", K, **settings)
    from_map = SinglePair(image, tmp_path / "map.npy", K, near=M[:3, 3], heading=-75.0, **settings)
    assert from_map.cloud.dtype == np.float64  # the .npy's doubles are kept
    a, b = from_scan[0], from_map[0]
    # the same points reach the model (float64 centring: no metres lost to float32 at 5e6 m)
    torch.testing.assert_close(b["points"], a["points"], atol=1e-4, rtol=0)
    torch.testing.assert_close(b["features"], a["features"])
    # a pose G solved on the sample is G @ to_sample in either file's frame: in
    # the map's it is the scan's moved by M (for every G)
    np.testing.assert_allclose(from_map.to_sample @ M, from_scan.to_sample, atol=1e-6)
    G = np.eye(4)
    G[:3, 3] = [0.5, 0.0, -2.0]
    point = np.array([3.0, -1.0, 1.5, 1.0])  # in the scan's frame
    np.testing.assert_allclose(G @ from_map.to_sample @ (M @ point), G @ from_scan.to_sample @ point, atol=1e-6)
    # points beyond max_range of --near are not used
    assert len(from_map.local_cloud()) == len(from_scan.local_cloud())
    with pytest.raises(ValueError, match="near must be 3 finite numbers"):
        SinglePair(image, tmp_path / "map.npy", K, near=[1.0, np.nan, 0.0], **settings)
