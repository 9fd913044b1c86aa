"""The tilt augmentation: the cloud turned about the camera's x and z axes in G_r, labels and the untilted draw kept."""

from __future__ import annotations

import math

import pytest
import torch

from deepi2p.datasets import Augmentation, KittiOdometry
from deepi2p.errors import SettingError
from deepi2p.geometry import invert, transform_points
from tests.datasets.helpers import make_world, small

EXACT = {"point_jitter": 0.0, "color_jitter": (0.0, 0.0, 0.0, 0.0)}


def draws(root, split: str, tilt: float) -> list[dict]:
    dataset = KittiOdometry(
        root, ["00"], split=split, pairing="same_frame", augmentation=Augmentation(**EXACT, tilt=tilt), **small()
    )
    torch.manual_seed(0)
    return [dataset[i] for i in range(len(dataset))]


def test_a_tilted_training_cloud_is_the_untilted_draw_turned_about_the_camera(tmp_path):
    root = make_world(tmp_path / "kitti", frames=3)
    turned = []
    for plain, tilted in zip(draws(root, "train", 0.0), draws(root, "train", 5.0)):
        # the same yaw, translation and points, the same labels; the camera sees the same points
        assert torch.equal(plain["grid_label"], tilted["grid_label"])
        camera = transform_points(tilted["G_gt"], tilted["points"])
        assert torch.allclose(camera, transform_points(plain["G_gt"], plain["points"]), atol=1e-3)
        # G_r's rotation, seen from the untilted draw: a turn about the camera's x and z axes of at most 5 deg
        change = (invert(plain["G_r"].double()) @ tilted["G_r"].double())[:3, :3]
        x, z = math.asin(float(change[2, 1])), math.atan2(float(change[1, 0]), float(change[0, 0]))
        cx, sx, cz, sz = math.cos(x), math.sin(x), math.cos(z), math.sin(z)
        expected = torch.tensor([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]], dtype=torch.float64) @ torch.tensor(
            [[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=torch.float64
        )
        assert torch.allclose(change, expected, atol=1e-6) and max(abs(x), abs(z)) <= math.radians(5) + 1e-6
        turned.append(math.degrees(abs(x) + abs(z)))
    assert max(turned) > 1.0
    # validation and test pairs are never tilted
    for plain, tilted in zip(draws(root, "val", 0.0), draws(root, "val", 5.0)):
        assert torch.equal(plain["points"], tilted["points"]) and torch.equal(plain["G_gt"], tilted["G_gt"])
    with pytest.raises(SettingError, match="tilt must be in"):
        Augmentation(tilt=-1.0)
