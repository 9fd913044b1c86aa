"""Cameras of a KITTI raw drive localised in a lidar map of the same drive,
through ``deepi2p register --pairs``.

The drive's scans are moved into one world frame with the oxts poses
(:class:`deepi2p.datasets.KittiRaw`: east, north, up; the first frame's
IMU at the origin), each voxel-downsampled (Open3D, ``--voxel`` m). Each
frame's camera-2 image is registered in a map of the drive without the scans
within ``--exclude`` frames of it (so the map is not the image's own scan),
with ``--near`` = its true camera position plus a horizontal offset drawn
uniformly in a disc of radius r (seed ``--seed``) and no heading prior
(``--heading 0``: the model searches the whole yaw). Errors are taken in a
frame at ``--near`` (as ``bench_register_map.py``). Success: RTE < 2 m and
RRE < 5 deg.

    python benchmarks/bench_raw_map.py --root ../shared/data/kitti_raw_drive \\
        --drive 2011_09_26_drive_0009_sync --radii 0 2 5 10 --ckpt CKPT

Prints a markdown table for benchmarks/RESULTS.md; ``--keep DIR`` keeps the
maps, CSVs and registrations (``DIR/r<R>/NNNNN_*.png``: the map projected
into each image with the solved pose).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_register_map import score

from deepi2p.datasets import KittiRaw
from deepi2p.datasets.kitti_io import read_velodyne
from deepi2p.files import SHIPPED_WEIGHTS
from deepi2p.solvers.clouds import point_cloud


def world_scans(dataset: KittiRaw, voxel: float) -> list[np.ndarray]:
    """Each frame's scan in the world frame, voxel-downsampled: ``(P, 4)`` float32 (xyz, reflectance)."""
    sequence = dataset.sequences[0]
    velodyne_to_world = sequence.cam0_poses @ sequence.velo_to_cam0
    scans = []
    for position, frame in enumerate(sequence.frames):
        scan = read_velodyne(dataset.scan_path(sequence, int(frame))).astype(np.float64)
        G = velodyne_to_world[position]
        cloud = point_cloud(scan[:, :3] @ G[:3, :3].T + G[:3, 3])
        cloud.colors = point_cloud(np.repeat(scan[:, 3:4], 3, axis=1)).points  # reflectance, averaged per voxel
        cloud = cloud.voxel_down_sample(voxel)
        scans.append(np.hstack([np.asarray(cloud.points), np.asarray(cloud.colors)[:, :1]]).astype(np.float32))
    return scans


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=Path("../shared/data/kitti_raw_drive"))
    parser.add_argument("--drive", default="2011_09_26_drive_0009_sync")
    parser.add_argument("--ckpt", default=str(SHIPPED_WEIGHTS), help="checkpoint (default: the shipped weights)")
    parser.add_argument("--radii", type=float, nargs="+", default=[0.0, 2.0, 5.0, 10.0], help="m of the --near prior")
    parser.add_argument(
        "--exclude", type=int, default=5, help="scans within this many frames of the image stay out of its map"
    )
    parser.add_argument("--voxel", type=float, default=0.1, help="m, of the map's voxel grid")
    parser.add_argument("--every", type=int, default=1, help="every n-th image is registered")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--keep", type=Path, default=None, help="write the maps and registrations here (default: a temporary folder)"
    )
    args = parser.parse_args()

    dataset = KittiRaw(args.root, [args.drive], split="test", pairing="same_frame", cameras=[2])
    sequence = dataset.sequences[0]
    camera = sequence.cameras[2]
    scans = world_scans(dataset, args.voxel)
    calib = args.root / args.drive[:10] / "calib_cam_to_cam.txt"
    excluded = [sum(len(s) for s in scans[max(0, i - args.exclude) : i + args.exclude + 1]) for i in range(len(scans))]
    map_points = np.mean([sum(map(len, scans)) - n for n in excluded])
    print(f"{args.drive}: {len(scans)} frames, maps of {map_points:,.0f} points on average ({args.voxel} m voxels)")
    print(
        "| prior radius (m) | images | success | RTE mean / median (m) | RRE mean / median (deg) "
        "| solve s / image | wall s / image |"
    )
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        out = (args.keep or Path(tmp)).resolve()
        out.mkdir(parents=True, exist_ok=True)
        positions = list(range(0, len(scans), args.every))
        truth = np.stack([np.linalg.inv(camera.poses[p]) for p in positions])  # world -> camera 2
        for p in positions:
            kept = [s for j, s in enumerate(scans) if abs(j - p) > args.exclude]
            np.save(out / f"map{p:03d}.npy", np.concatenate(kept))
        rng = np.random.default_rng(args.seed)
        for radius in args.radii:
            rows = ["image,points,near_x,near_y,near_z,heading"]
            for p in positions:
                centre = camera.poses[p][:3, 3]
                distance, angle = radius * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
                near = centre + distance * np.array([np.cos(angle), np.sin(angle), 0.0])
                image = dataset.image_path(sequence, 2, int(sequence.frames[p])).resolve()
                rows.append(f"{image},map{p:03d}.npy,{near[0]},{near[1]},{near[2]},0")
            table = out / f"map_r{radius:g}.csv"
            table.write_text("\n".join(rows) + "\n")
            start = time.perf_counter()
            # the command as a user runs it (its start-up in the wall time)
            run = subprocess.run(
                [
                    str(Path(sys.executable).parent / "deepi2p"),
                    "register",
                    "--pairs",
                    str(table),
                    "--calib",
                    str(calib.resolve()),
                    "--ckpt",
                    args.ckpt,
                    "--cloud_axes",
                    "lidar",
                    "--output",
                    str(out / f"r{radius:g}"),
                    "--overwrite",
                    "true",
                ],
                capture_output=True,
                text=True,
            )
            wall = (time.perf_counter() - start) / len(positions)
            if run.returncode != 0:
                raise SystemExit(
                    f"deepi2p register failed on {table} (exit status {run.returncode}): {run.stderr.strip()}"
                )
            r = score(out / f"r{radius:g}", truth)
            print(
                f"| {radius:g} | {r['n']} | {r['success']:.1%} | {r['rte'][0]:.2f} / {r['rte'][1]:.2f} | "
                f"{r['rre'][0]:.2f} / {r['rre'][1]:.2f} | {r['solve_s']:.2f} | {wall:.2f} |",
                flush=True,
            )
        solver = next((line for line in run.stdout.splitlines() if line.startswith("solver:")), "")
        print(f"\nregister's {solver}; checkpoint {args.ckpt}")


if __name__ == "__main__":
    main()
