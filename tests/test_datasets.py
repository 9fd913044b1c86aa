"""KITTI Odometry dataset and the data modules: the real sample in same_frame
mode, tiny generated worlds in the KITTI layout for pairing, accumulation,
caching and every kind of bad input."""

from __future__ import annotations

import logging
import math
from dataclasses import replace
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
    SyntheticDataModule,
    camera_from_calib,
    read_calib,
    read_velodyne,
)

REPO = Path(__file__).resolve().parents[1]

# A small camera for the generated worlds: 140 x 280 images, halved, cropped to 64 x 128.
PRE = Preprocessing(image_size=(64, 128), crop_top=0, image_scale=0.5, num_points=256, num_nodes1=16, num_nodes2=8)
SMALL = dict(preprocessing=PRE, cameras=[2])


def small(**changes) -> dict:
    """SMALL with some of its preprocessing changed."""
    return {**SMALL, "preprocessing": replace(PRE, **changes)}


K_SMALL = np.array([[150.0, 0.0, 140.0], [0.0, 150.0, 70.0], [0.0, 0.0, 1.0]])
# KITTI's velodyne -> camera 0 axes (x forward, y left, z up -> x right, y down, z forward), shifted.
TR = np.array([[0.0, -1.0, 0.0, 0.01], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])


def write_calib(path: Path, P2: bool = True, Tr: bool = True, K: np.ndarray = K_SMALL) -> None:
    P = np.column_stack([K, K @ np.array([0.06, 0.0, 0.0])])
    lines = [f"P0: {' '.join(map(str, np.column_stack([K, np.zeros(3)]).ravel()))}"]
    if P2:
        lines.append(f"P2: {' '.join(map(str, P.ravel()))}")
    if Tr:
        lines.append(f"Tr: {' '.join(map(str, TR.ravel()))}")
    path.write_text("\n".join(lines) + "\n")


def make_world(
    root: Path, sequences=("00",), frames: int = 6, step: float = 1.0, poses: bool = True, K: np.ndarray = K_SMALL
) -> Path:
    """A KITTI-layout world: cam0 drives ``step`` m forward (+z) per frame; each
    scan is points in front of the car with the frame number as reflectance;
    the cameras' intrinsics ``K``."""
    rng = np.random.default_rng(0)
    for name in sequences:
        folder = root / "sequences" / name
        (folder / "velodyne").mkdir(parents=True)
        (folder / "image_2").mkdir()
        write_calib(folder / "calib.txt", K=K)
        for f in range(frames):
            xyz = rng.uniform([2.0, -8.0, -1.5], [30.0, 8.0, 2.0], (400, 3))
            scan = np.column_stack([xyz, np.full(len(xyz), f / 100.0)]).astype(np.float32)
            scan.tofile(folder / "velodyne" / f"{f:06d}.bin")
            image = rng.integers(0, 255, (140, 280, 3), dtype=np.uint8)
            cv2.imwrite(str(folder / "image_2" / f"{f:06d}.png"), image)
        if poses:
            (root / "poses").mkdir(exist_ok=True)
            rows = [np.column_stack([np.eye(3), [0.0, 0.0, step * f]]).ravel() for f in range(frames)]
            np.savetxt(root / "poses" / f"{name}.txt", np.array(rows))
    return root


@pytest.fixture
def world(tmp_path) -> Path:
    return make_world(tmp_path / "kitti")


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


def test_synthetic_datamodule_splits_and_cli_options(tmp_path):
    root = make_world(tmp_path / "synthetic", sequences=("00", "01", "02"), frames=3)
    module = SyntheticDataModule(str(root), num_sequences=3, batch_size=2, num_workers=0)
    # three splits, each its own street grid: the test sequence chooses nothing
    assert module.sequences == {"train": ["00"], "val": ["01"], "test": ["02"]}
    module.prepare_data()  # the world exists: nothing generated
    assert sorted(p.name for p in (root / "sequences").iterdir()) == ["00", "01", "02"]

    from lightning.pytorch.cli import LightningArgumentParser

    parser = LightningArgumentParser()
    parser.add_lightning_class_args(KittiDataModule, "data")
    config = parser.parse_args(["--data.root", "DIR", "--data.pairing", "same_frame"]).data
    assert config.root == "DIR" and config.pairing == "same_frame" and config.train_sequences[0] == "00"
    with pytest.raises(SystemExit):
        parser.parse_args(["--data.root", "DIR", "--data.pairing", "sideways"])


def test_synthetic_datamodule_with_two_sequences_validates_and_tests_on_halves_of_the_last():
    module = SyntheticDataModule("unused", num_sequences=2, frames=10)
    assert module.sequences == {"train": ["00"], "val": ["01:0-4"], "test": ["01:5-9"]}
    # no frame twice, but one street: evaluation is warned, fit refused
    assert module.split_overlaps() == ["val and test share the place of 01"]
    with pytest.raises(DatasetError, match="val and test share the place of 01"):
        module.check_splits("fit")


@pytest.mark.parametrize("config", ["synthetic.yaml", "synthetic_paper.yaml"])
def test_synthetic_configs_validate_and_test_on_different_sequences(config):
    import yaml

    init = yaml.safe_load((REPO / "configs" / config).read_text())["data"]["init_args"]
    module = SyntheticDataModule(**init)
    train, val, test = (set(module.sequences[split]) for split in ("train", "val", "test"))
    assert val and test and not val & test and not (val | test) & train, module.sequences


@pytest.mark.parametrize("config", sorted(p.name for p in (REPO / "configs").glob("*.yaml")))
def test_no_config_chooses_a_checkpoint_by_a_test_metric(config):
    # checkpoints are chosen on validation (or not at all: the demo scores its
    # final weights); a monitor on test/ would select on the test split
    import yaml

    text = (REPO / "configs" / config).read_text()
    monitors = []

    def walk(node):
        if isinstance(node, dict):
            monitors.extend(v for k, v in node.items() if k == "monitor")
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(yaml.safe_load(text))
    assert all(isinstance(m, str) and m.startswith(("val/", "train/")) for m in monitors), monitors
    assert "test/" not in text


@pytest.mark.slow
def test_synthetic_world_is_generated_on_first_use(tmp_path):
    synth = pytest.importorskip("deepi2p.synth")
    if not hasattr(synth, "generate"):
        pytest.skip("deepi2p.synth.generate not available yet")
    module = SyntheticDataModule(str(tmp_path / "world"), num_sequences=3, frames=4, batch_size=2, num_workers=0)
    module.prepare_data()
    module.setup("fit")
    batch = next(iter(module.train_dataloader()))
    assert batch["image"].shape == (2, 3, 160, 512) and batch["points"].shape == (2, 20480, 3)
    assert batch["frustum_label"].float().mean() > 0.01


def test_cache_serves_decoded_samples(world, tmp_path):
    cache = tmp_path / "cache"
    first = KittiOdometry(world, ["00"], split="val", cache_dir=cache, **SMALL)[1]
    assert len(list(cache.rglob("*.npy"))) == 2
    (world / "sequences/00/image_2/000001.png").write_bytes(b"not a png any more")
    (world / "sequences/00/velodyne/000001.bin").write_bytes(b"\0" * 17)
    again = KittiOdometry(world, ["00"], split="val", cache_dir=cache, **SMALL)[1]
    for key in ("image", "points", "grid_label"):
        torch.testing.assert_close(first[key], again[key])


# --- bad input: a DatasetError naming the file, or a logged skip -------------------------


def test_missing_folders_fail_at_construction(tmp_path, world):
    with pytest.raises(DatasetError, match=r"nowhere: KITTI root folder not found .*deepi2p synth"):
        KittiOdometry(tmp_path / "nowhere", ["00"], **SMALL)
    with pytest.raises(DatasetError, match=r"sequences/07: sequence folder not found"):
        KittiOdometry(world, ["07"], **SMALL)
    with pytest.raises(DatasetError, match=r"image_3: image folder not found"):
        KittiOdometry(world, ["00"], **{**SMALL, "cameras": [3]})
    (world / "sequences/00/image_2/000004.png").unlink()
    with pytest.raises(DatasetError, match=r"000004.png: image not found"):
        KittiOdometry(world, ["00"], **SMALL)
    assert len(KittiOdometry(world, ["00"], on_error="skip", pairing="same_frame", **SMALL)) == 5


def test_calib_and_poses_are_checked_at_construction(world):
    write_calib(world / "sequences/00/calib.txt", P2=False)
    with pytest.raises(DatasetError, match=r"calib.txt: no P2 line"):
        KittiOdometry(world, ["00"], **SMALL)
    write_calib(world / "sequences/00/calib.txt", Tr=False)
    with pytest.raises(DatasetError, match=r"calib.txt: no Tr line"):
        KittiOdometry(world, ["00"], **SMALL)
    write_calib(world / "sequences/00/calib.txt")
    poses = world / "poses/00.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(DatasetError, match=r"00.txt: 5 poses for 6 scans"):
        KittiOdometry(world, ["00"], **SMALL)
    assert len(KittiOdometry(world, ["00"], pairing="same_frame", **SMALL)) == 6  # same_frame needs no poses
    poses.unlink()
    with pytest.raises(DatasetError, match=r"00.txt: poses file not found"):
        KittiOdometry(world, ["00"], pairing="nearby", **SMALL)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: p.write_bytes(p.read_bytes()[:-3]), r"000002.bin: \d+ bytes is not a multiple of 16"),
        (lambda p: p.write_bytes(b""), r"000002.bin: empty scan file"),
        (lambda p: np.full((10, 4), np.nan, np.float32).tofile(p), r"000002.bin: 10 of 10 points are NaN"),
        (lambda p: np.full((10, 4), 500.0, np.float32).tofile(p), r"000002.bin: no points within 80.0 m"),
    ],
)
def test_bad_scans_raise_naming_the_file(world, damage, message):
    damage(world / "sequences/00/velodyne/000002.bin")
    dataset = KittiOdometry(world, ["00"], split="val", pairing="same_frame", **SMALL)
    dataset[1]
    with pytest.raises(DatasetError, match=message):
        dataset[2]


def test_bad_images_raise_naming_the_file(world):
    (world / "sequences/00/image_2/000003.png").write_bytes(b"\x89PNG truncated")
    cv2.imwrite(str(world / "sequences/00/image_2/000004.png"), np.zeros((100, 280, 3), np.uint8))
    dataset = KittiOdometry(world, ["00"], split="val", pairing="same_frame", **SMALL)
    with pytest.raises(DatasetError, match=r"000003.png: unreadable image"):
        dataset[3]
    with pytest.raises(
        DatasetError, match=r"000004.png: image 100x280 .* gives 50x140 .* smaller than the 64x128 crop"
    ):
        dataset[4]


def test_skip_mode_logs_and_returns_the_next_sample(world, caplog):
    (world / "sequences/00/velodyne/000002.bin").write_bytes(b"\0" * 20)
    dataset = KittiOdometry(world, ["00"], split="val", pairing="same_frame", on_error="skip", **SMALL)
    with caplog.at_level(logging.WARNING):
        sample = dataset[2]
    assert sample["cloud_frame"] == 3
    assert "000002.bin" in caplog.text


def test_invalid_options_are_rejected(world):
    with pytest.raises(ValueError, match="pairing"):
        KittiOdometry(world, ["00"], pairing="far", **SMALL)
    with pytest.raises(ValueError, match="multiples of 32"):
        KittiOdometry(world, ["00"], **small(image_size=(60, 128)))
    with pytest.raises(ValueError, match="cameras"):
        KittiOdometry(world, ["00"], **{**SMALL, "cameras": [0]})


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


def test_more_nodes_than_points_is_rejected(world):
    with pytest.raises(ValueError, match="128 nodes requested from 100 points"):
        KittiOdometry(world, ["00"], **small(num_points=100, num_nodes1=128))


def test_sequences_written_as_yaml_numbers_are_folder_names(world):
    # unquoted YAML reads 00 and 07 as the integers 0 and 7, 08 as the string "08"
    from deepi2p.build import build

    config = Path(__file__).parents[1] / "configs" / "synthetic.yaml"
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


def test_the_documented_nearby_override_parses_into_the_paper_pairs():
    # configs/synthetic_paper.yaml's header: the nearby pairing with no shift
    # beyond the frames' own offset, given on the command line
    from deepi2p.build import build

    data = build(
        REPO / "configs" / "synthetic_paper.yaml",
        overrides=["--data.init_args.pairing", "nearby", "--data.init_args.augmentation.translation_range", "[0,0,0]"],
        pretrained=False,
    ).data
    assert data.options["pairing"] == "nearby"
    assert data.options["augmentation"].translation_range == (0.0, 0.0, 0.0)
    assert data.options["augmentation"].rotation_range == (
        0.0,
        math.pi,
        0.0,
    )  # the rest of the config's augmentation kept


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


# --- the mirrored-pair augmentation ------------------------------------------------------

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
