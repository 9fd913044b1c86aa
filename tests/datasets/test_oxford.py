"""``deepi2p prepare-oxford`` on a tiny raw RobotCar release in the sdk's formats; the Oxford dataset on its output."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from deepi2p.cli.prepare_oxford import main
from deepi2p.datasets import Oxford, OxfordDataModule
from deepi2p.datasets.oxford import OXFORD_K, ROBOTCAR_TO_CV
from deepi2p.datasets.settings import OXFORD_PREPROCESSING
from deepi2p.errors import DatasetError

T0 = 1_400_000_000_000_000  # us
SPEED = 5.0  # m/s along the vehicle's x (forward)
LASER = (1.7, 0.1, -1.2, -0.1, 0.2, 1.5)  # x y z roll pitch yaw of lms_front in the vehicle frame
CAMERA = (0.3, 0.0, -0.5, 0.0, 0.0, 0.05)  # of the stereo camera
SMALL = dict(
    preprocessing=replace(
        OXFORD_PREPROCESSING,
        image_size=(32, 64),
        crop_bottom=16,
        image_scale=1.0,
        num_points=256,
        num_nodes1=16,
        num_nodes2=8,
    )
)
ARGS = ["--accumulation", "8", "--cloud-interval", "2", "--skip-seconds", "1", "--voxel", "0", "--quiet"]


def se3(x, y, z, roll, pitch, yaw) -> np.ndarray:
    """The sdk's build_se3_transform, written out: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    c, s = np.cos, np.sin
    Rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
    Ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
    Rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
    G = np.eye(4)
    G[:3, :3] = Rz @ Ry @ Rx
    G[:3, 3] = x, y, z
    return G


def vehicle(ts) -> np.ndarray:
    """The fixture's vehicle pose at ``ts``: straight ahead at SPEED from T0."""
    return se3(SPEED * (ts - T0) / 1e6, 0, 0, 0, 0, 0)


def make_raw(raw: Path, name: str, seconds: int = 14, brightness: int = 120, tags: str | None = None) -> np.ndarray:
    """Write one raw traversal; returns the world points its scans saw ``(P, 3)``."""
    rng = np.random.default_rng(len(name))
    folder = raw / name
    (folder / "vo").mkdir(parents=True)
    (folder / "lms_front").mkdir()
    (folder / "stereo" / "centre").mkdir(parents=True)
    vo = T0 + np.arange(seconds * 10 + 1) * 100_000
    lines = ["source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw"]
    lines += [f"{vo[k + 1]},{vo[k]},{SPEED * 0.1},0,0,0,0,0" for k in range(len(vo) - 1)]
    (folder / "vo" / "vo.csv").write_text("\n".join(lines) + "\n")

    cameras = T0 + 50_000 + np.arange(seconds * 4 - 1) * 250_000
    (folder / "stereo.timestamps").write_text("".join(f"{ts} 1\n" for ts in cameras))
    for ts in cameras:
        bayer = np.clip(rng.normal(brightness, 20, (64, 96)), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / "stereo" / "centre" / f"{ts}.png"), bayer)

    lidar = T0 + 25_000 + np.arange(seconds * 20 - 1) * 50_000
    (folder / "lms_front.timestamps").write_text("".join(f"{ts} 1\n" for ts in lidar))
    seen = []
    for ts in lidar:
        angle, distance = rng.uniform(-1.5, 1.5, 30), rng.uniform(2, 20, 30)
        scan = np.column_stack([distance * np.cos(angle), distance * np.sin(angle), rng.uniform(0, 1, 30)])
        scan.astype("<f8").tofile(folder / "lms_front" / f"{ts}.bin")
        laser = np.column_stack([scan[:, :2], np.zeros(30), np.ones(30)])
        seen.append((laser @ (vehicle(ts) @ se3(*LASER)).T)[:, :3])
    if tags is not None:
        (folder / "tags.csv").write_text(tags)
    return np.concatenate(seen)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    base = tmp_path_factory.mktemp("oxford")
    raw, out = base / "raw", base / "out"
    (raw / "extrinsics").mkdir(parents=True)
    (raw / "extrinsics" / "lms_front.txt").write_text(" ".join(map(str, LASER)) + "\n")
    (raw / "extrinsics" / "stereo.txt").write_text(" ".join(map(str, CAMERA)) + "\n")
    world = {name: make_raw(raw, name) for name in ("2014-05-19-13-20-57", "2014-06-26-09-24-58")}
    world["dark"] = make_raw(raw, "2014-12-10-18-10-50", seconds=4, brightness=8)
    world["tagged"] = make_raw(raw, "2014-12-16-18-44-24", seconds=4, tags="night,rain\n")
    assert main(["--raw", str(raw), "--out", str(out), *ARGS]) == 0
    return raw, out, world


def test_prepare_writes_the_reference_layout(prepared):
    _, out, world = prepared
    assert (out / "train.txt").read_text() == "2014-05-19-13-20-57\n"
    # two traversals: the last tests, none is left to validate
    assert (out / "test.txt").read_text() == "2014-06-26-09-24-58\n"
    assert (out / "val.txt").read_text() == ""
    assert not (out / "2014-12-10-18-10-50").exists() and not (out / "2014-12-16-18-44-24").exists()

    folder = out / "2014-05-19-13-20-57"
    pc_ts, pc_poses = np.load(folder / "pc_timestamps.npy"), np.load(folder / "pc_poses.npy")
    cam_ts, cam_poses = np.load(folder / "camera_timestamps.npy"), np.load(folder / "camera_poses.npy")
    assert cam_ts[0] >= T0 + 1_000_000  # the first second is left out
    assert len(pc_ts) > 10 and pc_poses.shape == (len(pc_ts), 4, 4) and cam_poses.shape == (len(cam_ts), 4, 4)
    np.testing.assert_allclose(cam_poses[0], np.eye(4), atol=1e-9)
    # Clouds every >= 2 m, poses of the camera at their timestamps.
    assert np.all(np.diff(pc_poses[:, 0, 3]) >= 2.0 - 1e-9)
    np.testing.assert_allclose(pc_poses, cam_poses[np.searchsorted(cam_ts, pc_ts)], atol=1e-9)
    image = cv2.imread(str(folder / "stereo" / "centre" / f"{cam_ts[0]}.jpg"))
    assert image.shape == (64, 96, 3)

    # Every cloud point is a world point the scans saw, seen from the camera at the cloud's time.
    points_world = world["2014-05-19-13-20-57"]
    origin = vehicle(cam_ts[0]) @ se3(*CAMERA)
    for k in (0, len(pc_ts) // 2):
        cloud = np.load(folder / "lms_front" / f"{pc_ts[k]}.npy")
        assert cloud.shape[0] == 4 and cloud.dtype == np.float32
        assert cloud.shape[1] in range(1000, 1400)  # ~2 s of 20 Hz scans of 30 points
        in_robotcar = ROBOTCAR_TO_CV.T[:3, :3] @ cloud[:3].astype(np.float64)
        recovered = (origin @ pc_poses[k])[:3, :3] @ in_robotcar + (origin @ pc_poses[k])[:3, 3:4]
        camera = vehicle(pc_ts[k]) @ se3(*CAMERA)
        np.testing.assert_allclose(origin @ pc_poses[k], camera, atol=1e-6)
        nearest = np.min(np.linalg.norm(points_world[None] - recovered.T[:, None], axis=-1), axis=1)
        assert nearest.max() < 1e-3
        assert np.all(cloud[3] >= 0) and np.all(cloud[3] <= 1)


def test_prepare_resumes_and_rebuilds_only_what_is_missing(prepared):
    raw, out, _ = prepared
    folder = out / "2014-05-19-13-20-57"
    clouds = sorted((folder / "lms_front").glob("*.npy"))
    before = {p: p.stat().st_mtime_ns for p in clouds}
    assert main(["--raw", str(raw), "--out", str(out), *ARGS]) == 0
    assert {p: p.stat().st_mtime_ns for p in clouds} == before
    content = np.load(clouds[3])
    clouds[3].unlink()
    (folder / "pc_poses.npy").unlink()
    assert main(["--raw", str(raw), "--out", str(out), *ARGS]) == 0
    np.testing.assert_array_equal(np.load(clouds[3]), content)
    assert all(p.stat().st_mtime_ns == t for p, t in before.items() if p != clouds[3])
    assert not list(out.rglob("*.tmp"))


def test_prepare_voxel_grid_thins_the_cloud(prepared, tmp_path):
    raw, out, _ = prepared
    args = [a if a != "0" else "2" for a in ARGS]  # --voxel 2
    assert main(["--raw", str(raw), "--out", str(tmp_path), "--traversals", "2014-05-19-13-20-57", *args]) == 0
    name = sorted((tmp_path / "2014-05-19-13-20-57" / "lms_front").iterdir())[0].name
    coarse = np.load(tmp_path / "2014-05-19-13-20-57" / "lms_front" / name)
    fine = np.load(out / "2014-05-19-13-20-57" / "lms_front" / name)
    assert coarse.shape[1] < fine.shape[1] / 2


def test_prepare_user_errors_exit_2_without_traceback(prepared, tmp_path, capsys):
    raw, _, _ = prepared
    assert main(["--out", str(tmp_path)]) == 2
    assert "--raw" in capsys.readouterr().err
    assert main(["--raw", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("deepi2p prepare-oxford: error: ") and "raw folder not found" in err and "Traceback" not in err
    )
    assert main(["--help"]) == 0
    assert "prepare-oxford" in capsys.readouterr().out

    bad = tmp_path / "bad"
    (bad / "extrinsics").mkdir(parents=True)
    for name in ("lms_front.txt", "stereo.txt"):
        (bad / "extrinsics" / name).write_text((raw / "extrinsics" / name).read_text())
    make_raw(bad, "2015-01-01-00-00-00", seconds=6)
    scan = sorted((bad / "2015-01-01-00-00-00" / "lms_front").glob("*.bin"))[40]
    scan.write_bytes(scan.read_bytes()[:-5])
    assert main(["--raw", str(bad), "--out", str(tmp_path / "out"), *ARGS]) == 2
    err = capsys.readouterr().err
    assert f"{scan.name}: " in err and "not a multiple of 24" in err
    assert main(["--raw", str(bad), "--out", str(tmp_path / "out"), "--val", "nope", *ARGS]) == 2


def test_oxford_pairs_are_within_range_and_match_the_poses(prepared):
    _, out, _ = prepared
    dataset = Oxford(out, split="train", **SMALL)
    folder = out / "2014-05-19-13-20-57"
    cam_ts, cam_poses = np.load(folder / "camera_timestamps.npy"), np.load(folder / "camera_poses.npy")
    pc_ts, pc_poses = np.load(folder / "pc_timestamps.npy"), np.load(folder / "pc_poses.npy")
    assert len(dataset) == len(pc_ts)
    for index in range(0, len(dataset), 3):
        s = dataset[index]
        assert s["image"].shape == (3, 32, 64) and s["points"].shape == (256, 3) and s["nodes1"].shape == (16, 3)
        assert s["sequence"] == "2014-05-19-13-20-57" and s["cloud_frame"] == pc_ts[index]
        C = ROBOTCAR_TO_CV
        expected = C @ np.linalg.inv(cam_poses[list(cam_ts).index(s["image_frame"])]) @ pc_poses[index] @ C.T
        np.testing.assert_allclose((s["G_gt"].double() @ s["G_r"].double()).numpy(), expected, atol=1e-4)
        assert np.linalg.norm(expected[:3, 3]) < 10.0
        torch.testing.assert_close(s["G_r"][1, :3], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float32))
    test = Oxford(out, split="test", **SMALL)
    assert {test[i]["sequence"] for i in range(len(test))} == {"2014-06-26-09-24-58"}
    torch.testing.assert_close(test[4]["points"], test[4]["points"])
    assert test[4]["image_frame"] == test[4]["image_frame"]

    module = OxfordDataModule(
        str(out), batch_size=4, num_workers=0, preprocessing=replace(OXFORD_PREPROCESSING, num_points=128)
    )
    module.datasets["train"] = Oxford(out, split="train", preprocessing=replace(SMALL["preprocessing"], num_points=128))
    batch = next(iter(module.train_dataloader()))
    assert batch["points"].shape == (4, 128, 3) and batch["K"].shape == (4, 3, 3)


def write_layout(root: Path, clouds: int = 3, image_size=(960, 1280)) -> Path:
    """A hand-written prepared traversal: the car drives 2 m per cloud along x."""
    folder = root / "t"
    (folder / "lms_front").mkdir(parents=True)
    (folder / "stereo" / "centre").mkdir(parents=True)
    (root / "train.txt").write_text("t\n")
    (root / "val.txt").write_text("t\n")
    (root / "test.txt").write_text("t\n")
    ts = T0 + np.arange(clouds) * 1_000_000
    poses = np.stack([se3(2.0 * k, 0, 0, 0, 0, 0) for k in range(clouds)])
    for name, array in (("pc_timestamps", ts), ("pc_poses", poses), ("camera_timestamps", ts), ("camera_poses", poses)):
        np.save(folder / f"{name}.npy", array)
    rng = np.random.default_rng(0)
    for t in ts:
        np.save(folder / "lms_front" / f"{t}.npy", rng.uniform(-20, 20, (4, 500)).astype(np.float32))
        cv2.imwrite(str(folder / "stereo" / "centre" / f"{t}.jpg"), np.full((*image_size, 3), 90, np.uint8))
    return folder


def test_oxford_default_image_pipeline_and_intrinsics(tmp_path):
    write_layout(tmp_path)
    s = Oxford(tmp_path, split="test", preprocessing=replace(OXFORD_PREPROCESSING, num_points=512))[0]
    assert s["image"].shape == (3, 384, 640)
    # 960 x 1280 -> drop the bottom 160 rows -> x0.5 = 400 x 640 -> centred crop from row 8.
    fx = OXFORD_K[0, 0] * 0.5
    expected = np.array(
        [[fx, 0, (OXFORD_K[0, 2] + 0.5) * 0.5 - 0.5], [0, fx, (OXFORD_K[1, 2] + 0.5) * 0.5 - 0.5 - 8], [0, 0, 1]]
    )
    np.testing.assert_allclose(s["K"].numpy(), expected, atol=1e-4)
    assert s["nodes1"].shape == (128, 3) and s["nodes2"].shape == (64, 3)


def test_oxford_bad_layouts_raise_naming_the_file(tmp_path):
    # a missing root says how to make one
    with pytest.raises(DatasetError, match=r"nowhere: Oxford root folder not found .*deepi2p prepare-oxford"):
        Oxford(tmp_path / "nowhere")
    folder = write_layout(tmp_path)
    np.save(folder / "camera_poses.npy", np.stack([np.eye(4)] * 2))
    with pytest.raises(DatasetError, match=r"camera_poses.npy: shape \(2, 4, 4\), expected \(3, 4, 4\)"):
        Oxford(tmp_path)
    np.save(folder / "camera_poses.npy", np.load(folder / "pc_poses.npy"))
    cloud = sorted((folder / "lms_front").iterdir())[1]
    np.save(cloud, np.zeros((3, 10), np.float32))
    dataset = Oxford(tmp_path, split="val", **SMALL)
    with pytest.raises(DatasetError, match=rf"{cloud.name}: shape \(3, 10\), expected \(4, N\)"):
        dataset[1]
    (folder / "pc_timestamps.npy").unlink()
    with pytest.raises(DatasetError, match=r"pc_timestamps.npy: not found"):
        Oxford(tmp_path)
    (tmp_path / "train.txt").unlink()
    with pytest.raises(DatasetError, match=r"train.txt: traversal list not found"):
        Oxford(tmp_path)
    with pytest.raises(DatasetError, match=r"image .* smaller than the 384x640 crop"):
        write_layout(tmp_path / "small", image_size=(500, 1280))
        Oxford(tmp_path / "small", split="val", preprocessing=replace(OXFORD_PREPROCESSING, num_points=256))[0]


def test_the_deepi2p_command_reaches_prepare_oxford(capsys):
    from deepi2p.cli import main as deepi2p

    assert deepi2p(["prepare-oxford", "--help"]) == 0
    assert "usage: deepi2p prepare-oxford" in capsys.readouterr().out


def test_ins_poses_give_the_clouds_of_vo(prepared, tmp_path):
    raw, out, _ = prepared
    name = "2014-05-19-13-20-57"
    ins_raw = tmp_path / "raw"
    (ins_raw / name).mkdir(parents=True)
    for entry in ("lms_front", "stereo", "lms_front.timestamps", "stereo.timestamps"):
        (ins_raw / name / entry).symlink_to(raw / name / entry)
    (ins_raw / "extrinsics").mkdir()
    for entry in ("lms_front.txt", "stereo.txt"):
        (ins_raw / "extrinsics" / entry).write_text((raw / "extrinsics" / entry).read_text())
    ins_offset = (-0.1, 0.2, -0.3, 0.0, 0.0, 0.0)  # the INS's pose in the vehicle frame
    (ins_raw / "extrinsics" / "ins.txt").write_text(" ".join(map(str, ins_offset)) + "\n")
    (ins_raw / name / "gps").mkdir()
    header = "timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
    header += "velocity_north,velocity_east,velocity_down,roll,pitch,yaw"
    rows = [header]
    for ts in T0 + np.arange(14 * 50 + 1) * 20_000:
        north, east, down = (vehicle(ts) @ se3(*ins_offset))[:3, 3] + [5_735_000.0, 620_000.0, -110.0]
        rows.append(f"{ts},INS_SOLUTION_GOOD,51.7,-1.2,110,{north},{east},{down},30U,5,0,0,0,0,0")
    (ins_raw / name / "gps" / "ins.csv").write_text("\n".join(rows) + "\n")
    assert main(["--raw", str(ins_raw), "--out", str(tmp_path / "out"), *ARGS]) == 0
    vo_clouds = sorted((out / name / "lms_front").iterdir())
    ins_clouds = sorted((tmp_path / "out" / name / "lms_front").iterdir())
    assert [p.name for p in ins_clouds] == [p.name for p in vo_clouds]
    np.testing.assert_allclose(np.load(ins_clouds[5]), np.load(vo_clouds[5]), atol=1e-3)
    np.testing.assert_allclose(
        np.load(tmp_path / "out" / name / "pc_poses.npy"), np.load(out / name / "pc_poses.npy"), atol=1e-6
    )
