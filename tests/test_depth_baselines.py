"""Table 1's depth baselines: the synthetic world's depth maps, the data
module's depth, the depth network, ICP from the true pose and ISS + FPFH
RANSAC (configs/monodepth.yaml)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from deepi2p.datasets import KittiOdometry, Preprocessing
from deepi2p.datasets.files import read_depth
from deepi2p.geometry import frustum_labels
from deepi2p.models import DepthNet, MonoDepthRegistration
from deepi2p.models.depth import back_project, depth_errors, photometric_loss
from deepi2p.solvers import FeatureRANSAC, FeatureSettings, GroundTruthICP, iss_keypoints
from deepi2p.synth import generate

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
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


def _projected_depth_error(points: torch.Tensor, G: torch.Tensor, K: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Relative error between each visible point's camera z and the depth map at its pixel."""
    X = points @ G[:3, :3].T + G[:3, 3]
    uvw = X @ K.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    H, W = depth.shape[-2:]
    visible = (X[:, 2] > 1.0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    z = depth.reshape(H, W)[v[visible].long(), u[visible].long()]
    known = z > 0
    return (z[known] - X[visible, 2][known]).abs() / X[visible, 2][known]


def test_synth_writes_depth_maps_that_agree_with_the_scan(tmp_path):
    root = generate(tmp_path / "w", sequences=1, frames=2, seed=5, progress=False, depth=True)
    assert json.loads((root / "synth.json").read_text())["depth"] is True
    folder = root / "sequences" / "00"
    depth = read_depth(folder / "depth_2" / "000001.png")
    assert depth.shape == (376, 1241) and (depth == 0).any() and (depth > 0).mean() > 0.5  # sky is unknown
    calib = {
        line.split(":")[0]: np.array(line.split()[1:], float)
        for line in (folder / "calib.txt").read_text().splitlines()
    }
    P2 = calib["P2"].reshape(3, 4) @ np.vstack([calib["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    scan = np.fromfile(folder / "velodyne" / "000001.bin", np.float32).reshape(-1, 4)[:, :3]
    uvw = np.column_stack([scan, np.ones(len(scan))]) @ P2.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    inside = (uvw[:, 2] > 1) & (u >= 0) & (u < 1241) & (v >= 0) & (v < 376)
    z = depth[v[inside].astype(int), u[inside].astype(int)]
    # P2's third row is camera 2's z: the map holds depth along the optical axis
    error = np.abs(z - uvw[inside, 2]) / uvw[inside, 2]
    assert inside.sum() > 1000 and np.median(error) < 0.01
    # a world written without depth refuses to be resumed with it
    plain = generate(tmp_path / "plain", sequences=1, frames=1, seed=5, progress=False)
    assert not (plain / "sequences" / "00" / "depth_2").exists()
    with pytest.raises(ValueError, match="depth"):
        generate(plain, sequences=1, frames=1, seed=5, progress=False, resume=True, depth=True)


def test_the_datasets_depth_follows_the_images_random_crop_and_scale(tiny_world):
    dataset = KittiOdometry(
        tiny_world, ["00"], split="train", pairing="same_frame", cameras=[2], preprocessing=SMALL, depth=True
    )
    torch.manual_seed(0)
    errors = torch.cat(
        [_projected_depth_error(s["points"], s["G_gt"], s["K"], s["depth"]) for s in (dataset[i] for i in range(4))]
    )
    assert dataset[0]["depth"].shape == (1, 64, 256)
    assert len(errors) > 200 and errors.median() < 0.05
    missing = KittiOdometry(
        tiny_world, ["00"], split="val", cameras=[2], preprocessing=SMALL, depth=True, pairing="same_frame"
    )
    (tiny_world / "sequences" / "00" / "depth_2" / "000003.png").rename(tiny_world / "hidden.png")
    try:
        with pytest.raises(Exception, match="depth map not found"):
            missing[3]
    finally:
        (tiny_world / "hidden.png").rename(tiny_world / "sequences" / "00" / "depth_2" / "000003.png")


def test_back_projection_inverts_the_camera():
    K = torch.tensor([[100.0, 0, 64], [0, 100, 16], [0, 0, 1]])
    depth = torch.full((1, 1, 32, 128), 7.0)
    depth[0, 0, 0, 0] = 0.0  # unknown: dropped
    depth[0, 0, 0, 1] = 90.0  # beyond max_depth: dropped
    cloud = back_project(depth, K[None], max_depth=80.0)[0]
    assert cloud.shape == (32 * 128 - 2, 3) and torch.allclose(cloud[:, 2], torch.tensor(7.0))
    uvw = cloud @ K.T
    pixel = uvw[:, :2] / uvw[:, 2:]
    assert torch.allclose(pixel[0], torch.tensor([2.5, 0.5]), atol=1e-4)  # pixel (0, 2)'s centre


def test_depth_errors_are_the_standard_ones():
    truth = torch.tensor([[[[10.0, 20.0, 0.0, 100.0]]]])
    predicted = torch.tensor([[[[11.0, 15.0, 5.0, 1.0]]]])
    errors = depth_errors(predicted, truth, max_depth=80.0)  # the unknown and the 100 m pixel are left out
    assert errors["abs_rel"].item() == pytest.approx((0.1 + 0.25) / 2)
    assert errors["rmse"].item() == pytest.approx(math.sqrt((1 + 25) / 2))
    assert errors["delta1"].item() == pytest.approx(0.5)


def test_the_depth_network_learns_the_ray_cast_depth(tiny_world, one_thread):
    # 60 steps: at 30 the error sits at 0.24-0.26 depending on the CPU's
    # kernels (AVX2 or AVX-512) and the thread count; at 60 it is 0.10-0.14 on both
    tiny = Preprocessing(
        num_points=256, image_size=(32, 128), crop_top=50, image_scale=0.125, num_nodes1=0, num_nodes2=0
    )
    dataset = KittiOdometry(
        tiny_world, ["00"], split="val", pairing="same_frame", cameras=[2], preprocessing=tiny, depth=True
    )
    batch = torch.utils.data.default_collate([dataset[i] for i in range(4)])
    torch.manual_seed(0)
    model = MonoDepthRegistration(DepthNet(decoder_channels=(8, 16, 32, 64, 128)), registrations=[])
    optimiser = torch.optim.Adam(model.parameters(), lr=2e-3)
    before = depth_errors(model(batch).detach(), batch["depth"], 80.0)["abs_rel"].mean()
    for _ in range(60):
        loss = model.training_losses(model(batch), batch)["loss"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    model.eval()
    after = depth_errors(model(batch).detach(), batch["depth"], 80.0)["abs_rel"].mean()
    assert after < 0.25 and after < 0.5 * before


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
    model.record_solve("test", far, depth, 0)
    model._log_registration("test")
    rows = model.records["test"].rows(model.registration_errors["test"])
    truth_offset = [float(np.linalg.norm(G[:3, 3])) for G in batch["G_gt"].double().numpy()]
    assert [r["solver_success"] for r in rows] == [False, False] and not any(r["success"] for r in rows)
    # scored at the identity: the true pose's own offset, never 0 m
    assert [r["rte"] for r in rows] == pytest.approx(truth_offset) and min(truth_offset) > 0.5
    assert all(r[f"G_pred_{i}{j}"] == float(i == j) for r in rows for i in range(4) for j in range(4))
    summary = model.registration_results["test"]["GT-ICP"]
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


@pytest.mark.slow
def test_monodepth_config_trains_and_evaluate_scores_both_registrations(tiny_world, tmp_path, capsys):
    from deepi2p.cli import main

    runs = tmp_path / "runs"
    configs = ["--config", str(CONFIGS / "synthetic_paper.yaml"), "--config", str(CONFIGS / "monodepth.yaml")]
    data = [
        "--data.init_args.root",
        str(tiny_world),
        "--data.init_args.num_sequences",
        "3",
        "--data.init_args.preprocessing.num_points",
        "1024",
        "--data.init_args.batch_size",
        "2",
        "--data.init_args.num_workers",
        "0",
    ]
    main(
        [
            "fit",
            *configs,
            *data,
            "--trainer.max_steps",
            "3",
            "--trainer.limit_val_batches",
            "1",
            "--trainer.check_val_every_n_epoch",
            "1",
            "--trainer.enable_progress_bar",
            "false",
            "--trainer.default_root_dir",
            str(runs),
            "--trainer.logger",
            "false",
        ]
    )
    ckpt = next(runs.rglob("last.ckpt"))
    out = tmp_path / "eval"
    assert main(["evaluate", *configs, *data, "--ckpt_path", str(ckpt), "--output", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["solvers"]) == {"GT-ICP", "ISS+FPFH-RANSAC"}
    assert metrics["solvers"]["GT-ICP"]["n"] == 6  # the test sequence's six frames
    # the logged depth error is the checkpoint's on the test split, image by image
    from deepi2p.build import build

    built = build(*configs[1::2], overrides=data, ckpt_path=str(ckpt))
    built.data.setup("test")
    with torch.no_grad():
        per_image = torch.cat(
            [
                depth_errors(built.model.eval()(batch), batch["depth"], built.model.eval_max_depth)["abs_rel"]
                for batch in built.data.test_dataloader()
            ]
        )
    assert metrics["logged"]["test/depth_abs_rel"] == pytest.approx(float(per_image.mean()), rel=1e-4)
    # and the per-pair rows are the summary's pairs
    with (out / "per_sample.csv").open() as file:
        rows = [row for row in csv.DictReader(file) if row["solver"] == "GT-ICP"]
    assert len(rows) == 6
    assert metrics["solvers"]["GT-ICP"]["rte_mean"] == pytest.approx(sum(float(r["rte"]) for r in rows) / 6, rel=1e-5)


def test_the_photometric_loss_is_lowest_at_the_true_depth_and_poses(tiny_world):
    dataset = KittiOdometry(
        tiny_world,
        ["00"],
        split="train",
        pairing="same_frame",
        cameras=[2],
        preprocessing=SMALL,
        depth=True,
        context_offsets=[-1, 1],
    )
    torch.manual_seed(0)
    batch = torch.utils.data.default_collate([dataset[i] for i in (0, 2, 5)])  # frames 0 and 5 mirror an offset
    assert batch["context_images"].shape == (3, 2, 3, 64, 256) and batch["context_poses"].shape == (3, 2, 4, 4)
    # the drive moves ~1 m a frame, mostly along the camera's z
    assert (batch["context_poses"][:, :, :3, 3].norm(dim=-1) - 1.0).abs().max() < 0.3
    truth = torch.where(batch["depth"] > 0, batch["depth"], torch.tensor(1000.0))  # the sky: far away
    loss = {
        scale: photometric_loss(
            truth * scale, batch["image"], batch["context_images"], batch["context_poses"], batch["K"]
        )
        for scale in (0.6, 1.0, 1.6)
    }
    assert loss[1.0] < 0.8 * loss[0.6] and loss[1.0] < 0.8 * loss[1.6]
    backwards = batch["context_poses"].clone()
    backwards[..., :3, 3] *= -1  # each neighbour placed on the other side
    assert loss[1.0] < 0.8 * photometric_loss(truth, batch["image"], batch["context_images"], backwards, batch["K"])
