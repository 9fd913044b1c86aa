"""One sequence's world (streets, scene, drive, calibration) and the rendering
of its frames: a lidar scan and a camera-2 image (and, when asked for, a
camera-3 image) cast at the same scene."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from . import camera, shading
from .raycast import Rays, cast, nearest_distance, surface
from .route import drive, route_length
from .scene import Density, Scene, build_scene, street_grid, winding_road
from .sensors import (
    Calibration,
    beam_elevations,
    camera_directions,
    camera_windows,
    column_azimuths,
    kitti_calibration,
    lidar_directions,
    lidar_windows,
)

# The camera sees solids up to this far (fog hides the cut); the scene holds
# the blocks within it of any point of the drive.
CAMERA_RANGE = 160.0
MIN_RANGE = 1.0  # the HDL-64E's closest return
RANGE_NOISE = 0.015  # metres, 1 sigma
REFLECTANCE_NOISE = 0.03
# The street layouts (:mod:`deepi2p.synth.scene`): a Manhattan grid, or one winding street.
LAYOUTS = ("grid", "winding")


@dataclass(frozen=True)
class SynthConfig:
    """Sensor and scene settings of a synthetic world (the CLI options of the same names)."""

    width: int = 1241
    height: int = 376
    beams: int = 64
    columns: int = 1024
    max_range: float = 120.0
    frame_spacing: float = 1.0
    density: Density = field(default_factory=Density)
    # KITTI's camera and lidar response (:mod:`deepi2p.synth.camera`) instead of ideal sensors
    realism: bool = False
    # One of LAYOUTS. "grid": axis-aligned streets driven in the right-hand lane, so the cloud alone shows which way
    # the camera looks; "winding": gentle arcs at any heading, driven in either lane and lined alike on both sides,
    # so the cloud shows the street's direction but not which way along it the camera looks.
    layout: str = "grid"

    def validate(self) -> None:
        """Raise ``ValueError`` naming the CLI option of the first nonsensical setting."""
        checks = [
            ("--width", self.width, 16, 8192, int),
            ("--height", self.height, 16, 8192, int),
            ("--beams", self.beams, 1, 1024, int),
            ("--columns", self.columns, 8, 16384, int),
            ("--max-range", self.max_range, 5.0, 1000.0, float),
            ("--frame-spacing", self.frame_spacing, 0.05, 20.0, float),
            ("--building-density", self.density.buildings, 0.0, 1.0, float),
            ("--car-density", self.density.cars, 0.0, 1.0, float),
            ("--tree-density", self.density.trees, 0.0, 1.0, float),
            ("--pole-density", self.density.poles, 0.0, 1.0, float),
            ("--clutter-density", self.density.clutter, 0.0, 1.0, float),
        ]
        for option, value, low, high, kind in checks:
            check_number(option, value, low, high, kind)
        if self.layout not in LAYOUTS:
            raise ValueError(f"--layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")


def check_number(option: str, value, low, high, kind: type) -> None:
    """Raise ``ValueError`` unless ``value`` is a ``kind`` (int, or int/float for float) in ``[low, high]``."""
    allowed = (int,) if kind is int else (int, float)
    if (
        isinstance(value, bool)
        or not isinstance(value, allowed + (np.integer, np.floating))
        or (kind is int and not float(value).is_integer())
    ):
        raise ValueError(f"{option} must be {'an integer' if kind is int else 'a number'}, got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{option} must be between {low} and {high}, got {value!r}")


@dataclass(frozen=True)
class SequenceWorld:
    """Everything fixed for one sequence: ``scene``, the velodyne poses
    ``T_world_velo (frames, 4, 4)``, the calibration, the sun's unit direction
    ``sun (3,)`` (world, z up), the camera's ray grid ``camera_rays (3, H, W)``
    (camera frame), the primitives' ``bounds`` (:meth:`Scene.bounds`) and the
    albedo ``palette`` (:func:`shading.palette`)."""

    seed: int
    sequence: int
    config: SynthConfig
    scene: Scene
    T_world_velo: np.ndarray
    calibration: Calibration
    sun: np.ndarray
    camera_rays: np.ndarray
    bounds: tuple[np.ndarray, np.ndarray]
    palette: np.ndarray


def build_world(seed: int, sequence: int, frames: int, config: SynthConfig = SynthConfig()) -> SequenceWorld:
    """The world of sequence ``sequence`` of seed ``seed``, ``frames`` frames long."""
    planned = route_length(frames, config.frame_spacing)
    if config.layout == "winding":
        streets = winding_road(seed, sequence, CAMERA_RANGE, planned + CAMERA_RANGE)
    else:
        # The drive stays within its planned length (plus the one block it may overshoot) of the origin.
        streets = street_grid(seed, sequence, planned + 120.0 + CAMERA_RANGE)
    T_world_velo = drive(streets, seed, sequence, frames, config.frame_spacing)
    scene = build_scene(seed, sequence, streets, T_world_velo[:, :2, 3], CAMERA_RANGE, config.density)
    rng = np.random.default_rng([seed, sequence, 41])
    elevation, azimuth = np.radians(rng.uniform(25, 60)), rng.uniform(0, 2 * np.pi)
    sun = np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], np.float32
    )
    calibration = kitti_calibration(config.width, config.height)
    rays = camera_directions(calibration.K, config.width, config.height)
    return SequenceWorld(
        seed, sequence, config, scene, T_world_velo, calibration, sun, rays, scene.bounds(), shading.palette(scene)
    )


@dataclass(frozen=True)
class View:
    """What one camera sees: ``image (H, W, 3)`` uint8 RGB, ``pixel_ids (H, W)``
    int32 and ``pixel_depth (H, W)`` float32 (metres along the pixel's ray, inf
    for sky), the object and distance each pixel sees."""

    image: np.ndarray
    pixel_ids: np.ndarray
    pixel_depth: np.ndarray


@dataclass(frozen=True)
class Frame:
    """One rendered frame.

    ``image (H, W, 3)`` uint8 RGB of camera 2; ``scan (N, 4)`` float32 x, y, z,
    reflectance in the velodyne frame; ``point_ids (N,)`` int32, the object each
    point lies on; ``pixel_ids (H, W)`` int32 and ``pixel_depth (H, W)`` float32
    (metres along the pixel's ray, inf for sky), the object and distance each
    pixel of camera 2 sees; ``right``: camera 3's :class:`View` when rendered.
    """

    image: np.ndarray
    scan: np.ndarray
    point_ids: np.ndarray
    pixel_ids: np.ndarray
    pixel_depth: np.ndarray
    right: View | None = None


def _scan(world: SequenceWorld, T_world_velo: np.ndarray, rng: np.random.Generator, near: np.ndarray):
    """Scan ``(N, 4)`` float32 in the velodyne frame and the object ids ``(N,)`` it hit."""
    config, scene = world.config, world.scene
    elevation = beam_elevations(config.beams)
    phase = float(rng.random())
    velo_rays = lidar_directions(elevation, column_azimuths(config.columns, phase))
    R = T_world_velo[:3, :3].astype(np.float32)
    rays = Rays.from_directions(T_world_velo[:3, 3], np.einsum("ij,jbc->ibc", R, velo_rays))
    lo, hi = world.bounds
    candidates = np.flatnonzero(near <= config.max_range)
    rects, which = lidar_windows(lo[candidates], hi[candidates], T_world_velo, elevation, phase, config.columns)
    chosen = candidates[which]
    depth, hit, face = cast(rays, scene, chosen + 2, rects, near[chosen])
    points, normals = surface(rays, scene, depth, hit, face)
    ids, t = hit.ravel(), depth.ravel()
    kind, grain = shading.finish(scene, points, normals, ids)
    incidence = np.abs((normals * rays.direction.reshape(3, -1)).sum(0))
    reflectance = shading.REFLECTANCE[kind] * scene.reflectance[ids] * (0.3 + 0.7 * incidence) + 0.1 * (grain - 0.5)
    reflectance += rng.normal(0.0, REFLECTANCE_NOISE, len(t)).astype(np.float32)
    # Returns go missing on glass and foliage, at long range and at grazing incidence.
    drop = 0.02 + shading.DROP[kind] + 0.3 * np.clip((t - 60.0) / 60.0, 0.0, 1.0) + 0.5 * (incidence < 0.08)
    keep = (ids > 0) & (t >= MIN_RANGE) & (t <= config.max_range) & (rng.random(len(t)) >= drop)
    t = t[keep] + rng.normal(0.0, RANGE_NOISE, int(keep.sum())).astype(np.float32)
    xyz = velo_rays.reshape(3, -1)[:, keep] * t
    reflectance = (
        camera.lidar_reflectance(reflectance[keep]) if config.realism else np.clip(reflectance[keep], 0.0, 1.0)
    )
    scan = np.ascontiguousarray(np.vstack([xyz, reflectance]).T, dtype=np.float32)
    return scan, ids[keep]


def _image(world: SequenceWorld, T_world_velo: np.ndarray, rng: np.random.Generator, near: np.ndarray, which: int = 2):
    """Image ``(H, W, 3)`` uint8 RGB of camera ``which`` (2 or 3), and the object
    id and depth ``(H, W)`` of each pixel."""
    config, scene = world.config, world.scene
    T_world_cam = T_world_velo @ np.linalg.inv(world.calibration.cam_from_velo(which))
    R = T_world_cam[:3, :3].astype(np.float32)
    rays = Rays.from_directions(T_world_cam[:3, 3], np.einsum("ij,jhw->ihw", R, world.camera_rays))
    lo, hi = world.bounds
    candidates = np.flatnonzero(near <= CAMERA_RANGE)
    # Occlusion culling compares with depths from the camera, so distances must be from it too.
    near = nearest_distance(T_world_cam[:3, 3], lo, hi)
    rects, which = camera_windows(
        lo[candidates], hi[candidates], np.linalg.inv(T_world_cam), world.calibration.K, config.width, config.height
    )
    chosen = candidates[which]
    depth, hit, face = cast(rays, scene, chosen + 2, rects, near[chosen])
    points, normals = surface(rays, scene, depth, hit, face)
    ids, t = hit.ravel(), depth.ravel()
    kind, grain = shading.finish(scene, points, normals, ids)
    # Sky light (brighter on up-facing surfaces) plus the sun's Lambert term.
    light = 0.42 + 0.12 * normals[2] + 0.7 * np.maximum(np.einsum("i,in->n", world.sun, normals), 0.0)
    # Aerial perspective: far surfaces fade into the horizon colour, which hides where the scene ends.
    haze = np.exp(t * np.float32(-1 / 220.0))
    image = shading.albedo(world.palette, ids, kind, grain) * (light * haze)[:, None]
    image += shading.SKY_HORIZON * (1.0 - haze)[:, None]
    sky = np.flatnonzero(ids == 0)
    image[sky] = shading.sky(rays.direction[2].ravel()[sky]) * (camera.sky_gain(rng) if config.realism else 1.0)
    image = image.reshape(config.height, config.width, 3)
    if config.realism:
        return (
            camera.expose(image, (hit != 0).reshape(config.height, config.width), world.calibration.K, rng),
            hit,
            depth,
        )
    # A lens does not resolve single-pixel aliasing; sensor noise keeps flat areas from being exactly flat.
    image = cv2.GaussianBlur(image, (3, 3), 0.6)
    image += (rng.random((config.height, config.width, 1), dtype=np.float32) - np.float32(0.5)) * np.float32(0.04)
    return np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8), hit, depth


def render_frame(world: SequenceWorld, index: int, right: bool = False) -> Frame:
    """Frame ``index`` of ``world``, with camera 3's view when ``right``;
    deterministic in (seed, sequence, index). Camera 3 draws its noise from a
    stream of its own, so the scan and camera 2's image do not depend on ``right``."""
    rng = np.random.default_rng([world.seed, world.sequence, 31, index])
    T_world_velo = world.T_world_velo[index]
    near = nearest_distance(T_world_velo[:3, 3], *world.bounds)
    scan, point_ids = _scan(world, T_world_velo, rng, near)
    image, pixel_ids, pixel_depth = _image(world, T_world_velo, rng, near)
    view = None
    if right:
        view = View(
            *_image(world, T_world_velo, np.random.default_rng([world.seed, world.sequence, 37, index]), near, 3)
        )
    return Frame(image, scan, point_ids, pixel_ids, pixel_depth, view)
