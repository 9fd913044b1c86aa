"""KittiRaw on the shared raw drive: checked against ICP of the scans, pykitti and depth between frames; bad input."""

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.utils.data import DataLoader, Subset

from deepi2p.datasets import KittiRaw, KittiRawDataModule, Preprocessing
from deepi2p.datasets.kitti_io import read_velodyne
from deepi2p.errors import DatasetError
from deepi2p.geometry import registration_errors, registration_success
from deepi2p.solvers import InverseProjectionSolver

DATE, DRIVE = "2011_09_26", "2011_09_26_drive_0009_sync"
CONFIG = Path(__file__).resolve().parents[2] / "configs" / "kitti_raw.yaml"


@pytest.fixture(scope="module")
def drive(kitti_raw_drive) -> KittiRaw:
    return KittiRaw(kitti_raw_drive, [DRIVE], split="test", pairing="same_frame")


def velodyne_poses(dataset: KittiRaw) -> np.ndarray:
    """``(F, 4, 4)`` velodyne -> world of the reader's drive."""
    sequence = dataset.sequences[0]
    return sequence.cam0_poses @ sequence.velo_to_cam0


@pytest.mark.parametrize("pairing", ["same_frame", "nearby"])
def test_oracle_labels_through_the_loader_register_the_drives_pairs(kitti_raw_drive, pairing, one_thread):
    module = KittiRawDataModule(
        str(kitti_raw_drive),
        [],
        [],
        [DRIVE],
        pairing=pairing,
        batch_size=6,
        num_workers=0,
        preprocessing=Preprocessing(num_points=4096, num_nodes1=0, num_nodes2=0),
    )
    module.setup("test")
    # every fourth frame: 13 pairs over the drive's 51 frames
    loader = DataLoader(Subset(module.datasets["test"], range(0, 51, 4)), batch_size=7)
    solver = InverseProjectionSolver(dof="2d")
    rte, succeeded = [], []
    for batch in loader:
        result = solver(batch["points"], batch["frustum_label"], batch["K"], (160, 512))
        errors = registration_errors(result.pose, batch["G_gt"])
        rte.append(errors["rte"])
        succeeded.append(registration_success(errors["rte"], errors["rre"]))
    rte, succeeded = torch.cat(rte), torch.cat(succeeded)
    assert len(rte) == 13
    assert succeeded.float().mean() >= 0.98 and rte.median() <= 0.3, (succeeded, rte)


def icp_relative_poses(dataset: KittiRaw, steps: range, starts: range) -> tuple[np.ndarray, np.ndarray]:
    """The relative velodyne poses ``j -> i`` (j = i + k) of the oxts records
    and of Open3D's point-to-plane ICP of the two scans, ``(P, 4, 4)`` each:
    ICP from the identity for k <= 3, beyond from the oxts pose moved by
    1 m and 3 deg (as a coarse prior would be)."""
    from deepi2p.solvers.clouds import open3d, point_cloud

    o3d = open3d()
    poses = velodyne_poses(dataset)
    sequence = dataset.sequences[0]

    def cloud(position: int):
        scan = read_velodyne(dataset.scan_path(sequence, int(sequence.frames[position])))[:, :3]
        near = np.linalg.norm(scan[:, :2], axis=1)
        pc = point_cloud(scan[(near > 3.0) & (near < 40.0)]).voxel_down_sample(0.2)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
        return pc

    clouds = {}
    rng = np.random.default_rng(0)
    oxts, icp = [], []
    for i in starts:
        for k in steps:
            j = i + k
            for p in (i, j):
                if p not in clouds:
                    clouds[p] = cloud(p)
            truth = np.linalg.inv(poses[i]) @ poses[j]
            start = np.eye(4)
            if k > 3:
                axis = rng.normal(size=3)
                start = truth.copy()
                start[:3, :3] = (
                    Rotation.from_rotvec(np.radians(3.0) * axis / np.linalg.norm(axis)).as_matrix() @ truth[:3, :3]
                )
                direction = rng.normal(size=3)
                start[:3, 3] += direction / np.linalg.norm(direction)
            # coarse to fine: from 3 m a street's long walls pull a start
            # several metres short to the right place
            for distance in (3.0, 1.0, 0.3):
                start = o3d.pipelines.registration.registration_icp(
                    clouds[j],
                    clouds[i],
                    distance,
                    start,
                    o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                    o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=40),
                ).transformation
            oxts.append(truth)
            icp.append(np.asarray(start))
    return np.stack(oxts), np.stack(icp)


@pytest.mark.slow
def test_oxts_relative_poses_agree_with_icp_of_the_scans(drive):
    oxts, icp = icp_relative_poses(drive, range(1, 11), range(0, 41, 10))
    difference = np.linalg.inv(icp) @ oxts
    rotation = np.degrees(np.linalg.norm(Rotation.from_matrix(difference[:, :3, :3]).as_rotvec(), axis=1))
    offset = np.abs(icp[:, :3, 3] - oxts[:, :3, 3])
    translation = np.linalg.norm(offset, axis=1)
    assert len(translation) == 50
    assert np.median(rotation) < 0.2 and np.percentile(rotation, 95) < 0.5, np.sort(rotation)
    # along the drive (x) and vertically (z) the records and the scans agree
    # to within 0.1 m / 0.3 m; sideways (y) the records drift by ~3% of
    # the distance driven (0.3-0.4 m over 10 frames, benchmarks/RESULTS.md,
    # "KITTI raw drive"), so the whole offset is held to 0.2 m / 0.5 m
    for axis in (0, 2):
        assert np.median(offset[:, axis]) < 0.1 and np.percentile(offset[:, axis], 95) < 0.3, (
            axis,
            np.sort(offset[:, axis]),
        )
    assert np.median(translation) < 0.2 and np.percentile(translation, 95) < 0.5, np.sort(translation)


def test_poses_and_camera_2_projection_agree_with_pykitti(kitti_raw_drive, drive):
    pykitti = pytest.importorskip("pykitti")
    raw = pykitti.raw(str(kitti_raw_drive), DATE, DRIVE.split("_")[4])
    theirs = np.stack([o.T_w_imu for o in raw.oxts]) @ np.linalg.inv(raw.calib.T_velo_imu)
    ours = velodyne_poses(drive)
    assert len(ours) == len(theirs) == 51
    difference = np.linalg.inv(theirs) @ ours
    assert np.abs(difference[:, :3, 3]).max() < 1e-3
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(difference[:, :3, :3]).as_rotvec(), axis=1)).max() < 0.01
    # pixels of a scan through the raw chain P_rect_02 @ R_rect_00 @ [R|T]
    # (pykitti's T_cam2_velo keeps only the x part of P_rect_02's offset)
    camera = drive.sequences[0].cameras[2]
    scan = read_velodyne(drive.scan_path(drive.sequences[0], 0)).astype(np.float64)
    X = np.hstack([scan[:, :3], np.ones((len(scan), 1))])
    ahead = X[:, 0] > 5.0
    uvw_theirs = (raw.calib.P_rect_20 @ raw.calib.T_cam0_velo @ X[ahead].T).T
    uvw_ours = (camera.K @ (camera.velo_to_cam @ X[ahead].T)[:3]).T
    pixels = lambda uvw: uvw[:, :2] / uvw[:, 2:]  # noqa: E731
    assert np.abs(pixels(uvw_ours) - pixels(uvw_theirs)).max() < 1e-3


def depth_image(points_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], cell: int = 4) -> np.ndarray:
    """The nearest depth per ``cell`` x ``cell`` pixel block of camera-frame
    points ``(P, 3)`` (inf where none projects)."""
    ahead = points_cam[points_cam[:, 2] > 1.0]
    uv = (K @ ahead.T).T
    uv = uv[:, :2] / uv[:, 2:]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < size[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < size[0])
    u, v = (uv[inside] // cell).astype(int).T
    depth = np.full((size[0] // cell + 1, size[1] // cell + 1), np.inf)
    np.minimum.at(depth, (v, u), ahead[inside, 2])
    return depth


@pytest.mark.parametrize("k", [1, 2, 3])
def test_a_scan_moved_by_the_relative_pose_agrees_in_depth_with_the_next_frames(drive, k):
    sequence, camera = drive.sequences[0], drive.sequences[0].cameras[2]

    def in_camera(position: int, G: np.ndarray) -> np.ndarray:
        scan = read_velodyne(drive.scan_path(sequence, int(sequence.frames[position])))[:, :3].astype(np.float64)
        # above the road (the lidar is 1.73 m up): the road looks the same
        # from every frame of a straight drive, whatever the pose
        scan = scan[scan[:, 2] > -1.2]
        return scan @ G[:3, :3].T + G[:3, 3]

    differences = []
    for i in range(0, 51 - k, 5):
        j = i + k
        # scan i into camera 2 of frame j: velodyne i -> camera i -> world -> camera j
        i_to_j = np.linalg.inv(camera.poses[j]) @ camera.poses[i] @ camera.velo_to_cam
        size = (375, 1242)
        moved = depth_image(in_camera(i, i_to_j), camera.K, size)
        own = depth_image(in_camera(j, camera.velo_to_cam), camera.K, size)
        both = np.isfinite(moved) & np.isfinite(own)
        differences.append(np.abs(moved[both] - own[both]))
    differences = np.concatenate(differences)
    assert len(differences) > 1000
    assert np.median(differences) < 0.2, np.median(differences)


def broken_copy(source: Path, tmp_path: Path) -> Path:
    """A copy of the shared drive in ``tmp_path`` made of symbolic links (one
    per file), for a test to break."""
    root = tmp_path / "raw"
    for path in source.rglob("*"):
        if path.is_file():
            target = root / path.relative_to(source)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.symlink_to(path)
    return root


def _missing_oxts(root: Path) -> Path:
    path = root / DATE / DRIVE / "oxts" / "data" / "0000000012.txt"
    path.unlink()
    return path


def _truncated_scan(root: Path) -> Path:
    path = root / DATE / DRIVE / "velodyne_points" / "data" / "0000000007.bin"
    data = path.read_bytes()
    path.unlink()
    path.write_bytes(data[: len(data) // 2 + 5])
    return path


def _no_p_rect_02(root: Path) -> Path:
    path = root / DATE / "calib_cam_to_cam.txt"
    lines = [line for line in path.read_text().splitlines() if not line.startswith("P_rect_02")]
    path.unlink()
    path.write_text("\n".join(lines) + "\n")
    return path


def _no_calibration(root: Path) -> Path:
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        (root / DATE / name).unlink()
    return root / DATE / "calib_cam_to_cam.txt"


BROKEN = {
    "missing oxts record": (_missing_oxts, "oxts record not found"),
    "truncated scan": (_truncated_scan, "not a multiple of 16"),
    "calibration without P_rect_02": (_no_p_rect_02, "no P_rect_02 line"),
    "date folder without calibration": (_no_calibration, "calibration file not found"),
}


@pytest.mark.parametrize("case", BROKEN)
def test_a_broken_drive_is_one_line_naming_the_file_and_exit_2(kitti_raw_drive, tmp_path, capsys, case):
    from deepi2p.cli import main

    root = broken_copy(kitti_raw_drive, tmp_path)
    breaker, problem = BROKEN[case]
    path = breaker(root)
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(CONFIG),
                "--data.init_args.root",
                str(root),
                "--oracle",
                "true",
                "--output",
                str(tmp_path / "out"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(path) in err and problem in err, err
    assert not (tmp_path / "out").exists()


def test_an_extract_drive_is_refused_as_unrectified(kitti_raw_drive, tmp_path, capsys):
    from deepi2p.cli import main

    root = broken_copy(kitti_raw_drive, tmp_path)
    extract = DRIVE.replace("_sync", "_extract")
    (root / DATE / DRIVE).rename(root / DATE / extract)
    assert (
        main(
            [
                "evaluate",
                "--config",
                str(CONFIG),
                "--data.init_args.root",
                str(root),
                "--oracle",
                "true",
                "--data.init_args.test_sequences",
                f"[{extract}]",
                "--output",
                str(tmp_path / "out"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(root / DATE / extract) in err and "unrectified" in err, err


def test_frames_with_an_image_but_no_scan_are_skipped_in_one_warning(kitti_raw_drive, tmp_path, caplog):
    root = broken_copy(kitti_raw_drive, tmp_path)
    for frame in (3, 30):
        (root / DATE / DRIVE / "velodyne_points" / "data" / f"{frame:010d}.bin").unlink()
    with caplog.at_level(logging.WARNING, logger="deepi2p.datasets.kitti_raw"):
        dataset = KittiRaw(root, [DRIVE], split="test", pairing="nearby")
    assert len(dataset) == 49 and 3 not in dataset.sequences[0].frames
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "2 frames with an image but no scan" in warnings[0].getMessage()


def test_a_frame_span_keeps_the_drives_origin_and_a_drive_name_is_checked(kitti_raw_drive, drive):
    span = KittiRaw(kitti_raw_drive, [f"{DRIVE}:10-19"], split="test", pairing="same_frame")
    assert list(span.sequences[0].frames) == list(range(10, 20))
    np.testing.assert_allclose(span.sequences[0].cam0_poses, drive.sequences[0].cam0_poses[10:20])
    with pytest.raises(DatasetError, match="not a raw drive name"):
        KittiRaw(kitti_raw_drive, ["00"], split="test")


def test_register_reads_the_intrinsics_of_a_raw_calibration_file(kitti_raw_drive, drive, tmp_path):
    from deepi2p.registration import read_intrinsics

    calib = kitti_raw_drive / DATE / "calib_cam_to_cam.txt"
    np.testing.assert_array_equal(read_intrinsics(calib, 2), drive.sequences[0].cameras[2].K)
    assert read_intrinsics(calib, 3)[0, 0] == pytest.approx(721.5377)
    broken = _no_p_rect_02(broken_copy(kitti_raw_drive, tmp_path))
    with pytest.raises(DatasetError, match=f"{broken}: no P_rect_02 line"):
        read_intrinsics(broken, 2)
