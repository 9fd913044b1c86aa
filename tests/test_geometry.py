import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from deepi2p.datasets.kitti_io import camera_from_calib, read_calib, read_velodyne
from deepi2p.geometry import (
    RegistrationMetrics,
    crop_intrinsics,
    frustum_labels,
    grid_cell_centres,
    grid_labels,
    invert,
    make_pose,
    project_points_masked,
    random_se3,
    random_yaw_pose,
    registration_errors,
    rotation_about_y,
    scale_intrinsics,
    se3_exp,
    se3_log,
    transform_points,
)

K = torch.tensor([[100.0, 0.0, 64.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


@pytest.fixture(autouse=True)
def float64_by_default():
    # exact known values; restored so later test modules keep float32
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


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


def test_known_pose_error():
    G_gt = torch.eye(4)[None]
    G_pred = make_pose(rotation_about_y(torch.tensor([math.radians(10.0)])), torch.tensor([[3.0, 0.0, 4.0]]))
    errors = registration_errors(G_pred, G_gt)
    assert errors["rte"].item() == pytest.approx(5.0)
    assert errors["rre"].item() == pytest.approx(10.0)
    assert errors["rre_geodesic"].item() == pytest.approx(10.0)


def test_nan_pose_is_a_failure_not_a_nan():
    G_pred = torch.full((1, 4, 4), float("nan"))
    errors = registration_errors(G_pred, torch.eye(4)[None])
    assert math.isinf(errors["rte"].item()) and math.isinf(errors["rre"].item())


def test_metric_accumulates_and_keeps_failures():
    metric = RegistrationMetrics()
    G_gt = torch.eye(4).repeat(2, 1, 1)
    good = make_pose(torch.eye(3), torch.tensor([0.5, 0.0, 0.0])).repeat(2, 1, 1)
    metric.update(good, G_gt)
    bad = make_pose(rotation_about_y(torch.tensor([1.0])), torch.tensor([[30.0, 0.0, 0.0]]))
    metric.update(bad, torch.eye(4)[None])
    result = metric.compute()
    assert result["n"].item() == 3
    assert result["success_rate"].item() == pytest.approx(2 / 3)
    assert result["rte_median"].item() == pytest.approx(0.5)
    assert result["rte_mean"].item() == pytest.approx((0.5 + 0.5 + 30.0) / 3)


def test_metric_reports_std_median_every_error_and_its_own_thresholds():
    # three pairs, RTE 1, 2 and 4 m and yaw errors 1, 2, 6 deg: the std is the
    # population one, the median the middle pair, and success follows the
    # metric's thresholds (here 3 m / 7 deg: only the first two pairs)
    metric = RegistrationMetrics(max_rte=3.0, max_rre=7.0)
    moves = [(1.0, 1.0), (2.0, 2.0), (4.0, 6.0)]
    for t, deg in moves:
        G = make_pose(
            rotation_about_y(torch.tensor([math.radians(deg)], dtype=torch.float64)),
            torch.tensor([[0.0, 0.0, t]], dtype=torch.float64),
        )
        metric.update(G, torch.eye(4, dtype=torch.float64)[None])
    result = metric.compute()
    rte = torch.tensor([t for t, _ in moves], dtype=torch.float64)
    rre = torch.tensor([d for _, d in moves], dtype=torch.float64)
    for name, values in (("rte", rte), ("rre", rre), ("rre_geodesic", rre)):
        assert result[f"{name}_mean"].item() == pytest.approx(values.mean().item(), rel=1e-6), name
        assert result[f"{name}_std"].item() == pytest.approx(values.std(unbiased=False).item(), rel=1e-5), name
        assert result[f"{name}_median"].item() == pytest.approx(values.median().item(), rel=1e-6), name
    assert result["success_rate"].item() == pytest.approx(2 / 3)
    # a pair with a small RTE but a large RRE fails on the rotation threshold alone
    tight = RegistrationMetrics(max_rte=10.0, max_rre=1.5)
    tight.update(make_pose(rotation_about_y(torch.tensor([math.radians(2.0)])), torch.zeros(1, 3)), torch.eye(4)[None])
    assert tight.compute()["success_rate"].item() == 0.0


def test_rre_is_the_papers_extrinsic_xzy_euler_sum_of_the_nearest_rotation():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xzy", [20.0, -15.0, 30.0], degrees=True).as_matrix()
    eye = torch.eye(4, dtype=torch.float64)[None]
    # inv(G_pred) @ G_gt is the rotation R
    errors = registration_errors(eye, make_pose(torch.from_numpy(R)[None], torch.zeros(1, 3, dtype=torch.float64)))
    assert errors["rre"].item() == pytest.approx(65.0, abs=1e-6)  # intrinsic "XZY" angles sum to another value
    assert errors["rre_geodesic"].item() == pytest.approx(math.degrees(Rotation.from_matrix(R).magnitude()), abs=1e-6)
    # an improper, unequally scaled matrix gets the Euler sum of its nearest rotation: the identity here
    improper = make_pose(
        torch.diag(torch.tensor([1.0, 0.9, -0.8], dtype=torch.float64))[None], torch.zeros(1, 3, dtype=torch.float64)
    )
    assert registration_errors(eye, improper)["rre"].item() == pytest.approx(0.0, abs=1e-6)


def test_success_is_strictly_below_both_thresholds():
    from deepi2p.geometry import registration_success

    rte = torch.tensor([2.0, 1.999, 1.0, 1.0])
    rre = torch.tensor([1.0, 1.0, 5.0, 4.999])
    assert registration_success(rte, rre).tolist() == [False, True, False, True]


def test_a_failed_solve_is_never_a_success_and_keeps_its_errors():
    # two pairs returned at the truth, one of them by a solve that failed (as
    # a failed solver returns its prior: here the identity is the truth)
    metric = RegistrationMetrics()
    G = torch.eye(4).repeat(2, 1, 1)
    metric.update(G, G, torch.tensor([True, False]))
    far = make_pose(torch.eye(3), torch.tensor([10.0, 0.0, 0.0]))[None]
    metric.update(far, torch.eye(4)[None], torch.tensor([False]))
    result = metric.compute()
    assert result["success_rate"].item() == pytest.approx(1 / 3)
    assert result["failure_rate"].item() == pytest.approx(2 / 3)
    # the failed solves' errors stay in the means, as returned
    assert result["rte_mean"].item() == pytest.approx(10.0 / 3)
    assert metric.per_sample()["solved"].tolist() == [True, False, False]


@pytest.mark.filterwarnings("ignore:The ``compute`` method")
def test_an_empty_metric_reports_nan_not_zero():
    metric = RegistrationMetrics()
    errors = metric.per_sample()
    assert errors.pop("solved").shape == (0,)
    assert all(v.shape == (0,) and v.dtype == torch.float64 for v in errors.values())
    result = metric.compute()
    assert result["n"].item() == 0
    assert all(math.isnan(v.item()) for k, v in result.items() if k != "n"), result


def test_random_se3_draws_each_angle_about_its_own_axis_and_fills_its_ranges():
    g = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    n = 2000
    # one axis at a time: the rotation about axis i leaves that axis fixed
    for axis, rotation_range in ((0, (1.0, 0.0, 0.0)), (1, (0.0, 1.0, 0.0)), (2, (0.0, 0.0, 1.0))):
        G = random_se3(n, rotation_range, (0.0, 0.0, 0.0), generator=g(), dtype=torch.float64)
        R = G[:, :3, :3]
        assert torch.allclose(R[:, axis, axis], torch.ones(n, dtype=torch.float64)), axis
        angle = torch.acos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
        assert angle.max() <= 1.0 + 1e-9 and angle.max() > 0.95, axis  # |angle| uniform in [0, 1]
        assert torch.allclose(G[:, :3, 3], torch.zeros(n, 3, dtype=torch.float64))
    # yaw (y) applied after pitch (x): R = R_y(yaw) @ R_x(pitch) @ R_z(roll)
    G = random_se3(n, (0.5, 1.0, 0.0), (0.0, 0.0, 0.0), generator=g(), dtype=torch.float64)
    R = G[:, :3, :3]
    pitch = torch.asin(-R[:, 1, 2])
    yaw = torch.atan2(R[:, 0, 2], R[:, 2, 2])
    assert torch.allclose(R[:, 1, 0], torch.zeros(n, dtype=torch.float64), atol=1e-12)
    assert pitch.abs().max() <= 0.5 + 1e-9 and yaw.abs().max() <= 1.0 + 1e-9
    assert pitch.min() < -0.45 and pitch.max() > 0.45 and yaw.min() < -0.95 and yaw.max() > 0.95
    # translations uniform in [-r, r] per axis
    G = random_se3(n, (0.0, 0.0, 0.0), (1.0, 0.0, 3.0), generator=g())
    t = G[:, :3, 3]
    assert G.dtype == torch.float32 and torch.equal(t[:, 1], torch.zeros(n))
    for axis, r in ((0, 1.0), (2, 3.0)):
        assert t[:, axis].abs().max() <= r and t[:, axis].min() < -0.95 * r and t[:, axis].max() > 0.95 * r
        assert abs(t[:, axis].mean().item()) < 0.1 * r
    # seeded: the same generator state gives the same poses, another seed others
    assert torch.equal(random_se3(4, generator=g()), random_se3(4, generator=g()))
    assert not torch.equal(random_se3(4, generator=g()), random_se3(4, generator=torch.Generator().manual_seed(8)))
    assert random_se3(3, dtype=torch.float64).dtype == torch.float64


def test_scale_intrinsics_scales_skew_and_each_axis_by_its_own_factor():
    K_skew = torch.tensor([[100.0, 3.0, 64.0], [0.0, 80.0, 32.0], [0.0, 0.0, 1.0]])
    scaled = scale_intrinsics(K_skew, 0.5, 0.25)
    expected = torch.tensor([[50.0, 1.5, 64.5 * 0.5 - 0.5], [0.0, 20.0, 32.5 * 0.25 - 0.5], [0.0, 0.0, 1.0]])
    assert torch.allclose(scaled, expected)
    assert torch.allclose(scale_intrinsics(K_skew, 0.5), scale_intrinsics(K_skew, 0.5, 0.5))


def test_se3_log_keeps_the_batch_shape():
    G = random_se3(6, generator=torch.Generator().manual_seed(1), dtype=torch.float64).reshape(2, 3, 4, 4)
    xi = se3_log(G)
    assert xi.shape == (2, 3, 6)
    assert torch.allclose(xi.reshape(6, 6), se3_log(G.reshape(6, 4, 4)))
    assert se3_log(G[0, 0]).shape == (6,)


vectors = st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6)


@settings(max_examples=50, deadline=None)
@given(vectors)
def test_se3_exp_log_round_trip(xi):
    xi = torch.tensor(xi)
    # keep the rotation angle below pi, where log is unique
    xi[3:] = xi[3:] * (3.0 / max(3.0, float(xi[3:].norm()) + 1e-6))
    G = se3_exp(xi)
    assert torch.allclose(se3_exp(se3_log(G)), G, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_inverse_composes_to_identity(seed):
    G = random_se3(4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    assert torch.allclose(invert(G) @ G, torch.eye(4).expand(4, 4, 4), atol=1e-10)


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


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_pose_error_with_itself_is_zero_and_euler_sum_bounds_geodesic(seed):
    g = torch.Generator().manual_seed(seed)
    G1 = random_se3(8, generator=g, dtype=torch.float64)
    G2 = random_se3(8, generator=g, dtype=torch.float64)
    same = registration_errors(G1, G1)
    assert same["rte"].max() < 1e-9 and same["rre"].max() < 1e-5 and same["rre_geodesic"].max() < 1e-5
    errors = registration_errors(G1, G2)
    assert (errors["rre"] >= errors["rre_geodesic"] - 1e-6).all()


def test_random_yaw_pose_stays_in_range_and_is_seeded():
    G = random_yaw_pose(
        256, yaw_range=math.pi, translation_range=(10.0, 0.0, 10.0), generator=torch.Generator().manual_seed(0)
    )
    assert G[:, :3, 3].abs().max() <= 10.0 and G[:, 1, 3].abs().max() == 0
    assert torch.allclose(G[:, 1, :3], torch.tensor([0.0, 1.0, 0.0]).expand(256, 3).to(G.dtype))
    again = random_yaw_pose(256, generator=torch.Generator().manual_seed(0))
    assert torch.equal(G, again)
    # the yaws and translations spread over their whole ranges
    yaw = torch.atan2(G[:, 0, 2], G[:, 2, 2])
    assert yaw.min() < -0.9 * math.pi and yaw.max() > 0.9 * math.pi and yaw.mean().abs() < 0.4
    for axis in (0, 2):
        assert G[:, axis, 3].min() < -9.0 and G[:, axis, 3].max() > 9.0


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


def test_upright_pose_keeps_yaw_and_horizontal_centre_and_drops_the_rest():
    from deepi2p.geometry import upright_pose

    g = torch.Generator().manual_seed(0)
    flat = random_yaw_pose(6, math.pi, (5.0, 0.0, 5.0), generator=g)
    assert torch.allclose(upright_pose(flat), flat, atol=1e-5)  # a 2D pose is its own
    tilted = random_se3(6, (0.3, math.pi, 0.3), (5.0, 2.0, 5.0), generator=g).detach()
    up = upright_pose(tilted)
    R, Ru = tilted[:, :3, :3], up[:, :3, :3]
    assert torch.allclose(Ru[:, 1], Ru.new_tensor([0.0, 1.0, 0.0]).expand(6, 3), atol=1e-6)  # level
    # the camera's forward axis seen from above points the same way
    forward, forward_up = R[:, 2, [0, 2]], Ru[:, 2, [0, 2]]
    cosine = (forward * forward_up).sum(-1) / forward.norm(dim=-1)
    assert torch.allclose(cosine, torch.ones_like(cosine), atol=1e-5)
    centre = -(R.transpose(1, 2) @ tilted[:, :3, 3:])[..., 0]
    centre_up = -(Ru.transpose(1, 2) @ up[:, :3, 3:])[..., 0]
    assert torch.allclose(centre_up[:, [0, 2]], centre[:, [0, 2]], atol=1e-5) and centre_up[:, 1].abs().max() < 1e-6
