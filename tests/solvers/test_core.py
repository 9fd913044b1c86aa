"""deepi2p.solvers.core: the Cauchy kernel, frustum residuals and gradients, the pose Jacobian, FrustumProblem."""

import math

import pytest
import torch

from deepi2p.geometry import transform_points, yaw_translation_pose
from deepi2p.solvers.core import FrustumProblem, cauchy, cell_bounds, frustum_residuals
from tests.solvers.helpers import SIZE, synthetic_scene

torch.set_num_threads(1)


def test_cauchy_kernel_known_values():
    s = torch.tensor([0.0, 4.0, 25.0, 100.0])
    rho, w = cauchy(s, 2.0)
    assert torch.allclose(rho, 4 * torch.log1p(s / 4)) and torch.allclose(w, 1 / (1 + s / 4))


def test_behind_camera_term_is_alpha_times_the_depth_behind():
    X = torch.tensor([[0.0, 0.0, -5.0], [0.0, 0.0, -500.0]])
    K = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]])
    (r1, c1), (r0, _) = frustum_residuals(X, K, SIZE, alpha=10.0, z_min=0.1, grad=True)
    assert r1.tolist() == pytest.approx([51.0, 5001.0])
    assert c1.tolist() == [[0.0, 0.0, -10.0], [0.0, 0.0, -10.0]]  # only the depth pulls
    assert r0.tolist() == [0.0, 0.0]  # a point behind the camera is outside


def test_agreement_counts_the_labels_a_pose_reproduces():
    points, G_gt, K, labels = synthetic_scene(1, n=2048, seed=8)
    problem = FrustumProblem(points, labels, K, SIZE, 10.0, 0.1, 1.0)
    away = yaw_translation_pose(torch.tensor(math.pi / 2), torch.zeros(3)) @ G_gt[0]
    count = problem.agreement(torch.stack([G_gt[0], away])[None].double())
    assert count[0, 0] == 2048 and count[0, 1] < 2048


def test_min_outside_residual_is_the_nearest_border_distance():
    K = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]])
    # Projects to (u, v) = (10, 40): 10 px from the left border, 40 px from the top.
    X = torch.tensor([[(10 - 256) / 360 * 2, (40 - 80) / 360 * 2, 2.0]])
    for outside, expected in (("sum", 50.0), ("min", 10.0)):
        _, (r0, c0) = frustum_residuals(X, K, SIZE, 10.0, 0.1, outside, grad=True)
        assert r0.item() == pytest.approx(expected, abs=1e-3)
    # "min": only the u border pulls (the gradient has no v part through y).
    assert c0[..., 1].item() == 0.0


def test_metric_residuals_are_distances_to_the_side_planes():
    # (the boundary hypothesis's residuals, `boundary_margin`)
    K = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]])
    # 1 m past the right side plane (u = W) at depth 10, and one inside the
    # image, 0.5 m from the top side plane (v = 0) and far from the others.
    right = torch.tensor([512.0 - 256.0, 360.0]) / math.hypot(256.0, 360.0)  # unit normal (x, z) of u = W
    x_on_plane = 10 * 256.0 / 360.0
    top = torch.tensor([360.0, 80.0]) / math.hypot(360.0, 80.0)  # unit normal (y, z) of v = 0, pointing inside
    X = torch.tensor(
        [[x_on_plane + right[1].item(), 0.0, 10.0 - right[0].item()], [0.0, -10 * 80 / 360 + 0.5 / top[0].item(), 10.0]]
    )
    (r1, _), (r0, _) = frustum_residuals(X, K, SIZE, 1.0, 0.1, "min", metres=True)
    assert r1[0].item() == pytest.approx(1.0, rel=1e-4)
    assert r0[1].item() == pytest.approx(0.5, rel=1e-3)
    # In pixels the same points are tens of pixels away.
    (p1, _), (p0, _) = frustum_residuals(X, K, SIZE, 10.0, 0.1, "min")
    assert p1[0].item() > 20 and p0[1].item() > 10


@pytest.mark.parametrize(
    "metres, outside, margin",
    [(False, "sum", 0.0), (False, "min", 0.0), (True, "sum", 0.0), (True, "min", 0.0), (True, "min", 0.5)],
)
def test_residual_gradients_match_finite_differences(metres, outside, margin):
    K = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    X = (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5) * 20 + torch.tensor(
        [0.0, 0.0, 8.0], dtype=torch.float64
    )

    def residuals(X, grad=False):
        alpha = 1.0 if metres else 10.0
        return frustum_residuals(X, K, SIZE, alpha, 0.1, outside, metres=metres, margin=margin, grad=grad)

    (_, c1), (_, c0) = residuals(X, grad=True)
    for k in range(3):
        step = torch.zeros(3, dtype=torch.float64)
        step[k] = 1e-6
        (r1p, _), (r0p, _) = residuals(X + step)
        (r1m, _), (r0m, _) = residuals(X - step)
        assert torch.allclose((r1p - r1m) / 2e-6, c1[..., k], atol=1e-5)
        assert torch.allclose((r0p - r0m) / 2e-6, c0[..., k], atol=1e-5)


def test_margin_is_a_dead_zone_that_counts_as_explained():
    # (the boundary hypothesis's problem)
    points, G_gt, K, labels = synthetic_scene(1, n=2048, seed=8)
    nudged = yaw_translation_pose(torch.tensor(0.0), torch.tensor([0.3, 0.0, 0.0])) @ G_gt[0]
    poses = torch.stack([G_gt[0], nudged])[None].double()
    for margin, zero in ((0.0, False), (1.0, True)):
        problem = FrustumProblem(points, labels, K, SIZE, 1.0, 0.1, 1.0, "min", metres=True, margin=margin)
        cost, count = problem.cost(poses), problem.agreement(poses)
        assert cost[0, 0] == 0 and count[0, 0] == 2048
        # 0.3 m sideways contradicts some labels by less than 1 m
        assert (cost[0, 1] == 0) == zero and (count[0, 1] == 2048) == zero


def test_cell_bounds_are_the_cells_and_the_image_without_a_cell():
    # a 160 x 512 image has 16 columns of 32 px: cell 17 is row 1, column 1
    u0, u1, v0, v1 = cell_bounds(torch.tensor([[17, 0, -1]]), SIZE, 32)
    assert [u0[0, 0].item(), u1[0, 0].item(), v0[0, 0].item(), v1[0, 0].item()] == [32.0, 64.0, 32.0, 64.0]
    assert [u0[0, 1].item(), u1[0, 1].item(), v0[0, 1].item(), v1[0, 1].item()] == [0.0, 32.0, 0.0, 32.0]
    assert [u0[0, 2].item(), u1[0, 2].item(), v0[0, 2].item(), v1[0, 2].item()] == [0.0, 512.0, 0.0, 160.0]


# A camera with skew and an off-centre principal point: the metric residuals'
# side planes then differ left from right and top from bottom.
SKEW_K = torch.tensor([[300.0, 40.0, 200.0], [0.0, 280.0, 70.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _plane_distance(X: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    return (X @ normal).abs() / normal.norm()


def _camera_point(u: float, v: float, z: float) -> torch.Tensor:
    """The camera-frame point at depth z that SKEW_K projects to pixel (u, v)."""
    return z * torch.linalg.solve(SKEW_K, torch.tensor([u, v, 1.0], dtype=torch.float64))


def test_metric_residuals_are_the_distances_to_the_frustum_side_planes_with_skew():
    H, W = SIZE
    k0, k1, k2 = SKEW_K
    planes = {"left": k0, "right": k0 - W * k2, "top": k1, "bottom": k1 - H * k2}
    # labelled inside but projecting outside one border: the distance to that border's plane
    outside = {"left": (-30.0, 80.0), "right": (W + 40.0, 80.0), "top": (250.0, -20.0), "bottom": (250.0, H + 25.0)}
    X = torch.stack([_camera_point(u, v, 7.0) for u, v in outside.values()])
    (r1, _), (r0, _) = frustum_residuals(X, SKEW_K, SIZE, alpha=10.0, z_min=0.1, metres=True)
    expected = torch.stack([_plane_distance(x, planes[side]) for x, side in zip(X, outside)])
    assert torch.allclose(r1, expected, rtol=1e-6), (r1, expected)
    assert r0.tolist() == [0.0, 0.0, 0.0, 0.0]
    # labelled outside but seen: the distance to the nearer plane of each axis, summed;
    # u = 200 and 300 lie either side of the middle (W / 2 = 256), u = 256 on it
    seen = {
        (200.0, 30.0): ("left", "top"),
        (300.0, 130.0): ("right", "bottom"),
        (W / 2, H / 2): ("right", "bottom"),
        (150.0, 65.0): ("left", "top"),
    }
    X = torch.stack([_camera_point(u, v, 5.0) for u, v in seen])
    (_, _), (r0, _) = frustum_residuals(X, SKEW_K, SIZE, alpha=10.0, z_min=0.1, outside="sum", metres=True)
    expected = torch.stack(
        [_plane_distance(x, planes[a]) + _plane_distance(x, planes[b]) for x, (a, b) in zip(X, seen.values())]
    )
    assert torch.allclose(r0, expected, rtol=1e-6), (r0, expected)


def test_pixel_residuals_use_the_skewed_projection_and_the_depth_limit():
    H, W = SIZE
    X = torch.stack([_camera_point(W + 40.0, 80.0, 6.0), _camera_point(-25.0, H + 10.0, 3.0)])
    (r1, c1), _ = frustum_residuals(X, SKEW_K, SIZE, alpha=10.0, z_min=0.1)
    assert c1 is None  # no gradient unless asked for
    assert r1.tolist() == pytest.approx([40.0, 35.0])
    # a point exactly at z_min counts as behind the camera: only the depth term (0 there)
    at_limit = torch.tensor([[50.0, 0.0, 0.1]], dtype=torch.float64)
    (r1, _), (r0, _) = frustum_residuals(at_limit, SKEW_K, SIZE, alpha=10.0, z_min=0.1)
    assert r1.tolist() == [0.0] and r0.tolist() == [0.0]


def test_pose_jacobian_columns_match_finite_differences_of_the_left_increment():
    from deepi2p.geometry import se3_exp
    from deepi2p.solvers.core import pose_jacobian

    g = torch.Generator().manual_seed(3)
    X = torch.randn(5, 3, generator=g, dtype=torch.float64) * 4
    c = torch.randn(5, 3, generator=g, dtype=torch.float64)
    J = pose_jacobian(X, c, (0, 1, 2, 3, 4, 5))
    eps = 1e-6
    for k in range(6):
        xi = torch.zeros(6, dtype=torch.float64)
        xi[k] = eps
        moved = transform_points(se3_exp(xi[None])[0], X)
        # residuals linear in X with gradient c: r(X') - r(X) = c . (X' - X)
        numeric = ((moved - X) * c).sum(-1) / eps
        assert torch.allclose(J[:, k], numeric, atol=1e-5), k
    assert torch.equal(pose_jacobian(X, c, (4, 0, 2)), J[:, [4, 0, 2]])


def test_cell_bounds_follow_the_cell_size():
    u0, u1, v0, v1 = cell_bounds(torch.tensor([[33]]), SIZE, 16)  # 512 / 16 = 32 columns: row 1, column 1
    assert [u0.item(), u1.item(), v0.item(), v1.item()] == [16.0, 32.0, 16.0, 32.0]


def test_frustum_problem_defaults_to_the_papers_sum_and_reports_in_float64():
    # one point labelled outside, seen at the image centre: the paper's sum of
    # both axes' border distances, not the nearer one; the cost is Ceres' 0.5 sum rho
    H, W = SIZE
    K = torch.tensor([[[100.0, 0.0, W / 2], [0.0, 100.0, H / 2], [0.0, 0.0, 1.0]]])
    points = torch.tensor([[[0.0, 0.0, 5.0], [50.0, 0.0, 5.0]]])
    inside = torch.tensor([[False, True]])
    problem = FrustumProblem(points, inside, K, SIZE, 10.0, 0.1, 1.0)
    r, _ = problem.residual(problem._camera_points(torch.eye(4)[None, None]))
    assert r[0, 0, 0].item() == pytest.approx(W / 2 + H / 2)
    (_, _), (r0, _) = frustum_residuals(points[0], K[0], SIZE, 10.0, 0.1)
    assert r0[0].item() == pytest.approx(W / 2 + H / 2)
    G = torch.eye(4, dtype=torch.float64)[None, None]
    cost = problem.cost(G)
    expected = 0.5 * cauchy(r * r, 1.0)[0].sum(-1)
    assert cost.dtype == torch.float64 and torch.allclose(cost, expected.double())
    energy, JtJ, JtR = problem.normal_equations(G, (0, 2, 4))
    assert torch.allclose(energy, cost) and JtJ.dtype == JtR.dtype == energy.dtype == torch.float64
    count = problem.agreement(G)
    assert count.dtype == torch.float64 and count.item() == 0.0  # both labels contradicted at the identity


def test_residual_gradients_match_finite_differences_with_skew():
    H, W = SIZE
    # inside-labelled points outside each border, outside-labelled points seen in the image
    X = torch.stack(
        [
            _camera_point(u, v, z)
            for u, v, z in (
                (-30.0, 80.0, 7.0),
                (W + 40.0, 60.0, 4.0),
                (250.0, -20.0, 6.0),
                (220.0, H + 25.0, 5.0),
                (200.0, 30.0, 5.0),
                (330.0, 120.0, 3.0),
            )
        ]
    )
    for outside in ("sum", "min"):
        for metres in (False, True):
            (r1, c1), (r0, c0) = frustum_residuals(X, SKEW_K, SIZE, 10.0, 0.1, outside, metres=metres, grad=True)
            eps = 1e-6
            for k in range(3):
                step = torch.zeros(3, dtype=torch.float64)
                step[k] = eps
                (p1, _), (p0, _) = frustum_residuals(X + step, SKEW_K, SIZE, 10.0, 0.1, outside, metres=metres)
                assert torch.allclose((p1 - r1) / eps, c1[:, k], rtol=1e-4, atol=1e-4), (outside, metres, k)
                assert torch.allclose((p0 - r0) / eps, c0[:, k], rtol=1e-4, atol=1e-4), (outside, metres, k)
