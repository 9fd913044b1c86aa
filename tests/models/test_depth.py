"""Table 1's depth baseline's parts: the data's depth maps, back-projection, depth errors, the photometric loss."""

from __future__ import annotations

import math

import pytest
import torch

from deepi2p.datasets import KittiOdometry, Preprocessing
from deepi2p.models.depth import back_project, depth_errors, photometric_loss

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
