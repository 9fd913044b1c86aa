"""The depth baselines' cloud registrations (deepi2p.solvers.clouds): GT-ICP, ISS keypoints, ISS + FPFH RANSAC."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deepi2p.callbacks import PairRecord
from deepi2p.datasets import KittiOdometry, Preprocessing
from deepi2p.geometry import frustum_labels
from deepi2p.models import DepthNet
from deepi2p.solvers import FeatureRANSAC, FeatureSettings, GroundTruthICP, iss_keypoints
from deepi2p.tasks import MonoDepthRegistration

SMALL = Preprocessing(num_points=2048, image_size=(64, 256), crop_top=50, image_scale=0.25, num_nodes1=16, num_nodes2=8)


def _rotation_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _pose(angle: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rotation_y(angle), t
    return T


def _pose_error(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    delta = np.linalg.inv(A) @ B
    angle = math.degrees(math.acos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), angle


def _scan(world, frame: int = 2) -> np.ndarray:
    """A scan within 40 m in camera axes (x right, y down, z forward), as the batches hold points."""
    scan = np.fromfile(world / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin", np.float32).reshape(-1, 4)[:, :3]
    scan = scan[np.linalg.norm(scan, axis=1) < 40].astype(np.float64)
    return np.stack([-scan[:, 1], -scan[:, 2], scan[:, 0]], 1)


def test_icp_started_at_the_true_pose_stays_there(tiny_world):
    rng = np.random.default_rng(0)
    scan = _scan(tiny_world)
    truth = _pose(2.0, [4.0, 0.5, -3.0])
    source = scan[rng.choice(len(scan), 4096, replace=False)]
    target = scan @ truth[:3, :3].T + truth[:3, 3] + rng.normal(0, 0.02, scan.shape)
    K, size = np.array([[180.0, 0, 128], [0, 180, 32], [0, 0, 1]]), (64, 256)
    icp = GroundTruthICP()
    pose, fitness = icp(source, target, truth, K, size)
    rte, rre = _pose_error(pose, truth)
    assert rte < 0.05 and rre < 0.2 and fitness > 0.9
    # a nearby start (0.5 m, 3 deg off) is pulled back to the truth
    pose, _ = icp(source, target, _pose(2.0 + math.radians(3), [4.4, 0.5, -2.7]), K, size)
    rte, rre = _pose_error(pose, truth)
    assert rte < 0.05 and rre < 0.2


def test_gt_icp_registers_only_what_the_true_pose_puts_in_view(tiny_world):
    rng = np.random.default_rng(2)
    scan = _scan(tiny_world)
    truth = _pose(0.7, [1.0, 0.2, 2.0])
    K, size = np.array([[180.0, 0, 128], [0, 180, 32], [0, 0, 1]]), (64, 256)
    camera = scan @ truth[:3, :3].T + truth[:3, 3]
    # the camera's cloud: only the view, as a depth map would give it
    visible = frustum_labels(torch.from_numpy(scan), torch.from_numpy(truth), torch.from_numpy(K), size).numpy()
    assert 0.05 < visible.mean() < 0.5
    target = camera[visible] + rng.normal(0, 0.03, (int(visible.sum()), 3))
    pose, _ = GroundTruthICP()(scan, target, truth, K, size)
    assert _pose_error(pose, truth)[0] < 0.1
    # all of the scan against the view alone: the surroundings pull the pose away
    pose, _ = GroundTruthICP(max_distances=(5.0, 2.0, 1.0), visible_only=False, min_fitness=0.0)(
        scan, target, truth, K, size
    )
    assert _pose_error(pose, truth)[0] > 0.3 and not np.array_equal(pose, np.eye(4))


def test_gt_icp_that_finds_nothing_fails_at_the_identity_not_at_its_true_start(tiny_world):
    # Open3D's ICP returns its start when nothing corresponds, and GT-ICP starts at the truth
    scan = _scan(tiny_world)
    truth = _pose(0.4, [2.0, 0.3, -1.0])
    K, size = np.array([[60.0, 0, 64], [0, 60, 32], [0, 0, 1]]), (64, 128)
    camera = scan @ truth[:3, :3].T + truth[:3, 3]
    pose, fitness = GroundTruthICP()(scan, camera + [100.0, 0, 0], truth, K, size)
    assert fitness == 0.0 and np.array_equal(pose, np.eye(4))
    # the same registration solved, then refused below a minimum fitness (the default's 0.45)
    pose, fitness = GroundTruthICP()(scan, camera, truth, K, size)
    assert fitness > 0.9 and _pose_error(pose, truth)[0] < 0.05
    visible = frustum_labels(torch.from_numpy(scan), torch.from_numpy(truth), torch.from_numpy(K), size).numpy()
    part = camera[visible][camera[visible][:, 0] > np.quantile(camera[visible][:, 0], 0.75)]  # a quarter of the view
    pose, low = GroundTruthICP(min_fitness=0.0)(scan, part, truth, K, size)
    assert 0.0 < low < 0.45 and not np.array_equal(pose, np.eye(4))
    pose, refused = GroundTruthICP()(scan, part, truth, K, size)
    assert refused == low and np.array_equal(pose, np.eye(4))
    with pytest.raises(ValueError, match="min_fitness"):
        GroundTruthICP(min_fitness=1.5)


def test_an_unsolved_gt_icp_pair_enters_the_row_and_the_summary_at_the_identity(tiny_world):
    dataset = KittiOdometry(tiny_world, ["00"], split="test", pairing="same_frame", cameras=[2], preprocessing=SMALL)
    batch = torch.utils.data.default_collate([dataset[i] for i in (1, 3)])
    model = MonoDepthRegistration(DepthNet(), registrations=[GroundTruthICP()], cloud_points=512)
    depth = torch.full((2, 1, *SMALL.image_size), 60.0)
    depth[1] = 0.0  # nothing back-projected: a failure before ICP runs
    far = batch | {"points": batch["points"] * 0.1}  # the lidar cloud within 8 m, its view 50 m from the depth
    record = PairRecord()
    record.update(model.record_solve("test", far, depth, 0))
    record.compute()
    rows = record.rows()
    truth_offset = [float(np.linalg.norm(G[:3, 3])) for G in batch["G_gt"].double().numpy()]
    assert [r["solver_success"] for r in rows] == [False, False] and not any(r["success"] for r in rows)
    # scored at the identity: the true pose's own offset, never 0 m
    assert [r["rte"] for r in rows] == pytest.approx(truth_offset) and min(truth_offset) > 0.5
    assert all(r[f"G_pred_{i}{j}"] == float(i == j) for r in rows for i in range(4) for j in range(4))
    summary = record.results["GT-ICP"]
    assert summary["rte_mean"] == pytest.approx(sum(truth_offset) / 2) and summary["success_rate"] == 0.0
    assert summary["failure_rate"] == 1.0


def test_iss_keypoints_are_open3ds_by_index_and_the_most_salient_first(tiny_world):
    from scipy.spatial import cKDTree

    from deepi2p.solvers.clouds import open3d, point_cloud

    scan = _scan(tiny_world)
    points = np.asarray(point_cloud(scan).voxel_down_sample(0.5).points)
    index = iss_keypoints(points, 1.5, 1.5)
    found = np.asarray(
        open3d()
        .geometry.keypoint.compute_iss_keypoints(
            point_cloud(points), salient_radius=1.5, non_max_radius=1.5, min_neighbors=5
        )
        .points
    )
    assert index.dtype == np.int64 and len(index) == len(found) > 20
    assert np.array_equal(points[index], found)  # indices into the cloud, in Open3D's order
    # at most k: the k of smallest-eigenvalue saliency over each keypoint's 1.5 m neighbourhood, most salient first
    tree = cKDTree(points)
    saliency = np.array([np.linalg.eigvalsh(np.cov(points[tree.query_ball_point(points[i], 1.5)].T))[0] for i in index])
    top = iss_keypoints(points, 1.5, 1.5, max_keypoints=10)
    assert np.array_equal(top, index[np.argsort(-saliency, kind="stable")[:10]])
    assert np.array_equal(iss_keypoints(points, 1.5, 1.5, max_keypoints=len(index)), index)  # nothing to drop: as found
    # min_neighbors reaches Open3D: more neighbours asked, fewer keypoints
    assert 0 < len(iss_keypoints(points, 1.5, 1.5, min_neighbors=40)) < len(index)
    # too few points for a neighbourhood: none
    empty = iss_keypoints(points[:5], 1.5, 1.5)
    assert empty.shape == (0,) and empty.dtype == np.int64


def test_cloud_registrations_fail_at_the_identity_on_clouds_too_small_to_register(tiny_world):
    scan = _scan(tiny_world)
    truth = _pose(0.3, [1.0, 0.0, 2.0])
    K, size = np.array([[60.0, 0, 64], [0, 60, 32], [0, 0, 1]]), (64, 128)
    for source, target in ((scan, scan[:2]), (scan[:2], scan)):
        pose, fitness = GroundTruthICP(visible_only=False)(source, target, truth, K, size)
        assert fitness == 0.0 and np.array_equal(pose, np.eye(4))
        pose, fitness = FeatureRANSAC()(source, target, truth, K, size)
        assert fitness == 0.0 and np.array_equal(pose, np.eye(4))
    # no correspondence is no solve, whatever the minimum
    assert not GroundTruthICP(min_fitness=0.0).accepts(0.0) and GroundTruthICP(min_fitness=0.0).accepts(1e-6)
    assert not GroundTruthICP().accepts(0.44) and GroundTruthICP().accepts(0.45)
    # settings read from a config's mapping
    assert FeatureRANSAC({"voxel_size": 0.3}).features == FeatureSettings(voxel_size=0.3)


def test_feature_ransac_finds_the_pose_through_outliers_from_any_start(tiny_world):
    rng = np.random.default_rng(1)
    scan = _scan(tiny_world)
    truth = _pose(2.5, [6.0, -0.5, 3.0])
    source = scan[rng.choice(len(scan), 12000, replace=False)]
    target = source @ truth[:3, :3].T + truth[:3, 3]
    # one in seven target points comes from nowhere
    low, high = target.min(0), target.max(0)
    target = np.vstack([target, rng.uniform(low, high, (2000, 3))])
    fine = FeatureSettings(voxel_size=0.3, normal_radius=0.8, feature_radius=2.0, salient_radius=1.0)
    pose, fitness = FeatureRANSAC(fine)(source, target, np.eye(4), np.eye(3), (64, 256))
    rte, rre = _pose_error(pose, truth)
    assert rte < 0.5 and rre < 1.5 and fitness > 0.4
