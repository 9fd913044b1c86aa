"""deepi2p.geometry.camera: projection, frustum and grid labels, intrinsics after crops and scaling."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from deepi2p.datasets.kitti_io import camera_from_calib, read_calib, read_velodyne
from deepi2p.geometry import (
    crop_intrinsics,
    frustum_labels,
    grid_cell_centres,
    grid_labels,
    invert,
    make_pose,
    project_points_masked,
    random_se3,
    random_yaw_pose,
    scale_intrinsics,
    transform_points,
)

K = torch.tensor([[100.0, 0.0, 64.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_projection_known_values():
    points = torch.tensor([[1.0, -0.5, 2.0], [0.0, 0.0, 10.0], [0.0, 0.0, -2.0]])
    uv, front = project_points_masked(points, K)
    assert torch.allclose(uv[0], torch.tensor([64 + 100 * 0.5, 32 - 100 * 0.25]))
    assert torch.allclose(uv[1], torch.tensor([64.0, 32.0]))
    assert front.tolist() == [True, True, False]


def test_point_behind_camera_is_never_inside():
    # kornia alone would put this point at the principal point.
    G = torch.eye(4)
    labels = frustum_labels(torch.tensor([[[0.0, 0.0, -2.0]]]), G[None], K[None], (64, 128))
    assert not labels.any()


def test_frustum_and_grid_labels_of_hand_placed_points():
    H, W = 64, 128
    points = torch.tensor(
        [
            [0.0, 0.0, 1.0],  # principal point (64, 32): cell (2, 1) -> 2 + 1 * 4 = 6
            [-0.63, -0.31, 1.0],  # (1, 1): cell 0
            [0.63, 0.31, 1.0],  # (127, 63): last cell 3 + 1 * 4 = 7
            [0.65, 0.0, 1.0],  # u = 129: right of the image
            [0.0, 0.0, 0.05],  # in front but closer than z_min
        ]
    )
    G = make_pose(torch.eye(3), torch.zeros(3))
    frustum = frustum_labels(points, G, K, (H, W))
    grid = grid_labels(points, G, K, (H, W))
    assert frustum.tolist() == [True, True, True, False, False]
    assert grid.tolist() == [6, 0, 7, -1, -1]
    assert torch.allclose(
        grid_cell_centres(torch.tensor([6, 0]), (H, W)).double(), torch.tensor([[80.0, 48.0], [16.0, 16.0]])
    )


def test_grid_labels_reject_size_not_multiple_of_cell():
    with pytest.raises(ValueError, match="multiple of the grid cell"):
        grid_labels(torch.zeros(1, 3), torch.eye(4), K, (50, 128))


def test_intrinsics_follow_crop_and_resize():
    points = torch.tensor([[0.3, -0.2, 2.0], [-1.0, 0.4, 5.0]])
    uv, _ = project_points_masked(points, K)
    uv_crop, _ = project_points_masked(points, crop_intrinsics(K, top=10, left=20))
    assert torch.allclose(uv_crop, uv - torch.tensor([20.0, 10.0]))
    uv_half, _ = project_points_masked(points, scale_intrinsics(K, 0.5))
    assert torch.allclose(uv_half, (uv + 0.5) * 0.5 - 0.5)


def test_scale_intrinsics_scales_skew_and_each_axis_by_its_own_factor():
    K_skew = torch.tensor([[100.0, 3.0, 64.0], [0.0, 80.0, 32.0], [0.0, 0.0, 1.0]])
    scaled = scale_intrinsics(K_skew, 0.5, 0.25)
    expected = torch.tensor([[50.0, 1.5, 64.5 * 0.5 - 0.5], [0.0, 20.0, 32.5 * 0.25 - 0.5], [0.0, 0.0, 1.0]])
    assert torch.allclose(scaled, expected)
    assert torch.allclose(scale_intrinsics(K_skew, 0.5), scale_intrinsics(K_skew, 0.5, 0.5))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_labels_invariant_when_points_and_pose_move_together(seed):
    g = torch.Generator().manual_seed(seed)
    points = (torch.rand(1, 500, 3, generator=g) - 0.5) * 40
    G = random_yaw_pose(1, generator=g, dtype=torch.float64)
    G_move = random_se3(1, generator=g, dtype=torch.float64)
    image = (64, 128)
    before = frustum_labels(points, G, K[None], image)
    after = frustum_labels(transform_points(G_move, points), G @ invert(G_move), K[None], image)
    # a point exactly on a border may flip by rounding; there are none in practice
    assert (before == after).float().mean() > 0.998
    assert torch.equal(
        grid_labels(points, G, K[None], image)[before == after],
        grid_labels(transform_points(G_move, points), G @ invert(G_move), K[None], image)[before == after],
    )


def test_real_kitti_scans_project_like_kitti(kitti_sample):
    sequence = kitti_sample / "sequences" / "00"
    K2, T_velo_cam2 = camera_from_calib(read_calib(sequence / "calib.txt"))
    import cv2

    for scan_path in sorted((sequence / "velodyne").glob("*.bin")):
        scan = torch.from_numpy(read_velodyne(scan_path)[:, :3]).double()
        H, W = cv2.imread(str(sequence / "image_2" / f"{scan_path.stem}.png")).shape[:2]
        G = torch.from_numpy(T_velo_cam2)
        inside = frustum_labels(scan, G, torch.from_numpy(K2), (H, W))
        fraction = inside.double().mean().item()
        assert 0.10 <= fraction <= 0.25, f"{scan_path.name}: {fraction:.1%} inside image_2"
        z = transform_points(G, scan)[inside][:, 2]
        assert (z > 0).all()
        # the same projection written as P2 @ Tr @ X agrees with K and the pose
        calib = read_calib(sequence / "calib.txt")
        X = np.hstack([scan.numpy(), np.ones((len(scan), 1))])
        Tr = np.vstack([calib["Tr"], [0, 0, 0, 1]])
        p = (calib["P2"] @ Tr @ X.T).T
        uv_p = p[:, :2] / p[:, 2:3]
        uv, _ = project_points_masked(transform_points(G, scan), torch.from_numpy(K2))
        assert np.allclose(uv.numpy()[inside.numpy()], uv_p[inside.numpy()], atol=1e-6)
