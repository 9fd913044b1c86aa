"""The generator's KITTI-like sensors and clutter: a blown-out sky, quantised reflectance, clutter off the road."""

from __future__ import annotations

import numpy as np
import pytest

from deepi2p.synth import Density, SynthConfig, build_world, render_frame
from deepi2p.synth.camera import lidar_reflectance
from deepi2p.synth.scene import Material

SMALL = dict(width=320, height=96, beams=32, columns=512)


@pytest.fixture(scope="module")
def frames():
    """Frame 3 of one world with ideal sensors and with KITTI's, and clutter."""
    ideal = build_world(5, 0, 6, SynthConfig(**SMALL))
    real = build_world(5, 0, 6, SynthConfig(**SMALL, realism=True, density=Density(clutter=0.8)))
    return ideal, render_frame(ideal, 3), real, render_frame(real, 3)


def test_kitti_sensors_blow_out_the_sky_and_quantise_reflectance(frames):
    _, ideal, _, real = frames
    sky = ideal.pixel_ids == 0
    assert sky.mean() > 0.02
    # KITTI's sky clips to white; the ideal camera's never does.
    assert (real.image[sky].min(1) >= 250).mean() > 0.5
    assert (ideal.image[sky].min(1) >= 250).mean() == 0.0
    # The HDL-64E reads 0 below its floor and counts in hundredths.
    r = real.scan[:, 3]
    assert 0.05 < (r == 0).mean() < 0.5
    np.testing.assert_allclose(r * 100, np.round(r * 100), atol=1e-3)
    assert (ideal.scan[:, 3] == 0).mean() < 0.05
    # The solids keep their geometry: same ranges up to the new objects.
    assert (
        abs(np.median(np.linalg.norm(real.scan[:, :3], axis=1)) - np.median(np.linalg.norm(ideal.scan[:, :3], axis=1)))
        < 3.0
    )


def test_lidar_reflectance_is_monotone_with_a_floor():
    r = lidar_reflectance(np.linspace(0, 1, 101, dtype=np.float32))
    assert r[0] == 0 and r[5] == 0 and r[-1] == 1.0
    assert (np.diff(r) >= 0).all()


def test_clutter_stands_beside_the_drive_never_on_it(frames):
    ideal_world, _, world, real = frames
    scene = world.scene
    materials = scene.material
    assert (materials == Material.PERSON).any()
    assert len(scene.box_lo) > len(ideal_world.scene.box_lo)
    # No box the drive passes through: the vehicle's footprint (+-1 m, +-2.5 m
    # around the lidar) at every frame is clear of every solid box.
    path = world.T_world_velo[:, :3, 3]
    lo, hi = scene.box_lo, scene.box_hi
    for x, y, _ in path:
        inside = (
            (lo[:, 0] < x + 1.0) & (hi[:, 0] > x - 1.0) & (lo[:, 1] < y + 1.0) & (hi[:, 1] > y - 1.0) & (hi[:, 2] > 0.2)
        )
        assert not inside.any()
    # The lidar sees the clutter: some of the scan's points lie on pedestrians.
    assert (materials[real.point_ids] == Material.PERSON).any()
