"""The synthetic world as rendered: KITTI's layout and heights, camera/lidar agreement, poses, layouts, boxes."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import cv2
import numpy as np
import pytest

from deepi2p.datasets.kitti_io import camera_from_calib, read_calib, read_poses, read_velodyne
from deepi2p.synth import Density, SynthConfig, build_world, generate, render_frame, writer
from deepi2p.synth.raycast import Rays, cast, surface
from deepi2p.synth.route import drive
from deepi2p.synth.scene import Material, Road, _Builder, street_grid
from deepi2p.synth.sensors import KITTI_TR

TINY = SynthConfig(width=160, height=48, beams=16, columns=128)


@pytest.fixture(scope="module")
def kitti_world(tmp_path_factory) -> Path:
    """Two sequences of three frames at the default (KITTI) sensor sizes."""
    return generate(tmp_path_factory.mktemp("synth") / "world", sequences=2, frames=3, seed=7, progress=False)


def test_writes_exactly_the_kitti_layout(kitti_world):
    assert sorted(p.name for p in kitti_world.iterdir()) == ["poses", "sequences", "synth.json"]
    for seq in ("00", "01"):
        folder = kitti_world / "sequences" / seq
        assert sorted(p.name for p in folder.iterdir()) == ["calib.txt", "image_2", "velodyne"]
        assert sorted(p.name for p in (folder / "velodyne").iterdir()) == ["000000.bin", "000001.bin", "000002.bin"]
        assert sorted(p.name for p in (folder / "image_2").iterdir()) == ["000000.png", "000001.png", "000002.png"]
        calib = read_calib(folder / "calib.txt")
        assert list(calib) == ["P0", "P1", "P2", "P3", "Tr"]
        np.testing.assert_allclose(calib["Tr"], KITTI_TR, atol=1e-12)
        # Camera 2 sits ~6 cm left of camera 0: a small positive offset in P2's 4th column.
        assert 40 < calib["P2"][0, 3] < 50 and calib["P0"][0, 3] == 0
        poses = read_poses(kitti_world / "poses" / f"{seq}.txt")
        assert poses.shape == (3, 4, 4)
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
        # cam0 looks along +z: driving forward moves it mostly along the first pose's z axis.
        step = poses[1, :3, 3] - poses[0, :3, 3]
        assert 0.85 < np.linalg.norm(step) < 1.15 and step[2] > 0.8
        image = cv2.imread(str(folder / "image_2" / "000000.png"), cv2.IMREAD_UNCHANGED)
        assert image.shape == (376, 1241, 3) and image.dtype == np.uint8
        scan = read_velodyne(folder / "velodyne" / "000000.bin")
        assert 35_000 < len(scan) < 64 * 1024
        assert 0.0 <= scan[:, 3].min() and scan[:, 3].max() <= 1.0 and 0.1 < scan[:, 3].mean() < 0.35
        assert np.linalg.norm(scan[:, :3], axis=1).max() <= 120.5
        # The road plane is 1.73 m below the lidar.
        assert abs(np.median(scan[scan[:, 2] < -1.0, 2]) + 1.73) < 0.1


def test_scan_points_project_onto_the_object_they_hit(kitti_world):
    for sequence in range(2):
        world = build_world(7, sequence, 3)
        folder = kitti_world / "sequences" / f"{sequence:02d}"
        K, T_cam_velo = camera_from_calib(read_calib(folder / "calib.txt"))
        for index in range(3):
            frame = render_frame(world, index)
            scan = read_velodyne(folder / "velodyne" / f"{index:06d}.bin")
            assert scan.tobytes() == frame.scan.tobytes()  # the written scan is this frame's
            png = cv2.imread(str(folder / "image_2" / f"{index:06d}.png"))[..., ::-1]
            assert np.array_equal(png, frame.image)
            cam = scan[:, :3] @ T_cam_velo[:3, :3].T + T_cam_velo[:3, 3]
            z = cam[:, 2]
            u = np.round(K[0, 0] * cam[:, 0] / z + K[0, 2]).astype(int)
            v = np.round(K[1, 1] * cam[:, 1] / z + K[1, 2]).astype(int)
            inside = (z > 0.1) & (u >= 0) & (u < 1241) & (v >= 0) & (v < 376)
            assert 0.10 <= inside.mean() <= 0.30
            agree = frame.pixel_ids[v[inside], u[inside]] == frame.point_ids[inside]
            assert agree.mean() >= 0.95
            # Not a trivial agreement: the frame shows many objects.
            assert len(np.unique(frame.point_ids[inside])) > 20


def test_camera_and_lidar_heights_are_kittis():
    world = build_world(0, 0, 5)
    T_world_cam2 = world.T_world_velo[0] @ np.linalg.inv(world.calibration.cam_from_velo(2))
    assert abs(world.T_world_velo[0, 2, 3] - 1.73) < 0.05
    assert abs(T_world_cam2[2, 3] - 1.65) < 0.05
    # Camera 2 looks forward: its optical axis (z) is the vehicle's x axis.
    forward = world.T_world_velo[0, :3, 0]
    assert T_world_cam2[:3, 2] @ forward > 0.999


@pytest.mark.parametrize("seed", range(4))
def test_the_drive_turns_and_frames_are_about_a_metre_apart(seed):
    poses = drive(street_grid(seed, 0, 900.0), seed, 0, 600, 1.0)
    steps = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1)
    assert 0.85 < steps.min() and steps.max() < 1.15
    heading = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    assert np.ptp(heading) > np.radians(80)
    # Pairs within 10 m: a frame has about ten neighbours on each side.
    gaps = np.linalg.norm(poses[:, None, :2, 3] - poses[None, :, :2, 3], axis=-1)
    assert 15 <= np.median((gaps < 10).sum(1) - 1) <= 22


def test_sequences_of_one_seed_differ():
    a, b = (render_frame(build_world(0, s, 1, TINY), 0) for s in (0, 1))
    assert not np.array_equal(a.image, b.image)


@pytest.mark.parametrize("layout", ["grid", "winding"])
def test_ray_windows_lose_no_hit(monkeypatch, layout):
    """Casting every primitive against every ray gives the same frame as casting
    it against its window only: the windows are conservative (the winding
    street's turned boxes too)."""
    from deepi2p.synth import render

    config = SynthConfig(width=96, height=32, beams=16, columns=96, layout=layout)
    world = build_world(5, 0, 40, config)
    windowed = [render_frame(world, i) for i in (0, 39)]

    def everywhere(lo, *_, rows_and_columns):
        rows, columns = rows_and_columns
        return np.tile([0, rows, 0, columns], (len(lo), 1)), np.arange(len(lo))

    monkeypatch.setattr(
        render, "lidar_windows", lambda lo, *a: everywhere(lo, rows_and_columns=(config.beams, config.columns))
    )
    monkeypatch.setattr(
        render, "camera_windows", lambda lo, *a: everywhere(lo, rows_and_columns=(config.height, config.width))
    )
    for frame, index in zip(windowed, (0, 39)):
        brute = render_frame(world, index)
        assert np.array_equal(frame.pixel_ids, brute.pixel_ids) and np.array_equal(frame.point_ids, brute.point_ids)
        assert frame.scan.tobytes() == brute.scan.tobytes() and np.array_equal(frame.image, brute.image)


def test_poses_carry_one_frames_scan_onto_the_surfaces_another_frame_sees(kitti_world):
    """A static world: frame 2's scan, moved by the written poses and calib into
    frame 0's camera, lands at the depth frame 0's pixels see."""
    for sequence in range(2):
        folder = kitti_world / "sequences" / f"{sequence:02d}"
        calib = read_calib(folder / "calib.txt")
        K, T_cam2_velo = camera_from_calib(calib)
        Tr = np.vstack([calib["Tr"], [0.0, 0.0, 0.0, 1.0]])
        poses = read_poses(kitti_world / "poses" / f"{sequence:02d}.txt")
        seen = render_frame(build_world(7, sequence, 3), 0)
        scan = read_velodyne(folder / "velodyne" / "000002.bin")

        def consistent(pose):
            velo_to_cam = T_cam2_velo @ np.linalg.inv(Tr) @ np.linalg.inv(poses[0]) @ pose @ Tr
            cam = scan[:, :3] @ velo_to_cam[:3, :3].T + velo_to_cam[:3, 3]
            ahead = cam[cam[:, 2] > 0.1]
            u = np.round(K[0, 0] * ahead[:, 0] / ahead[:, 2] + K[0, 2]).astype(int)
            v = np.round(K[1, 1] * ahead[:, 1] / ahead[:, 2] + K[1, 2]).astype(int)
            inside = (u >= 0) & (u < 1241) & (v >= 0) & (v < 376)
            distance = np.linalg.norm(ahead[inside], axis=1)
            return np.mean(np.abs(seen.pixel_depth[v[inside], u[inside]] - distance) < 0.02 * distance + 0.1)

        assert consistent(poses[2]) > 0.85
        assert consistent(poses[0]) < 0.75  # ignoring the 2 m drive puts the points elsewhere


def test_the_right_camera_sees_the_scene_from_kittis_baseline(kitti_world):
    world = build_world(7, 0, 3)
    frame = render_frame(world, 1, right=True)
    calib = read_calib(kitti_world / "sequences" / "00" / "calib.txt")
    # Camera 3 sits 0.54 m right of camera 2 (along camera 2's x axis), looking the same way.
    T_2, T_3 = (world.T_world_velo[1] @ np.linalg.inv(world.calibration.cam_from_velo(c)) for c in (2, 3))
    offset = np.linalg.solve(T_2, T_3)
    np.testing.assert_allclose(offset[:3, :3], np.eye(3), atol=1e-9)
    assert 0.52 < offset[0, 3] < 0.56 and abs(offset[1, 3]) < 0.01 and abs(offset[2, 3]) < 0.01
    agree = {}
    for camera in (2, 3):
        K, T_cam_velo = camera_from_calib(calib, camera)
        cam = frame.scan[:, :3] @ T_cam_velo[:3, :3].T + T_cam_velo[:3, 3]
        z = cam[:, 2]
        u = np.round(K[0, 0] * cam[:, 0] / z + K[0, 2]).astype(int)
        v = np.round(K[1, 1] * cam[:, 1] / z + K[1, 2]).astype(int)
        inside = (z > 0.1) & (u >= 0) & (u < 1241) & (v >= 0) & (v < 376)
        agree[camera] = (frame.right.pixel_ids[v[inside], u[inside]] == frame.point_ids[inside]).mean()
    # The scan projects through P3 onto the objects camera 3 sees, and not as well through P2.
    assert agree[3] >= 0.95 and agree[2] < agree[3] - 0.03, agree
    assert frame.right.image.shape == frame.image.shape and not np.array_equal(frame.right.image, frame.image)


def _headings(world) -> np.ndarray:
    """Degrees ``(frames,)`` of camera 0's heading in the ground plane of the
    first frame's camera 0, from the poses :func:`generate` writes."""
    poses = np.loadtxt(io.StringIO(writer.poses_text(world))).reshape(-1, 3, 4)
    return np.degrees(np.arctan2(poses[:, 0, 2], poses[:, 2, 2]))


def _left_offsets(world) -> np.ndarray:
    """The vehicle's offset (m) from the centre line of the street it drives,
    + to the left of its heading (in the grid, on the frames that head within
    5 degrees of an axis)."""
    xy = world.T_world_velo[:, :2, 3]
    if isinstance(world.scene.streets, Road):
        return world.scene.streets.nearest(xy)[0]
    heading = np.arctan2(world.T_world_velo[:, 1, 0], world.T_world_velo[:, 0, 0])
    cos, sin = np.cos(heading), np.sin(heading)
    across_y, across_x = np.abs(cos) > np.cos(np.radians(5)), np.abs(sin) > np.cos(np.radians(5))
    streets_x, streets_y = world.scene.streets
    return np.concatenate(
        [
            streets_y.nearest(xy[across_y, 1])[0] * np.sign(cos[across_y]),
            -streets_x.nearest(xy[across_x, 0])[0] * np.sign(sin[across_x]),
        ]
    )


def test_the_winding_layout_turns_to_any_heading_in_either_lane_with_both_sides_alike():
    """Grid streets put nine frames in ten within 5 degrees of an axis of the
    first frame and every frame in the right-hand lane; the winding street
    turns the drive to any heading and drives it in both lanes, with as much
    built on either side."""
    stats = {}
    for layout in ("grid", "winding"):
        worlds = [build_world(seed, seed, 300, dataclasses.replace(TINY, layout=layout)) for seed in range(6)]
        off_axis = np.concatenate([np.abs((_headings(world) + 45.0) % 90.0 - 45.0) for world in worlds])
        left = np.concatenate([_left_offsets(world) for world in worlds])
        stats[layout] = (off_axis < 5.0).mean(), (left > 0).mean(), left
    (grid_axis, grid_left, grid), (winding_axis, winding_left, winding) = stats["grid"], stats["winding"]
    assert grid_axis > 0.85 and winding_axis < 0.25, (grid_axis, winding_axis)
    assert grid_left == 0.0 and (grid < -1.0).all()
    assert 0.2 < winding_left < 0.8 and winding.min() < -1.4 and winding.max() > 1.4, (winding_left, winding)
    # Both sides of the winding street: as many buildings, and as much facade frontage, on the left as on the right.
    sides = []
    for seed in range(6):
        scene = build_world(seed, seed, 300, dataclasses.replace(TINY, layout="winding")).scene
        building = np.flatnonzero(scene.material[2 : 2 + len(scene.box_lo)] == Material.BUILDING)
        centre = (scene.box_lo[building, :2] + scene.box_hi[building, :2]) / 2
        offset = scene.streets.nearest(centre.astype(np.float64))[0]
        frontage = scene.box_hi[building, 0] - scene.box_lo[building, 0]
        left = offset > 0
        sides.append([[left.sum(), (~left).sum()], [frontage[left].sum(), frontage[~left].sum()]])
    count, frontage = np.array(sides, float).sum(0)
    assert 0.85 < count[0] / count[1] < 1.18 and 0.85 < frontage[0] / frontage[1] < 1.18, (count, frontage)


def test_the_winding_drives_cameras_look_up_as_often_as_down():
    """Over the grid's level streets camera 2 always looks up (KITTI's mount,
    +0.6 deg), so the ground's tilt in its frame shows which way it faces; on
    the winding street it looks within ~1 deg of level, up about as often as
    down, as real frames do (RESULTS, "What the network reads")."""
    elevation = {}
    for layout in ("grid", "winding"):
        worlds = [build_world(seed, seed, 300, dataclasses.replace(TINY, layout=layout)) for seed in range(6)]
        axes = np.concatenate([w.T_world_velo @ np.linalg.inv(w.calibration.cam_from_velo(2)) for w in worlds])
        elevation[layout] = np.degrees(np.arcsin(axes[:, 2, 2]))
    grid, winding = elevation["grid"], elevation["winding"]
    assert grid.min() > 0.1 and abs(grid.mean() - 0.6) < 0.15, (grid.min(), grid.mean())
    assert np.abs(winding).max() < 0.85 and abs(winding.mean()) < 0.15, (np.abs(winding).max(), winding.mean())
    assert 0.35 < (winding > 0).mean() < 0.65 and winding.std() > 0.4, ((winding > 0).mean(), winding.std())


def test_a_winding_worlds_scan_projects_onto_the_objects_it_hit():
    config = SynthConfig(width=620, height=188, beams=32, columns=512, layout="winding", density=Density(clutter=0.5))
    world = build_world(2, 0, 2, config)
    assert world.scene.box_yaw.all()  # every box faces the street
    frame = render_frame(world, 1)
    T_cam_velo, K = world.calibration.cam_from_velo(2), world.calibration.K
    cam = frame.scan[:, :3] @ T_cam_velo[:3, :3].T + T_cam_velo[:3, 3]
    z = cam[:, 2]
    u = np.round(K[0, 0] * cam[:, 0] / z + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * cam[:, 1] / z + K[1, 2]).astype(int)
    inside = (z > 0.1) & (u >= 0) & (u < config.width) & (v >= 0) & (v < config.height)
    assert (frame.pixel_ids[v[inside], u[inside]] == frame.point_ids[inside]).mean() >= 0.95
    assert len(np.unique(frame.point_ids[inside])) > 20


def test_a_turned_box_is_hit_on_its_faces():
    """Rays at a box turned by 30 degrees enter it where dense sampling along
    them first finds its inside, through the face whose normal they report."""
    yaw, centre, half = np.radians(30.0), np.array([10.0, 1.0, 1.5]), np.array([2.0, 1.0, 1.5])
    builder = _Builder()
    builder.box(tuple(centre - half), tuple(centre + half), Material.BUILDING, (0.5, 0.5, 0.5), yaw=yaw)
    scene = builder.freeze(street_grid(0, 0, 10.0))
    azimuth, elevation = np.meshgrid(np.radians(np.linspace(-25, 35, 61)), np.radians(np.linspace(-20, 20, 5)))
    direction = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    rays = Rays.from_directions(np.array([0.0, 0.0, 1.2]), direction.astype(np.float32))
    depth, hit, face = cast(rays, scene, np.array([2]), np.array([[0, 5, 0, 61]]), np.array([0.0]))
    points, normals = surface(rays, scene, depth, hit, face)
    turn_back = np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])

    t = np.arange(0.0, 20.0, 1e-3)
    inside = np.all(
        np.abs(
            np.einsum("ij,jn,t->tin", turn_back, direction.reshape(3, -1), t)
            + (turn_back @ (rays.origin - centre))[None, :, None]
        )
        <= half[None, :, None],
        axis=1,
    )
    box = hit.ravel() == 2
    assert box.any() and (~box).any()
    assert np.array_equal(box, inside.any(0))
    np.testing.assert_allclose(depth.ravel()[box], t[inside.argmax(0)][box], atol=2e-3)
    local_point = turn_back @ (points[:, box] - centre[:, None])
    local_normal = turn_back @ normals[:, box]
    axis = np.abs(local_normal).argmax(0)
    np.testing.assert_allclose(np.abs(local_normal).max(0), 1.0, atol=1e-5)
    # Each hit lies on the face its normal points out of.
    on_face = local_point[axis, np.arange(box.sum())] * np.sign(local_normal[axis, np.arange(box.sum())])
    np.testing.assert_allclose(on_face, half[axis], atol=1e-4)
