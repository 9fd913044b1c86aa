"""benchmarks/domain_stats.py: the rings of a real and of a synthetic scan, the statistics and their figure."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from deepi2p.synth import SynthConfig, build_world, render_frame


def test_domain_statistics_find_the_rings_of_a_scan(kitti_sample, tiny_world, tmp_path):
    spec = importlib.util.spec_from_file_location(
        "domain_stats", Path(__file__).parents[2] / "benchmarks" / "domain_stats.py"
    )
    stats = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stats)
    from deepi2p.datasets.kitti_io import read_velodyne

    real = read_velodyne(kitti_sample / "sequences" / "00" / "velodyne" / "000000.bin")
    # The HDL-64E has 64 lasers; the azimuth-jump count finds them (one more where a ring starts mid-sweep).
    assert 64 <= stats.rings(real).max() + 1 <= 66
    world = build_world(1, 0, 2, SynthConfig(beams=16, columns=256))
    assert 16 <= stats.rings(render_frame(world, 0).scan).max() + 1 <= 17
    s = stats.statistics(stats.frames(tiny_world, 2))
    assert len(s["points"]) == 2 and s["luma"].size > 0 and len(s["pitch"]) == 2
    stats.figure({"a": s}, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_the_cameras_pitch_over_the_ground_is_the_worlds(tmp_path):
    """Fitted to a synthetic scan's ground, the camera's pitch is the one its
    pose gives (KITTI's +0.6 deg mount and the drive's own pitch), to 0.15 deg."""
    spec = importlib.util.spec_from_file_location(
        "domain_stats", Path(__file__).parents[2] / "benchmarks" / "domain_stats.py"
    )
    stats = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stats)
    world = build_world(1, 0, 2, SynthConfig(width=160, height=48, beams=32, columns=512))
    velo_to_cam = world.calibration.cam_from_velo(2)
    for frame in (0, 1):
        axis = (world.T_world_velo[frame] @ np.linalg.inv(velo_to_cam))[:3, 2]
        truth = np.degrees(np.arcsin(axis[2]))
        assert abs(stats.camera_pitch(render_frame(world, frame).scan, velo_to_cam) - truth) < 0.15, truth
