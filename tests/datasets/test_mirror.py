"""The mirrored-pair augmentation: each point where it projects, the unmirrored draw in a mirror, one coin."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from deepi2p.datasets import SAMPLE_KEYS, Augmentation, KittiOdometry, camera_from_calib, read_calib, read_velodyne
from tests.datasets.helpers import K_SMALL, PRE, SMALL, make_world, small

# a mirror probability above 0 that never comes up: its coin is drawn as mirror=1.0's is
NEVER = 1e-300


def test_a_mirrored_sample_shows_each_point_where_it_projects(tmp_path):
    from deepi2p.geometry import grid_labels, project_points_masked, transform_points

    # Every stored pixel holds its own column (red + 256 green) and row (blue), every
    # scan point its index (reflectance / 1000); unscaled images keep the pixels whole.
    # The principal point is far left of centre (column 40 of 280): a mirror that
    # forgot it would show each point 47 pixels away or more, whatever the crop.
    K = K_SMALL.copy()
    K[0, 2] = 40.0
    root = make_world(tmp_path / "coordinates", frames=2, K=K)
    rows, columns = np.mgrid[0:140, 0:280]
    coordinates = np.stack([columns % 256, columns // 256, rows], -1).astype(np.uint8)
    for f in range(2):
        cv2.imwrite(str(root / f"sequences/00/image_2/{f:06d}.png"), cv2.cvtColor(coordinates, cv2.COLOR_RGB2BGR))
        scan = read_velodyne(root / f"sequences/00/velodyne/{f:06d}.bin")
        scan[:, 3] = np.arange(len(scan)) / 1000
        scan.tofile(root / f"sequences/00/velodyne/{f:06d}.bin")
    _, velo_to_cam = camera_from_calib(read_calib(root / "sequences/00/calib.txt"), 2)
    H, W = PRE.image_size
    # unmirrored, the same check holds: pixel u's centre at u is the convention of K (scale_intrinsics)
    for mirror in (1.0, 0.0):
        exact = Augmentation(point_jitter=0.0, color_jitter=(0.0, 0.0, 0.0, 0.0), mirror=mirror)
        dataset = KittiOdometry(
            root,
            ["00"],
            split="train",
            pairing="same_frame",
            augmentation=exact,
            **small(image_scale=1.0, num_points=400),
        )
        torch.manual_seed(0)
        for index in range(len(dataset)):
            s = dataset[index]
            uv, front = project_points_masked(transform_points(s["G_gt"], s["points"]), s["K"])
            assert torch.equal(s["grid_label"], grid_labels(s["points"], s["G_gt"], s["K"], PRE.image_size))
            # where each point truly is in the stored image, from its scan and the calibration
            scan = read_velodyne(root / f"sequences/00/velodyne/{s['cloud_frame']:06d}.bin")
            xyz = (
                scan[np.round(s["features"].numpy()[:, 0] * 1000).astype(int), :3] @ velo_to_cam[:3, :3].T
                + velo_to_cam[:3, 3]
            )
            truth = xyz[:, :2] / xyz[:, 2:] * np.diag(K)[:2] + K[:2, 2]
            pixel = uv.round().long()
            shown = front & (pixel[:, 0] >= 0) & (pixel[:, 0] < W) & (pixel[:, 1] >= 0) & (pixel[:, 1] < H)
            shown &= torch.from_numpy(np.all(np.abs(truth % 1 - 0.5) > 1e-3, 1))  # no rounding tie
            assert shown.sum() > 10
            seen = (s["image"][:, pixel[shown, 1], pixel[shown, 0]] * 255).round().long()
            np.testing.assert_array_equal(seen[0] + 256 * seen[1], np.round(truth[shown.numpy(), 0]))
            np.testing.assert_array_equal(seen[2], np.round(truth[shown.numpy(), 1]))


def test_a_mirrored_sample_is_its_unmirrored_draw_seen_in_a_mirror(tmp_path):
    from deepi2p.geometry import project_points_masked, rotation_about_y, transform_points

    root = make_world(tmp_path / "turning", frames=4)
    # a drive that turns and drifts sideways: the pose between two frames does not commute with the mirror
    turns = rotation_about_y(torch.arange(4, dtype=torch.float64) * 0.1).numpy()
    np.savetxt(
        root / "poses/00.txt", np.array([np.column_stack([turns[f], [0.4 * f, 0.0, f]]).ravel() for f in range(4)])
    )
    (root / "sequences/00/depth_2").mkdir()
    rng = np.random.default_rng(1)
    for f in range(4):
        cv2.imwrite(
            str(root / f"sequences/00/depth_2/{f:06d}.png"), rng.integers(1, 20000, (140, 280), dtype=np.uint16)
        )
    options = dict(split="train", pairing="nearby", depth=True, context_offsets=[1], **SMALL)
    mirrored = KittiOdometry(root, ["00"], augmentation=Augmentation(mirror=1.0), **options)
    plain = KittiOdometry(root, ["00"], augmentation=Augmentation(mirror=NEVER), **options)
    W, columns = PRE.image_size[1], PRE.image_size[1] // 32
    S = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    for index in range(len(plain)):
        torch.manual_seed(index)
        m = mirrored[index]
        torch.manual_seed(index)
        p = plain[index]
        assert (m["image_frame"], m["cloud_frame"]) == (p["image_frame"], p["cloud_frame"])
        for key in ("image", "depth", "context_images"):
            assert torch.equal(m[key], p[key].flip(-1)), key
        flipped_K = p["K"].clone()
        flipped_K[0, 2] = W - 1 - flipped_K[0, 2]
        torch.testing.assert_close(m["K"], flipped_K)
        assert torch.equal(m["G_r"], p["G_r"]) and torch.equal(m["features"], p["features"])
        assert (m["nodes1"][:, None] == m["points"][None]).all(-1).any(1).all()  # the nodes of the mirrored points
        torch.testing.assert_close(m["context_poses"], S @ p["context_poses"] @ S)
        # in the image's camera frame: x negated
        seen_m, seen_p = transform_points(m["G_gt"], m["points"]), transform_points(p["G_gt"], p["points"])
        torch.testing.assert_close(seen_m, seen_p * torch.tensor([-1.0, 1.0, 1.0]), atol=1e-4, rtol=0)
        uv_m, _ = project_points_masked(seen_m, m["K"])
        uv_p, _ = project_points_masked(seen_p, p["K"])
        torch.testing.assert_close(uv_m, torch.stack([W - 1 - uv_p[:, 0], uv_p[:, 1]], -1), atol=1e-3, rtol=0)
        # The labels take pixel u to span [u, u + 1) (floor), K puts its centre at u:
        # so a label moves one pixel under the mirror. The same frustum but in a
        # pixel-wide strip at each side; grid columns flipped but in the last pixel
        # column of a cell.
        u = uv_p[:, 0]
        strip = ((u > -1 - 1e-3) & (u < 1e-3)) | ((u > W - 1 - 1e-3) & (u < W + 1e-3))
        assert torch.equal(m["frustum_label"][~strip], p["frustum_label"][~strip])
        both = m["frustum_label"] & p["frustum_label"] & (u % 32 < 31 - 1e-3)
        assert both.sum() > 10
        cell = p["grid_label"][both]
        assert torch.equal(m["grid_label"][both], columns - 1 - cell % columns + cell // columns * columns)


def test_the_mirror_coin_is_the_only_draw_it_adds(world, monkeypatch):
    # mirror=0 draws no coin: one draw ahead (the same-frame pairing draws no pair
    # before the coin), it is a dataset whose coin never comes up
    plain = KittiOdometry(
        world, ["00"], split="train", pairing="same_frame", augmentation=Augmentation(mirror=0.0), **SMALL
    )
    never = KittiOdometry(
        world, ["00"], split="train", pairing="same_frame", augmentation=Augmentation(mirror=NEVER), **SMALL
    )
    generator = plain._generator

    def one_ahead(index: int) -> np.random.Generator:
        rng = generator(index)
        rng.random()
        return rng

    monkeypatch.setattr(plain, "_generator", one_ahead)
    for index in range(3):
        torch.manual_seed(index)
        a = plain[index]
        torch.manual_seed(index)
        b = never[index]
        for key in SAMPLE_KEYS:
            assert torch.equal(a[key], b[key]) if isinstance(a[key], torch.Tensor) else a[key] == b[key], key


def test_evaluation_samples_are_never_mirrored(world):
    for split in ("val", "test"):
        mirrored = KittiOdometry(world, ["00"], split=split, augmentation=Augmentation(mirror=1.0), **SMALL)
        plain = KittiOdometry(world, ["00"], split=split, **SMALL)
        for key in ("image", "K", "points", "G_gt", "grid_label", "nodes1"):
            assert torch.equal(mirrored[1][key], plain[1][key]), (split, key)


@pytest.mark.parametrize("mirror", [1.5, -0.1, math.nan])
def test_mirror_is_a_probability(mirror):
    with pytest.raises(ValueError, match="mirror"):
        Augmentation(mirror=mirror)
