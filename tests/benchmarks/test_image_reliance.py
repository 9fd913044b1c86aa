"""benchmarks/bench_image_reliance.py: the turned-cloud probe turns each cloud about its camera and relabels it."""

import importlib.util
import math
import sys
from pathlib import Path

import torch

from deepi2p.geometry import grid_labels, invert, random_yaw_pose, transform_points

spec = importlib.util.spec_from_file_location(
    "bench_image_reliance", Path(__file__).parents[2] / "benchmarks" / "bench_image_reliance.py"
)
bench = sys.modules["bench_image_reliance"] = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)

SIZE = (64, 256)


def ground_batch() -> dict:
    """Two clouds of flat ground 1.65 m below the camera (y down), seen through yaw / translation perturbations."""
    generator = torch.Generator().manual_seed(0)
    x, z = torch.rand(2, 2, 3000, generator=generator)
    camera = torch.stack([60.0 * x - 30.0, torch.full_like(x, 1.65), 80.0 * z - 20.0], -1)
    G_gt = invert(random_yaw_pose(2, math.pi, (10.0, 0.0, 10.0), generator, torch.float32))
    points = transform_points(invert(G_gt), camera)
    K = torch.tensor([[180.0, 0.0, 128.0], [0.0, 180.0, 32.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    grid = grid_labels(points, G_gt, K, SIZE)
    return {
        "points": points,
        "nodes1": points[:, :64],
        "G_gt": G_gt,
        "K": K,
        "grid_label": grid,
        "frustum_label": grid >= 0,
    }


def test_a_turned_cloud_rises_ahead_of_its_camera_and_is_labelled_as_turned():
    batch = ground_batch()
    same = bench.tilted(batch, 0.0, SIZE)
    assert torch.allclose(same["points"], batch["points"], atol=1e-4)
    assert torch.equal(same["grid_label"], batch["grid_label"])
    turned = bench.tilted(batch, 1.2, SIZE)
    camera = transform_points(batch["G_gt"], turned["points"])
    # y points down: +1.2 deg lifts the ground ahead (z) by tan(1.2 deg) a metre
    slope = torch.linalg.lstsq(
        torch.stack([camera[..., 2], torch.ones_like(camera[..., 2])], -1), camera[..., 1:2]
    ).solution[:, 0, 0]
    assert torch.allclose(slope, torch.full((2,), -math.tan(math.radians(1.2))), atol=1e-4), slope
    assert torch.allclose(turned["nodes1"], turned["points"][:, :64])
    assert torch.equal(turned["grid_label"], grid_labels(turned["points"], batch["G_gt"], batch["K"], SIZE))
    assert torch.equal(turned["frustum_label"], turned["grid_label"] >= 0)
    assert not torch.equal(turned["grid_label"], batch["grid_label"])
