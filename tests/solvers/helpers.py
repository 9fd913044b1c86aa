"""What the solver tests share: a synthetic street scene, batches of the real sample, the paper's solver, success."""

import math

import torch

from deepi2p.datasets import KittiOdometry, Preprocessing
from deepi2p.geometry import frustum_labels, invert, random_yaw_pose, registration_errors, registration_success
from deepi2p.solvers import PAPER_COST, InverseProjectionSolver

SIZE = (160, 512)
K_SYNTH = torch.tensor([[360.0, 0.0, 256.0], [0.0, 360.0, 80.0], [0.0, 0.0, 1.0]])


def synthetic_scene(batch: int, n: int = 4096, seed: int = 0):
    """A street-like cloud (ground plus two facades) in the camera frame, moved by
    random yaw + x, z perturbations: ``points (B, N, 3)``, ``G_gt (B, 4, 4)``,
    ``K (B, 3, 3)``, ``labels (B, N)``."""
    g = torch.Generator().manual_seed(seed)
    r = 2 + 40 * torch.rand(batch, n, generator=g)
    angle = 2 * math.pi * torch.rand(batch, n, generator=g)
    x, z = r * torch.sin(angle), r * torch.cos(angle)
    wall = -4 * torch.rand(batch, n, generator=g)
    y = torch.where(torch.rand(batch, n, generator=g) < 0.5, torch.full_like(x, 1.7), wall)
    cloud = torch.stack([x, y, z], -1)
    G_r = random_yaw_pose(batch, generator=g)
    points = cloud @ G_r[:, :3, :3].transpose(1, 2) + G_r[:, None, :3, 3]
    G_gt = invert(G_r)
    K = K_SYNTH.expand(batch, 3, 3)
    return points, G_gt, K, frustum_labels(points, G_gt, K, SIZE)


def kitti_batch(root, count: int, seed: int = 0) -> dict:
    """``count`` test-split ``same_frame`` samples of the shared real sample, stacked."""
    dataset = KittiOdometry(
        root,
        ["00"],
        split="test",
        pairing="same_frame",
        cameras=[2],
        preprocessing=Preprocessing(num_nodes1=0, num_nodes2=0),
        seed=seed,
    )
    samples = [dataset[i] for i in range(count)]
    keys = ("points", "K", "G_gt", "frustum_label", "grid_label")
    return {key: torch.stack([s[key] for s in samples]) for key in keys}


def paper_solver(**options) -> InverseProjectionSolver:
    """The paper's solver (:data:`PAPER_COST`: its cost, lowest cost wins, no dead zone) with ``options``."""
    return InverseProjectionSolver(**{**PAPER_COST, **options})


def success(result, G_gt) -> torch.Tensor:
    errors = registration_errors(result.pose, G_gt)
    return registration_success(errors["rte"], errors["rre"])
