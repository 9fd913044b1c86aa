"""deepi2p.geometry.errors: RTE and RRE, success, and RegistrationMetrics."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from deepi2p.geometry import RegistrationMetrics, make_pose, random_se3, registration_errors, rotation_about_y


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
