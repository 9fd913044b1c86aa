"""``deepi2p register --pairs`` against a lidar map, with GPS-like priors.

Builds a map of one sequence of a synthetic world (`deepi2p synth`, KITTI
Odometry layout): every ``--map_step``-th scan moved into the frame of the
first frame's camera 0 with poses/XX.txt (float64 ``.npy``). Every
``--every``-th image of the sequence is registered with ``--near`` = its
camera 2's true position plus a uniform horizontal error of +-``--gps_error``
m and ``--heading`` = its true heading plus +-``--heading_error`` deg, once
against the map and once against the image's own scan placed in the map frame,
through the command's own ``--pairs`` path: the map as ``register`` takes it by
default (a virtual scan at ``--near``) and as it is (``--virtual_scan false``),
the own scan as it is and virtually re-scanned. Errors are taken in a frame at
``--near`` (the protocol's cloud frame has its origin near the sensor; in map
coordinates the translation of ``inv(G_pred) @ G_gt`` grows with the distance
to the map's origin).

    python benchmarks/bench_register_map.py --world data/synthetic --sequence 03 \\
        --ckpt runs/synthetic/csv/version_0/checkpoints/final.ckpt

Prints a markdown table for benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from deepi2p.datasets.kitti_io import camera_from_calib, read_calib, read_poses, read_velodyne
from deepi2p.geometry import registration_errors, registration_success


def build(world: Path, sequence: str, out: Path, args) -> np.ndarray:
    """Write map.npy, scanNNNNNN.npy, K.txt, map.csv and scans.csv into ``out``;
    return the true poses (map -> camera 2) of the registered images."""
    folder = world.resolve() / "sequences" / sequence  # absolute: CSV paths are relative to the CSV
    calib = read_calib(folder / "calib.txt")
    Tr = np.vstack([calib["Tr"], [0.0, 0.0, 0.0, 1.0]])
    K, velo_to_cam2 = camera_from_calib(calib, 2)
    cam0_to_cam2 = velo_to_cam2 @ np.linalg.inv(Tr)
    poses = read_poses(world / "poses" / f"{sequence}.txt")

    def in_map(frame: int) -> np.ndarray:
        scan = read_velodyne(folder / "velodyne" / f"{frame:06d}.bin").astype(np.float64)
        T = poses[frame] @ Tr
        return np.hstack([scan[:, :3] @ T[:3, :3].T + T[:3, 3], scan[:, 3:4]])

    np.save(out / "map.npy", np.vstack([in_map(j) for j in range(0, len(poses), args.map_step)]))
    (out / "K.txt").write_text(" ".join(map(str, K.ravel())))
    rng = np.random.default_rng(args.seed)
    header = "image,points,near_x,near_y,near_z,heading"
    map_rows, scan_rows, truth = [header], [header], []
    for k in range(0, len(poses), args.every):
        G = cam0_to_cam2 @ np.linalg.inv(poses[k])
        centre, axis = -G[:3, :3].T @ G[:3, 3], G[2, :3]
        heading = np.degrees(np.arctan2(-axis[0], axis[2])) + rng.uniform(-args.heading_error, args.heading_error)
        dx, dz = rng.uniform(-args.gps_error, args.gps_error, 2)
        near = f"{centre[0] + dx},{centre[1]},{centre[2] + dz},{heading}"
        image = folder / "image_2" / f"{k:06d}.png"
        np.save(out / f"scan{k:06d}.npy", in_map(k))
        map_rows.append(f"{image},map.npy,{near}")
        scan_rows.append(f"{image},scan{k:06d}.npy,{near}")
        truth.append(G)
    (out / "map.csv").write_text("\n".join(map_rows) + "\n")
    (out / "scans.csv").write_text("\n".join(scan_rows) + "\n")
    return np.stack(truth)


def score(folder: Path, truth: np.ndarray) -> dict:
    with (folder / "registrations.csv").open() as file:
        rows = list(csv.DictReader(file))
    predicted, true, solved = [], [], []
    for row, G in zip(rows, truth):
        report = json.loads((folder / row["json"]).read_text())
        solved.append(report["success"])
        at_near = np.eye(4)
        at_near[:3, 3] = report["near"]
        predicted.append(np.array(report["pose"]) @ at_near)
        true.append(G @ at_near)
    errors = registration_errors(torch.from_numpy(np.stack(predicted)), torch.from_numpy(np.stack(true)))
    rte, rre = errors["rte"].numpy(), errors["rre"].numpy()
    seconds = np.mean([float(row["seconds"]) for row in rows])
    success = registration_success(errors["rte"], errors["rre"], solved=torch.tensor(solved))
    return {
        "n": len(rows),
        "success": success.float().mean().item(),
        "rte": (rte.mean(), np.median(rte)),
        "rre": (rre.mean(), np.median(rre)),
        "solve_s": seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", type=Path, default=Path("data/synthetic"))
    # configs/synthetic.yaml's test sequence: nothing was chosen on it
    parser.add_argument(
        "--sequence", default="03", help="the world's sequence to map (default: the demo's test sequence)"
    )
    parser.add_argument("--ckpt", required=True)
    parser.add_argument("--map_step", type=int, default=3, help="every n-th scan goes into the map")
    parser.add_argument("--every", type=int, default=5, help="every n-th image is registered")
    parser.add_argument("--gps_error", type=float, default=2.0, help="+- m of the --near prior, along both ground axes")
    parser.add_argument("--heading_error", type=float, default=10.0, help="+- deg of the --heading prior")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--solver",
        nargs="*",
        default=[],
        help="register's solver flags, e.g. --solver GridPnPSolver (default: none, so register uses the solver "
        "the checkpoint validated best, as it does for a user)",
    )
    parser.add_argument(
        "--reclassify",
        type=int,
        default=None,
        help="register's --reclassify: re-classification passes (default: register's, none)",
    )
    args = parser.parse_args()
    if args.reclassify is not None:
        args.solver = [*args.solver, "--reclassify", str(args.reclassify)]
    print(
        "| cloud | pairs | success | RTE mean / median (m) | RRE mean / median (deg) "
        "| solve s / image | wall s / image |"
    )
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        truth = build(args.world, args.sequence, out, args)
        points = len(np.load(out / "map.npy", mmap_mode="r"))
        solvers: set[str] = set()
        runs = (
            (
                f"map ({points} points, 1 scan in {args.map_step}), virtual scan at --near (the default)",
                "map.csv",
                "map_vscan",
                [],
            ),
            ("map, as it is (--virtual_scan false)", "map.csv", "map", ["--virtual_scan", "false"]),
            ("the image's own scan, as it is (--virtual_scan false)", "scans.csv", "scan", ["--virtual_scan", "false"]),
            ("the image's own scan, virtual scan at --near", "scans.csv", "scan_vscan", []),
        )
        for name, table, folder, flags in runs:
            start = time.perf_counter()
            # the command as a user runs it (its start-up in the wall time)
            run = subprocess.run(
                [
                    str(Path(sys.executable).parent / "deepi2p"),
                    "register",
                    "--pairs",
                    str(out / table),
                    "--calib",
                    str(out / "K.txt"),
                    "--ckpt",
                    args.ckpt,
                    "--cloud_axes",
                    "camera",
                    "--output",
                    str(out / folder),
                    *flags,
                    *args.solver,
                ],
                capture_output=True,
                text=True,
            )
            wall = (time.perf_counter() - start) / len(truth)
            if run.returncode != 0:
                raise SystemExit(
                    f"deepi2p register failed on {table} (exit status {run.returncode}): {run.stderr.strip()}"
                )
            r = score(out / folder, truth)
            solvers.update(line for line in run.stdout.splitlines() if line.startswith("solver:"))
            print(
                f"| {name} | {r['n']} | {r['success']:.1%} | {r['rte'][0]:.2f} / {r['rte'][1]:.2f} | "
                f"{r['rre'][0]:.2f} / {r['rre'][1]:.2f} | {r['solve_s']:.2f} | {wall:.2f} |",
                flush=True,
            )
    print(f"\nregister's {' / '.join(sorted(solvers))}")


if __name__ == "__main__":
    main()
