"""KittiOdometry: the real sample, pairing, accumulation, caching, frame ranges, draws and augmentation."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from deepi2p.datasets import (
    SAMPLE_KEYS,
    Augmentation,
    DatasetError,
    KittiDataModule,
    KittiOdometry,
    Preprocessing,
    camera_from_calib,
    read_calib,
    read_velodyne,
)
from deepi2p.datasets.kitti import split_sequence
from tests.datasets.helpers import PRE, SMALL, TR, make_world, small


def test_real_sample_same_frame_matches_calib_projection(kitti_sample):
    dataset = KittiOdometry(kitti_sample, ["00"], split="test", pairing="same_frame", cameras=[2])
    assert len(dataset) == 8
    sample = dataset[3]
    assert set(sample) == set(SAMPLE_KEYS)
    assert sample["image"].shape == (3, 160, 512) and sample["image"].dtype == torch.float32
    assert sample["points"].shape == (20480, 3) and sample["features"].shape == (20480, 1)
    assert sample["frustum_label"].dtype == torch.bool and sample["grid_label"].dtype == torch.int64
    assert sample["nodes1"].shape == (128, 3) and sample["nodes2"].shape == (64, 3)
    assert (sample["sequence"], sample["image_frame"], sample["cloud_frame"]) == ("00", 3, 3)

    # Same frame: G_pc_cam = I, so the target undoes the perturbation.
    G_r = sample["G_r"].double()
    torch.testing.assert_close(sample["G_gt"].double() @ G_r, torch.eye(4, dtype=torch.float64), atol=1e-5, rtol=0)

    # K: P2's intrinsics after dropping 50 rows, scaling 375 -> 325 rows -> 162 x 621, centred 160 x 512 crop.
    calib = read_calib(kitti_sample / "sequences/00/calib.txt")
    K2, velo_to_cam = camera_from_calib(calib, 2)
    sx, sy = 621 / 1242, 162 / 325
    expected_K = np.array(
        [
            [K2[0, 0] * sx, 0, (K2[0, 2] + 0.5) * sx - 0.5 - 54],
            [0, K2[1, 1] * sy, (K2[1, 2] - 50 + 0.5) * sy - 0.5 - 1],
            [0, 0, 1],
        ]
    )
    np.testing.assert_allclose(sample["K"].numpy(), expected_K, atol=1e-3)

    # The image is the same crop computed by hand with cv2.
    png = cv2.cvtColor(cv2.imread(str(kitti_sample / "sequences/00/image_2/000003.png")), cv2.COLOR_BGR2RGB)
    expected_image = cv2.resize(png[50:], (621, 162), interpolation=cv2.INTER_LINEAR)[1:161, 54:566]
    np.testing.assert_array_equal((sample["image"] * 255).round().byte().permute(1, 2, 0).numpy(), expected_image)

    # Points undo to scan points seen from camera 2; labels match a plain pinhole projection of them.
    scan = read_velodyne(kitti_sample / "sequences/00/velodyne/000003.bin")
    scan_cam = scan[:, :3] @ velo_to_cam[:3, :3].T + velo_to_cam[:3, 3]
    raw = (sample["points"].double() - G_r[:3, 3]) @ G_r[:3, :3]
    raw = raw.numpy()
    probe = raw[::2048]
    nearest = np.min(np.linalg.norm(scan_cam[None, :, :] - probe[:, None, :], axis=-1), axis=1)
    assert nearest.max() < 1e-3
    assert np.all(np.hypot(raw[:, 0], raw[:, 2]) < 80.0)
    z = raw[:, 2]
    uv = raw[:, :2] / np.maximum(z, 1e-9)[:, None] * np.diag(expected_K)[:2] + expected_K[:2, 2]
    inside = (z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < 512) & (uv[:, 1] >= 0) & (uv[:, 1] < 160)
    labels = sample["frustum_label"].numpy()
    assert (labels != inside).mean() < 1e-3
    assert 0.02 < labels.mean() < 0.5
    cells = np.floor(uv[inside] / 32).astype(int)
    agree = sample["grid_label"].numpy()[inside] == cells[:, 0] + cells[:, 1] * 16
    assert agree.mean() > 0.999
    assert np.all(sample["grid_label"].numpy()[~labels] == -1)


def test_real_sample_translation_stays_in_the_ground_plane(kitti_sample):
    dataset = KittiOdometry(
        kitti_sample,
        ["00"],
        split="train",
        pairing="same_frame",
        cameras=[2],
        preprocessing=Preprocessing(num_nodes1=0, num_nodes2=0),
    )
    for index in range(3):
        G_r = dataset[index]["G_r"]
        torch.testing.assert_close(G_r[1, :3], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float32))
        assert G_r[1, 3] == 0 and G_r[0, 3].abs() <= 10 and G_r[2, 3].abs() <= 10
    assert dataset[0]["nodes1"].shape == (0, 3)


def test_evaluation_draws_are_fixed_per_index_training_draws_are_not(world):
    val = KittiOdometry(world, ["00"], split="val", **SMALL)
    a, b = val[2], val[2]
    for key in ("points", "G_r", "G_gt", "grid_label", "image", "nodes1"):
        torch.testing.assert_close(a[key], b[key])
    assert a["image_frame"] == b["image_frame"]
    assert not torch.equal(val[1]["G_r"], a["G_r"])
    train = KittiOdometry(world, ["00"], split="train", **SMALL)
    assert not torch.equal(train[2]["G_r"], train[2]["G_r"])


def test_nearby_pairs_follow_the_poses(world):
    dataset = KittiOdometry(world, ["00"], split="train", pairing="nearby", max_translation=2.5, **SMALL)
    calib = read_calib(world / "sequences/00/calib.txt")
    _, velo_to_cam = camera_from_calib(calib, 2)
    cam0_to_cam = velo_to_cam @ np.linalg.inv(np.vstack([TR, [0, 0, 0, 1]]))
    pairs = set()
    for _ in range(6):
        for index in range(len(dataset)):
            s = dataset[index]
            i, j = s["cloud_frame"], s["image_frame"]
            pairs.add(j - i)
            # cam0 moves +z by one metre per frame: camera c of i seen from camera c of j.
            pose = lambda f: np.column_stack([np.eye(3), [0, 0, f]])  # noqa: E731
            cam = lambda f: np.vstack([pose(f), [0, 0, 0, 1]]) @ np.linalg.inv(cam0_to_cam)  # noqa: E731
            expected = np.linalg.inv(cam(j)) @ cam(i)
            got = (s["G_gt"].double() @ s["G_r"].double()).numpy()
            np.testing.assert_allclose(got, expected, atol=1e-5)
            torch.testing.assert_close(
                s["G_r"][:3, 3], torch.zeros(3, dtype=torch.float32)
            )  # nearby: rotation only by default
    assert pairs <= {-2, -1, 0, 1, 2} and len(pairs) > 1


def test_accumulation_merges_neighbour_scans_in_the_frame_of_the_cloud(tmp_path):
    root = make_world(tmp_path / "acc", frames=4)
    dataset = KittiOdometry(
        root, ["00"], split="test", pairing="same_frame", accumulation_offsets=[-1, 1, 5], **small(num_points=1200)
    )
    s = dataset[1]
    frames = np.unique(np.round(s["features"].numpy()[:, 0] * 100).astype(int))
    assert frames.tolist() == [0, 1, 2]  # offset 5 is past the end
    # A point of scan 2 seen from frame 1's camera: one metre farther along z than in frame 2's own.
    scan2 = read_velodyne(root / "sequences/00/velodyne/000002.bin")
    _, velo_to_cam = camera_from_calib(read_calib(root / "sequences/00/calib.txt"), 2)
    own = scan2[:, :3] @ velo_to_cam[:3, :3].T + velo_to_cam[:3, 3]
    G_r = s["G_r"].double()
    raw = ((s["points"].double() - G_r[:3, 3]) @ G_r[:3, :3]).numpy()
    from_2 = raw[np.isclose(s["features"].numpy()[:, 0], 0.02)]
    nearest = np.min(np.linalg.norm((own + [0, 0, 1.0])[None] - from_2[:, None], axis=-1), axis=1)
    assert len(from_2) > 0 and nearest.max() < 1e-4


def test_short_clouds_repeat_points_and_voxels_average(tmp_path):
    root = make_world(tmp_path / "short", frames=2)
    dataset = KittiOdometry(root, ["00"], split="test", pairing="same_frame", **small(num_points=1000))
    s = dataset[0]
    assert s["points"].shape == (1000, 3)
    assert len(torch.unique(s["points"], dim=0)) == 400
    voxels = KittiOdometry(root, ["00"], split="test", pairing="same_frame", **small(num_points=100, voxel_size=50.0))
    assert len(torch.unique(voxels[0]["points"], dim=0)) < 10


def test_collate_and_datamodule_batches(world):
    dataset = KittiOdometry(world, ["00"], split="val", **SMALL)
    batch = next(iter(DataLoader(dataset, batch_size=3)))
    assert batch["points"].shape == (3, 256, 3) and batch["image"].shape == (3, 3, 64, 128)
    assert batch["K"].shape == (3, 3, 3) and batch["nodes2"].shape == (3, 8, 3)
    assert batch["sequence"] == ["00", "00", "00"] and batch["cloud_frame"].tolist() == [0, 1, 2]

    module = KittiDataModule(
        str(world),
        pairing="same_frame",
        train_sequences=["00"],
        val_sequences=["00:0-2"],
        test_sequences=["00:3-5"],
        cameras=[2],
        preprocessing=Preprocessing(num_points=128),
        batch_size=4,
        num_workers=0,
    )
    with pytest.warns(UserWarning, match="share frames of 00"):  # one folder's frames: fit would refuse
        module.setup("validate")
    assert set(module.datasets) == {"val"}
    # the module keeps KITTI's image defaults, too large for this world's 140-row images
    with pytest.raises(DatasetError, match="smaller than the 160x512 crop"):
        next(iter(module.train_dataloader()))


def test_cache_serves_decoded_samples(world, tmp_path):
    cache = tmp_path / "cache"
    first = KittiOdometry(world, ["00"], split="val", cache_dir=cache, **SMALL)[1]
    assert len(list(cache.rglob("*.npy"))) == 2
    (world / "sequences/00/image_2/000001.png").write_bytes(b"not a png any more")
    (world / "sequences/00/velodyne/000001.bin").write_bytes(b"\0" * 17)
    again = KittiOdometry(world, ["00"], split="val", cache_dir=cache, **SMALL)[1]
    for key in ("image", "points", "grid_label"):
        torch.testing.assert_close(first[key], again[key])


def test_full_3d_augmentation_tilts_the_cloud(world):
    dataset = KittiOdometry(
        world,
        ["00"],
        split="train",
        pairing="same_frame",
        augmentation=Augmentation(rotation_range=(0.3, math.pi, 0.3)),
        **SMALL,
    )
    assert not torch.allclose(dataset[0]["G_r"][1, :3], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float32))


def test_loader_workers_draw_different_augmentations(world):
    dataset = KittiOdometry(world, ["00"], split="train", pairing="same_frame", **SMALL)
    loader = DataLoader(dataset, batch_size=1, sampler=[0, 0, 0, 0], num_workers=2)
    rotations = [batch["G_r"][0] for batch in loader]
    assert len({tuple(G.flatten().tolist()) for G in rotations}) == 4


def test_sequences_written_as_yaml_numbers_are_folder_names(world):
    # unquoted YAML reads 00 and 07 as the integers 0 and 7, 08 as the string "08"
    from deepi2p.build import build

    config = Path(__file__).parents[2] / "configs" / "synthetic.yaml"
    built = build(config, overrides=["--data.init_args.test_sequences", "[00, 07, 08, 10]"], pretrained=False)
    assert built.data.sequences["test"] == ["00", "07", "08", "10"]
    from deepi2p.datasets.kitti import sequence_names

    with pytest.raises(ValueError, match="folder name"):
        sequence_names([True])
    # the dataset itself takes numbers too: the same frames as its folder name
    assert (
        len(KittiOdometry(world, [0], split="val", **SMALL))
        == len(KittiOdometry(world, ["00"], split="val", **SMALL))
        > 0
    )


@pytest.mark.parametrize("yaw_range", [math.pi, 0.5])
def test_training_yaws_cover_their_range_uniformly(world, yaw_range):
    # the augmentation's yaw (read off G_r) is uniform on [-range, range]: a
    # G_r that never turns, or turns over a tenth of the range, fails here
    from scipy.stats import kstest

    from deepi2p.geometry import pose_yaw

    dataset = KittiOdometry(
        world,
        ["00"],
        split="train",
        pairing="same_frame",
        **SMALL,
        augmentation=Augmentation(rotation_range=(0.0, yaw_range, 0.0), translation_range=(10.0, 0.0, 10.0)),
    )
    torch.manual_seed(0)
    samples = [dataset[i % len(dataset)] for i in range(300)]
    yaws = torch.stack([pose_yaw(s["G_r"].double()) for s in samples]).numpy()
    assert kstest(yaws, "uniform", args=(-yaw_range, 2 * yaw_range)).pvalue > 0.01
    shifts = torch.stack([s["G_r"][:3, 3] for s in samples]).numpy()
    assert kstest(shifts[:, 0], "uniform", args=(-10.0, 20.0)).pvalue > 0.01 and np.abs(shifts[:, 1]).max() < 1e-6
    # the labels are those of the rotated cloud: projected with G_gt, which
    # undoes G_r, each point lands where its unrotated twin does
    from deepi2p.geometry import frustum_labels, invert, transform_points

    for s in samples[:20]:
        labels = frustum_labels(s["points"][None], s["G_gt"][None], s["K"][None], PRE.image_size)[0]
        assert torch.equal(labels, s["frustum_label"])
        unrotated = transform_points(invert(s["G_r"].double()), s["points"].double()).float()
        assert torch.equal(frustum_labels(unrotated[None], torch.eye(4)[None], s["K"][None], PRE.image_size)[0], labels)


def test_image_cache_decodes_each_image_once_and_changes_no_sample(world, monkeypatch):
    from deepi2p.datasets import kitti

    reads = []
    read_image = kitti.read_image
    monkeypatch.setattr(kitti, "read_image", lambda path: reads.append(path) or read_image(path))
    plain = KittiOdometry(world, ["00"], split="test", pairing="same_frame", **SMALL)
    cached = KittiOdometry(world, ["00"], split="test", pairing="same_frame", **small(image_cache_mb=1.0))
    expected = [plain[i] for i in range(len(plain))]
    assert len(reads) == len(plain)
    reads.clear()
    for _ in range(2):
        for i, sample in enumerate(expected):
            got = cached[i]
            assert torch.equal(got["image"], sample["image"]) and torch.equal(got["K"], sample["K"])
    assert len(reads) == len(plain)  # the second pass read nothing
    # the cache holds what fits: a budget of one image decodes the others every time
    one = 1.5 * (70 * 140 * 3) / 2**20  # 140 x 280 images halved: 29400 bytes each
    tight = KittiOdometry(world, ["00"], split="test", pairing="same_frame", **small(image_cache_mb=one))
    reads.clear()
    for _ in range(2):
        for i in range(len(tight)):
            tight[i]
    assert len(reads) == 2 * len(tight) - 1
    with pytest.raises(ValueError, match="image_cache_mb"):
        Preprocessing(image_cache_mb=-1)


def test_eval_draws_score_each_frame_under_several_fixed_perturbations(world):
    once = KittiOdometry(world, ["00"], split="test", pairing="same_frame", **SMALL)
    thrice = KittiOdometry(world, ["00"], split="test", pairing="same_frame", draws=3, **SMALL)
    n = len(once)
    assert len(thrice) == 3 * n
    copies = [thrice[i] for i in (1, 1 + n, 1 + 2 * n)]
    assert {c["cloud_frame"] for c in copies} == {once[1]["cloud_frame"]}
    assert torch.equal(copies[0]["G_r"], once[1]["G_r"])  # the first copy is the one-draw split
    assert not torch.allclose(copies[1]["G_r"], copies[0]["G_r"]) and not torch.allclose(
        copies[2]["G_r"], copies[1]["G_r"]
    )
    assert torch.equal(thrice[1 + n]["G_r"], copies[1]["G_r"])  # each copy's draw is fixed
    data = KittiDataModule(
        str(world),
        pairing="same_frame",
        train_sequences=["00"],
        val_sequences=["00:0-2"],
        test_sequences=["00:3-5"],
        num_workers=0,
        eval_draws=2,
        **SMALL,
    )
    with pytest.warns(UserWarning, match="share"):
        data.setup()
    # val and test hold half the frames each, twice
    assert len(data.datasets["train"]) == n and len(data.datasets["val"]) == len(data.datasets["test"]) == 2 * (n // 2)
    with pytest.raises(ValueError, match="draws"):
        KittiOdometry(world, ["00"], split="test", draws=0, **SMALL)


def test_a_sequence_name_selects_a_frame_range(tiny_world):
    assert split_sequence("00") == ("00", None)
    assert split_sequence("07:2-4") == ("07", (2, 4))
    for bad in ("00:4-2", "00:x-3", ":1-2", "00:3"):
        with pytest.raises(ValueError, match="NAME:FIRST-LAST"):
            split_sequence(bad)
    settings = dict(
        pairing="same_frame",
        cameras=[2],
        preprocessing=Preprocessing(
            num_points=256, image_size=(32, 64), image_scale=0.25, crop_top=0, num_nodes1=16, num_nodes2=8
        ),
        augmentation=Augmentation(translation_range=(1.0, 0.0, 1.0)),
    )
    part = KittiOdometry(tiny_world, ["00:1-3"], split="test", **settings)
    assert len(part) == 3 and [int(f) for f in part.sequences[0].frames] == [1, 2, 3]
    assert len(KittiOdometry(tiny_world, ["00"], split="test", **settings)) == 6
    with pytest.raises(DatasetError, match="no frames 40..50"):
        KittiOdometry(tiny_world, ["00:40-50"], split="test", **settings)
