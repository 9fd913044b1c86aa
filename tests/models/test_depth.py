"""Table 1's depth baseline: the data's depth maps, back-projection, depth errors, the depth network, its losses."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch

from deepi2p.datasets import KittiOdometry, Preprocessing
from deepi2p.models import DepthNet, MonoDepthRegistration
from deepi2p.models.depth import back_project, depth_errors, photometric_loss

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SMALL = Preprocessing(num_points=2048, image_size=(64, 256), crop_top=50, image_scale=0.25, num_nodes1=16, num_nodes2=8)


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
