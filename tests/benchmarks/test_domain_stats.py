"""benchmarks/domain_stats.py: the rings of a real and of a synthetic scan, the statistics and their figure."""

from __future__ import annotations

import importlib.util
from pathlib import Path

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
    assert len(s["points"]) == 2 and s["luma"].size > 0
    stats.figure({"a": s}, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000
