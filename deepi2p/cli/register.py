"""``deepi2p register``: the command line of :mod:`deepi2p.registration`."""

from __future__ import annotations

import contextlib
import sys
from dataclasses import replace
from pathlib import Path
from typing import Literal, Optional, Union

import numpy as np
from jsonargparse import ArgumentParser
from jsonargparse.typing import NonNegativeInt, PositiveFloat

from ..build import read_checkpoint
from ..errors import DatasetError, UserError
from ..files import SHIPPED_WEIGHTS
from ..parsing import Parser, flag_value, given_config
from ..registration import (
    DEFAULT_SOLVER,
    PREPROCESSING,
    Job,
    checkpoint_solver,
    job_scan,
    load_model,
    read_intrinsics,
    read_pairs,
    register_many,
    register_one,
    registration_solver,
    scan_pattern,
    training_preprocessing,
)
from ..solvers import PoseSolver
from ..trainer import check_device

DESCRIPTION = (
    "The pose of one camera image in one point cloud (or of each row of a CSV) with a trained DeepI2P checkpoint."
)


def build_parser() -> ArgumentParser:
    from .. import solvers  # noqa: F401  (short solver names)

    parser = Parser(prog="deepi2p register", description=DESCRIPTION)
    parser.add_argument("--image", type=Optional[str], default=None, help="camera image (png / jpg); or --pairs")
    parser.add_argument(
        "--pairs",
        type=Optional[str],
        default=None,
        help="CSV of many registrations, one per row (the model and each cloud are read once): a header with "
        "'image' and optionally 'points', 'near_x', 'near_y', 'near_z', 'heading' (empty or absent: the flags' "
        "values); relative paths are relative to the CSV. Writes NNNNN_<image>.json / .png per row and "
        "registrations.csv",
    )
    parser.add_argument(
        "--points",
        type=Optional[str],
        default=None,
        help="point cloud: .bin (KITTI), .npy (P x 3|4) or .ply (required unless every --pairs row names one)",
    )
    parser.add_argument(
        "--calib",
        type=str,
        required=True,
        help="KITTI calib.txt, a raw drive's calib_cam_to_cam.txt, or 9 numbers (K) / 12 numbers (P)",
    )
    parser.add_argument(
        "--camera",
        type=int,
        default=2,
        help="which P<camera> of a KITTI calib.txt (P_rect_0<camera> of a calib_cam_to_cam.txt)",
    )
    parser.add_argument(
        "--ckpt",
        type=Optional[str],
        default=None,
        help="DeepI2P checkpoint of `deepi2p fit` (default: the shipped weights, installed with the package "
        "as deepi2p/weights/deepi2p_synthetic_kitti.ckpt: the synthetic world, then 80 real KITTI frames)",
    )
    parser.add_subclass_arguments(
        PoseSolver,
        "solver",
        default=DEFAULT_SOLVER,
        help="the pose solver (default: the one the checkpoint validated best, else the KITTI / Oxford configs' "
        "label-noise-robust InverseProjectionSolver); --solver.init_args.* change the default's options",
    )
    parser.add_argument(
        "--reclassify",
        type=NonNegativeInt,
        default=0,
        help="passes of: move the cloud into the estimated camera frame, classify and solve again, one more network "
        "pass and solve each (default 0, whatever the model was trained with: they correct a pull towards the "
        "middle of the training perturbations, which is large far from the cloud's origin and heading; with "
        "--near / --heading priors within a few m / 10 deg one pass gained nothing, benchmarks/RESULTS.md)",
    )
    parser.add_argument(
        "--reclassify_radius",
        type=Union[PositiveFloat, Literal["full"]],
        default=2.0,
        help="how far (m) each --reclassify pass's solve searches around the pose before it; 'full': the solver's "
        "whole search every pass (default 2)",
    )
    parser.add_argument(
        "--cloud_axes", type=str, default="lidar", help="lidar (x fwd, y left, z up) or camera (x right, y down, z fwd)"
    )
    parser.add_argument(
        "--near",
        type=float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="the camera's approximate position in the cloud's frame, m (a lidar map: e.g. from GPS; "
        "the solver searches around it, within its translation_range); default: the cloud's origin "
        "(a scan of the car's lidar)",
    )
    parser.add_argument(
        "--heading",
        type=float,
        default=0.0,
        help="the camera's approximate viewing direction, degrees counter-clockwise seen from above from the "
        "cloud's forward axis (x for lidar axes, z for camera axes); matters for a model trained with a small "
        "yaw range",
    )
    # None: the checkpoint's training data settings (what `deepi2p fit` saved)
    parser.add_argument(
        "--crop_top", type=Optional[int], default=None, help="image rows dropped from the top (default: as in training)"
    )
    parser.add_argument(
        "--crop_bottom",
        type=Optional[int],
        default=None,
        help="image rows dropped from the bottom (default: as in training)",
    )
    parser.add_argument(
        "--image_scale", type=Optional[float], default=None, help="image scale (default: as in training)"
    )
    parser.add_argument(
        "--num_points", type=Optional[int], default=None, help="points sampled from the cloud (default: as in training)"
    )
    parser.add_argument(
        "--max_range",
        type=Optional[float],
        default=None,
        help="points farther than this are dropped, m (default: as in training)",
    )
    parser.add_argument(
        "--voxel_size",
        type=Optional[float],
        default=None,
        help="voxel grid (m) before sampling the points, 0: none (default: as in training; Oxford's 0.2)",
    )
    parser.add_argument(
        "--virtual_scan",
        type=Optional[bool],
        default=None,
        help="re-sample the cloud as a lidar at --near would scan it (each beam-and-azimuth bin keeps the nearest "
        "point), so that a lidar map reaches the model spread like the single scans it was trained on; default: on "
        "with --near (or near_x/y/z in --pairs) unless the model was trained on Oxford's accumulated clouds",
    )
    parser.add_argument(
        "--scan_elevation",
        type=float,
        nargs=2,
        default=None,
        metavar=("TOP", "BOTTOM"),
        help="the virtual lidar's highest and lowest beam, degrees above the horizon at --near, with --scan_beams "
        "evenly between (default: a Velodyne HDL-64E's 64 beams, KITTI's lidar: 32 from +2 to -8.33, 32 from -8.83 "
        "to -24.8)",
    )
    parser.add_argument("--scan_beams", type=int, default=64, help="the virtual lidar's beams, with --scan_elevation")
    parser.add_argument(
        "--scan_columns", type=int, default=1024, help="the virtual scan's azimuth bins over 360 degrees"
    )
    parser.add_argument(
        "--output",
        type=str,
        default="runs/register",
        help="folder for registration.json / .png (--pairs: registrations.csv and a .json / .png per row)",
    )
    parser.add_argument(
        "--overwrite", type=bool, default=False, help="replace an earlier registration (or --pairs run) in --output"
    )
    parser.add_argument("--device", type=str, default="cpu", help="torch device: cpu, cuda, cuda:1, mps")
    return parser


def parse_arguments(argv: list[str]):
    """``(parser, cfg, checkpoint, solver_source)``: the parsed command line, the
    checkpoint when it was read to pick the default solver (else None: read it
    later, where a bad path is reported), and why that solver (None: given)."""
    parser = build_parser()
    ckpt_path, checkpoint, solver_source = flag_value(argv, "--ckpt"), None, None
    if ckpt_path is None and SHIPPED_WEIGHTS.is_file():
        ckpt_path = str(SHIPPED_WEIGHTS)
        argv = [*argv, "--ckpt", ckpt_path]
    given = given_config(argv).get("solver")
    given_class = given.get("class_path") if isinstance(given, dict) else given
    if isinstance(given_class, str) and given_class:
        # a class named on the command line starts from its own defaults
        # (jsonargparse would carry the default solver's shared options over:
        # GridPnPSolver got the inverse projection's 20 iterations)
        with contextlib.suppress(Exception):  # not a solver: parse_args names the choices
            parser.set_defaults(solver={"class_path": given_class})
    elif ckpt_path is not None and not {"-h", "--help"} & set(argv):
        # the checkpoint decides the default solver (what its training validated)
        try:
            checkpoint = read_checkpoint(ckpt_path)
        except UserError:
            pass
        else:
            default, solver_source = checkpoint_solver(checkpoint)
            parser.set_defaults(solver=default)
    return parser, parser.parse_args(argv), checkpoint, solver_source


def print_report(report: dict, near_given: bool) -> None:
    scan = report["virtual_scan"]
    if scan is not None:
        print(
            f"virtual scan at {'--near' if near_given else 'the cloud origin'} ({scan['pattern']}): "
            f"{scan['points']:,} of {scan['of']:,} points within max_range; --virtual_scan false uses them all"
        )
    print(
        f"{report['image']}: pose (point-cloud frame -> camera frame), {report['solver']}, cost {report['cost']:.4g}, "
        f"{'solved' if report['success'] else 'FLAGGED AS FAILED'}, {report['seconds']:.2f} s:"
    )
    print(np.array2string(np.array(report["pose"]), precision=6, suppress_small=True))
    print(f"wrote {report['json']} and {report['png']}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser, cfg, checkpoint, solver_source = parse_arguments(argv)
    output = Path(cfg.output)
    batch = cfg.pairs is not None
    try:
        if batch == (cfg.image is not None):
            raise UserError("give --image (one registration) or --pairs (a CSV of many), not both or neither")
        if not batch and cfg.points is None:
            raise UserError("--points is required with --image")
        # before the model runs: the default --output is shared by every registration
        first = output / ("registrations.csv" if batch else "registration.json")
        if first.exists() and not cfg.overwrite:
            raise UserError(f"{first} exists: choose another --output or pass --overwrite true")
        jobs = (
            read_pairs(cfg.pairs, cfg.points, cfg.near, cfg.heading)
            if batch
            else [Job(cfg.image, cfg.points, cfg.near, cfg.heading)]
        )
        device = check_device(cfg.device)
        # the passes are --reclassify's, whatever the model was validated with
        solver = registration_solver(
            parser.instantiate(cfg).solver,
            cfg.reclassify,
            None if cfg.reclassify_radius == "full" else cfg.reclassify_radius,
        )
        if cfg.ckpt is None:
            raise UserError("give --ckpt CHECKPOINT (this install has no shipped weights)")
        checkpoint = checkpoint or read_checkpoint(cfg.ckpt)
        model = load_model(cfg.ckpt, device)
        K = read_intrinsics(cfg.calib, cfg.camera)
        pattern = scan_pattern(checkpoint, cfg.virtual_scan, cfg.scan_elevation, cfg.scan_beams, cfg.scan_columns)
        settings, source = training_preprocessing(checkpoint)
        given = {name: cfg[name] for name in PREPROCESSING if cfg.get(name) is not None}
        settings = replace(settings, **given)
        print(
            f"preprocessing: {', '.join(f'{k} {getattr(settings, k):g}' for k in PREPROCESSING)} "
            f"({source}{'; given: ' + ', '.join(given) if given else ''})"
        )
        options = sorted({a.split("=")[0] for a in argv if a.startswith("--solver")})
        if "--solver" in options or solver_source is None:
            solver_source = "given"
        print(f"solver: {solver.name} ({solver_source}{'; given: ' + ', '.join(options) if options else ''})")
        if pattern is None and cfg.virtual_scan is None and any(job.near is not None for job in jobs):
            print(
                "virtual scan: off (the model was trained on Oxford's accumulated clouds; "
                "--virtual_scan true turns it on)"
            )
        sources = {"calib": str(cfg.calib), "checkpoint": str(cfg.ckpt)}
        if not batch:
            scan = job_scan(jobs[0], pattern, bool(cfg.virtual_scan))
            print_report(
                register_one(
                    model,
                    solver,
                    jobs[0],
                    K,
                    settings,
                    output / "registration",
                    cfg.cloud_axes,
                    scan,
                    device=device,
                    sources=sources,
                ),
                jobs[0].near is not None,
            )
            return 0
    except (UserError, DatasetError, ValueError) as error:
        print(f"deepi2p register: error: {error}", file=sys.stderr)
        return 2

    def on_row(index, job, report, error) -> None:
        print(f"[{index + 1}/{len(jobs)}] {job.image}")
        if error is not None:
            print(f"deepi2p register: error (row {index}, skipped): {error}", file=sys.stderr)
        else:
            print_report(report, job.near is not None)

    rows = register_many(
        model,
        solver,
        jobs,
        K,
        settings,
        output,
        cfg.cloud_axes,
        pattern,
        bool(cfg.virtual_scan),
        device,
        sources,
        on_row,
    )
    failed = sum(bool(row["error"]) for row in rows)
    print(
        f"registered {len(rows) - failed} of {len(rows)} images"
        f"{f' ({failed} failed to load: see the error column)' if failed else ''}; wrote {output / 'registrations.csv'}"
    )
    return 2 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
