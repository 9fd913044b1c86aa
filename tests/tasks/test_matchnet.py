"""The 2D3D-MatchNet baseline as a LightningModule: triplet training, RANSAC EPnP, its solve and checkpoints."""

import math

import numpy as np
import pytest
import torch
from lightning.pytorch import Trainer, seed_everything

from deepi2p.callbacks import RegistrationRecorder
from deepi2p.geometry import make_pose, registration_errors
from deepi2p.models import Descriptors, Keypoints, Triplets
from deepi2p.solvers import pnp_ransac
from deepi2p.tasks import MatchNet2D3D

QUIET = dict(
    accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False
)


@pytest.fixture
def one_thread():
    """Torch on one thread for the test (the training loops are tiny: a
    second thread only contends with whatever else the machine runs)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_data(world, batch_size=4):
    from deepi2p.datasets import SyntheticDataModule

    return SyntheticDataModule(
        str(world),
        num_sequences=3,
        num_workers=0,
        batch_size=batch_size,
        pairing="same_frame",
        preprocessing=dict(
            num_points=4096, image_size=[64, 256], crop_top=50, image_scale=0.25, num_nodes1=64, num_nodes2=32
        ),
        augmentation=dict(rotation_range=[0.0, 0.0, 0.0], translation_range=[5.0, 0.0, 5.0]),
    )


def first_batch(data, split="train"):
    data.setup("fit" if split == "train" else "validate")
    loader = data.train_dataloader() if split == "train" else data.val_dataloader()
    return next(iter(loader))


def top1(model, batch):
    """Share of the batch's correspondences whose point descriptor's nearest
    image descriptor (among every correspondence's) is its own."""
    model.eval()
    with torch.no_grad():
        P, Q = [], []
        for b, (index, uv) in enumerate(model.correspondences(batch)):
            P.append(model.describe_points(batch["points"][b], batch["features"][b], index))
            Q.append(model.describe_pixels(batch["image"][b], uv))
        P, Q = torch.cat(P), torch.cat(Q)
    model.train()
    return (torch.cdist(P, Q).argmin(1) == torch.arange(len(P))).float().mean().item()


def test_triplet_loss_falls_and_the_descriptors_learn_their_pairs(tiny_world, one_thread):
    # A few dozen steps on one batch: the returned loss falls and, measured
    # apart from the loss, each 3D keypoint's nearest image patch becomes its
    # own (a loss with the wrong sign or no gradient fails the second part).
    seed_everything(0)
    batch = first_batch(tiny_data(tiny_world))
    model = MatchNet2D3D(triplets=Triplets(random_negatives=16))
    assert sum(len(index) for index, _ in model.correspondences(batch)) >= 20  # enough anchors to learn from
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    before = top1(model, batch)
    losses = []
    for _ in range(30):
        loss = model.loss(batch)["loss"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    after = top1(model, batch)
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses
    assert after > before + 0.3, (before, after)


def camera_points(n, generator):
    """``n`` points 4-30 m in front of the camera and inside a 64 x 256 image."""
    z = generator.uniform(4, 30, n)
    u, v = generator.uniform(0, 255, n), generator.uniform(0, 63, n)
    K = np.array([[180.0, 0, 127.5], [0, 180.0, 31.5], [0, 0, 1]])
    rays = np.linalg.inv(K) @ np.stack([u, v, np.ones(n)])
    return (rays * z).T, np.stack([u, v], 1), K


def test_pnp_ransac_recovers_the_pose_through_40_percent_wrong_matches():
    generator = np.random.default_rng(0)
    X_cam, uv, K = camera_points(100, generator)
    yaw = 0.4
    R = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]])
    t = np.array([1.5, 0.3, -4.0])
    G = make_pose(torch.from_numpy(R), torch.from_numpy(t)).numpy()
    cloud = (X_cam - t) @ R  # X_cam = R p + t
    pixels = uv + generator.normal(0, 0.3, uv.shape)
    wrong = generator.choice(100, 40, replace=False)
    pixels[wrong] = np.stack([generator.uniform(0, 255, 40), generator.uniform(0, 63, 40)], 1)
    pose, inliers = pnp_ransac(
        cloud, pixels, K, threshold_px=3.0, iterations=2000, confidence=0.999, min_points=6, seed=0
    )
    assert pose is not None
    errors = registration_errors(torch.from_numpy(pose)[None], torch.from_numpy(G)[None])
    assert errors["rte"].item() < 0.1 and errors["rre"].item() < 1.0, errors
    assert 0.55 <= inliers <= 0.65  # the 60 true matches (and a wrong one or two by chance)
    # three matches are not enough for EPnP: a clean failure
    assert pnp_ransac(cloud[:3], uv[:3], K, 3.0, 500, 0.99, 4, 0) == (None, None)
    # the model's solver seat: the same solve from the matches as labels, its settings its own
    from deepi2p.solvers import MatchPnPSolver

    batch = {"points": torch.from_numpy(cloud).float()[None], "K": torch.from_numpy(K).float()[None]}
    result = MatchPnPSolver().solve(batch, {"matches": [(cloud, pixels)]})
    assert result.success.item() and torch.allclose(result.pose[0].double(), torch.from_numpy(pose), atol=1e-4)
    assert not MatchPnPSolver(min_points=70).solve(batch, {"matches": [(cloud, pixels)]}).success.item()  # 60 inliers
    built = MatchNet2D3D(solvers=[{"class_path": "deepi2p.solvers.MatchPnPSolver", "init_args": {"threshold_px": 2.0}}])
    assert [(s.name, s.threshold_px) for s in built.solvers] == [("2D3D-MatchNet", 2.0)]


def test_solve_fails_cleanly_with_fewer_than_four_matches():
    # three planted matches: identity, success False, an infinite cost
    generator = np.random.default_rng(1)
    X_cam, uv, K = camera_points(3, generator)
    model = MatchNet2D3D(descriptors=Descriptors(dim=8))
    descriptors = torch.eye(8)[:3]
    out = {
        "keypoints_3d": [torch.arange(3)],
        "descriptors_3d": [descriptors],
        "keypoints_2d": [uv],
        "descriptors_2d": [descriptors],
        "seconds": 0.0,
    }
    batch = {"points": torch.from_numpy(X_cam).float()[None], "K": torch.from_numpy(K).float()[None]}
    assert len(model.match(out, 0)) == 3
    _, results, seconds = model.solve(batch, out, 0)
    result = results["2D3D-MatchNet"]
    assert torch.equal(result.pose, torch.eye(4)[None])
    assert not result.success[0] and math.isinf(result.cost[0])
    assert seconds["2D3D-MatchNet"] >= 0


def test_solve_gives_finite_poses_and_a_checkpoint_gives_the_same_descriptors(tiny_world, tmp_path, one_thread):
    seed_everything(0)
    data = tiny_data(tiny_world, batch_size=2)
    model = MatchNet2D3D(
        descriptors=Descriptors(dim=32, image_channels=(16, 32), point_channels=(32, 64)),
        keypoints=Keypoints(max_2d=128),
    )
    recorder = RegistrationRecorder()
    trainer = Trainer(max_epochs=1, limit_train_batches=2, limit_val_batches=1, callbacks=[recorder], **QUIET)
    trainer.fit(model, datamodule=data)
    logged = trainer.callback_metrics
    for key in ("val/loss", "val/2D3D-MatchNet/rte", "val/match_precision", "val/matches"):
        assert key in logged and torch.isfinite(logged[key]), key
    # the validation step returns its solve: the recorder holds the batch's pairs
    assert [row["solver"] for row in recorder.records["val"].rows()] == ["2D3D-MatchNet"] * 2

    batch = first_batch(data, "val")
    model.eval()
    with torch.no_grad():
        out = model(batch)
    _, results, _ = model.solve(batch, out, 0)
    result = results["2D3D-MatchNet"]
    B = len(batch["image"])
    assert result.pose.shape == (B, 4, 4) and torch.isfinite(result.pose).all()
    assert result.success.shape == (B,) and result.success.dtype == torch.bool
    # a failed solve says so and returns the identity; a solved one a rigid pose
    eye = torch.eye(4, dtype=result.pose.dtype)
    assert all(torch.equal(pose, eye) for pose in result.pose[~result.success])
    R = result.pose[result.success, :3, :3].double()
    torch.testing.assert_close(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-4, rtol=0)
    assert (torch.linalg.det(R) > 0).all()
    assert all(len(k) > 0 for k in out["keypoints_3d"]) and all(len(k) > 0 for k in out["keypoints_2d"])

    path = tmp_path / "matchnet.ckpt"
    trainer.save_checkpoint(path)
    loaded = MatchNet2D3D.load_from_checkpoint(path)
    loaded.eval()
    assert loaded.descriptors.dim == 32 and loaded.keypoints.max_2d == 128
    with torch.no_grad():
        again = loaded(batch)
    for key in ("descriptors_3d", "descriptors_2d"):
        for mine, theirs in zip(out[key], again[key]):
            assert mine.shape[1] == 32
            torch.testing.assert_close(mine, theirs)
