"""What the dataset tests share: a small camera, hand-written KITTI-layout worlds, a lidar map of the sample's scan."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from deepi2p.datasets import Preprocessing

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


def write_map(sample: Path, path: Path, heading: float) -> np.ndarray:
    """The sample's first scan placed in a "map" at UTM-like coordinates, turned
    by ``heading`` degrees about the up axis, plus far-away points that must not
    enter a registration; saved as float64 ``.npy``. Returns the scan -> map ``M (4, 4)``."""
    from deepi2p.datasets.kitti_io import read_velodyne

    scan = read_velodyne(sample / "sequences" / "00" / "velodyne" / "000000.bin").astype(np.float64)
    yaw = np.deg2rad(heading)
    M = np.eye(4)
    M[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    M[:3, 3] = [500123.25, 5400321.5, 35.0]
    world = scan.copy()
    world[:, :3] = scan[:, :3] @ M[:3, :3].T + M[:3, 3]
    np.save(path, np.vstack([world, world[:5000] + [0.0, 400.0, 0.0, 0.0]]))
    return M
