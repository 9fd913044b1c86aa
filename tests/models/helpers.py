"""What the model tests share: a tiny DeepI2P, its parts, and random batches labelled by geometry."""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader

from deepi2p.geometry import frustum_labels, grid_labels, invert, random_yaw_pose, transform_points
from deepi2p.models import AttentionFusion, Decoder, NoFusion, ResNetEncoder, SONetEncoder
from deepi2p.tasks import DeepI2P

IMAGE_SIZE = (32, 64)


def make_batch(B: int = 2, N: int = 1024, seed: int = 0, image_size=IMAGE_SIZE) -> dict[str, torch.Tensor]:
    """Random points around a camera at a known pose, labelled by geometry."""
    g = torch.Generator().manual_seed(seed)
    H, W = image_size
    K = torch.tensor([[W / 2, 0.0, W / 2], [0.0, W / 2, H / 2], [0.0, 0.0, 1.0]]).expand(B, 3, 3).clone()
    G = random_yaw_pose(B, translation_range=(5.0, 0.0, 5.0), generator=g)
    cam = torch.stack(
        [
            torch.rand(B, N, generator=g) * 40 - 20,
            torch.rand(B, N, generator=g) * 4 - 2,
            torch.rand(B, N, generator=g) * 40 - 20,
        ],
        -1,
    )
    points = transform_points(invert(G), cam)
    return {
        "image": torch.rand(B, 3, H, W, generator=g),
        "points": points,
        "features": torch.rand(B, N, 1, generator=g),
        "K": K,
        "G_gt": G,
        "frustum_label": frustum_labels(points, G, K, image_size),
        "grid_label": grid_labels(points, G, K, image_size),
    }


def tiny_parts(fusion: str = "attention") -> dict:
    return {
        "point_encoder": SONetEncoder(num_nodes=(32, 16), k=8, channels=(16, 32, 64)),
        "image_encoder": ResNetEncoder("resnet18", channels=(32, 64, 64)),
        "fusion": AttentionFusion(IMAGE_SIZE, (16, 32), 64, hidden=32) if fusion == "attention" else NoFusion(),
        "decoder": Decoder((16, 32, 64), (32, 64, 64), channels=(64, 32, 32), k_interp=3),
    }


def tiny_model(**kwargs) -> DeepI2P:
    return DeepI2P(**tiny_parts(kwargs.pop("fusion", "attention")), image_size=IMAGE_SIZE, **kwargs)


def _loader(batch, repeat=1):
    # batch_size=None: the loader yields the ready-made batch dicts as they are.
    return DataLoader([batch] * repeat, batch_size=None)
