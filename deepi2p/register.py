"""``deepi2p register``: the pose of one camera image in one point cloud.

Runs a trained DeepI2P checkpoint on the pair, solves the pose with the chosen
solver, prints the 4 x 4 pose (point-cloud frame -> camera frame) and its cost,
and writes ``registration.json`` and ``registration.png`` (the cloud projected
into the image with the solved pose) into ``--output``. With ``--pairs`` it
registers every row of a CSV (images of a drive against one lidar map, say),
reading the model and each cloud once.
"""

from __future__ import annotations

import csv
import inspect
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Union

import numpy as np
import torch
import yaml
from jsonargparse import ArgumentParser
from jsonargparse.typing import NonNegativeInt, PositiveFloat

from .configurable import build_from_config
from .datasets.files import write_atomic
from .datasets.kitti_io import DatasetError, read_calib
from .evaluate import UserError, check_device, read_checkpoint
from .solvers import ROBUST_OPTIONS, PoseSolver


def read_intrinsics(path: str | Path, camera: int = 2) -> np.ndarray:
    """``K (3, 3)`` from a KITTI ``calib.txt`` (its ``P<camera>``) or a text file of
    9 numbers (K) or 12 numbers (a 3 x 4 projection matrix), row-major."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: calibration file not found")
    text = path.read_text()
    if ":" in text:
        calib = read_calib(path)
        if f"P{camera}" not in calib:
            raise DatasetError(f"{path}: no P{camera} line (found {', '.join(sorted(calib))})")
        return calib[f"P{camera}"][:, :3].copy()
    try:
        numbers = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise DatasetError(f"{path}: expected 9 or 12 numbers or a KITTI calib.txt") from None
    if numbers.size not in (9, 12):
        raise DatasetError(f"{path}: {numbers.size} numbers, expected 9 (K) or 12 (P, 3 x 4)")
    return numbers.reshape(3, -1)[:, :3].copy()


# The solver of configs/kitti.yaml and configs/oxford.yaml: for a checkpoint
# that names no validated solver.
DEFAULT_SOLVER = {"class_path": "deepi2p.solvers.InverseProjectionSolver", "init_args": dict(ROBUST_OPTIONS)}


def checkpoint_solver(checkpoint: dict) -> tuple[dict, str]:
    """The solver config ``register`` defaults to, and why: of the solvers a
    ``deepi2p fit`` checkpoint was validated with, the one with the best
    recorded ``val/<name>/success`` (the first configured on a tie, or when
    none was recorded); :data:`DEFAULT_SOLVER` for a checkpoint without
    solvers, or whose solver this installation cannot build."""
    from .models.deepi2p_module import SOLVERS_KEY

    entries = [e for e in checkpoint.get(SOLVERS_KEY) or [] if isinstance(e, dict) and "config" in e]
    if not entries:
        return DEFAULT_SOLVER, "the KITTI / Oxford configs' label-noise-robust solver; the checkpoint names no validated solver"
    scored = [e for e in entries if e.get("val_success") is not None]
    # max keeps the first of equals: the configured order breaks ties
    chosen = max(scored, key=lambda e: e["val_success"]) if scored else entries[0]
    try:
        build_from_config(chosen["config"], PoseSolver)
    except Exception as error:  # a solver of another version or of the user's own module
        return DEFAULT_SOLVER, f"the configs' robust solver: the checkpoint's {chosen.get('name')} cannot be built here ({type(error).__name__}: {error})"
    config = chosen["config"]
    if not scored:
        return config, "the checkpoint's first solver; no validation success recorded"
    others = ", ".join(f"{e['name']} {e['val_success']:.1%}" for e in scored if e is not chosen)
    return config, f"the checkpoint's best validated solver, val success {chosen['val_success']:.1%}" + (f" (vs {others})" if others else "")


def _argument(argv: list[str], flag: str) -> str | None:
    """The value of ``flag`` in ``argv`` (``--flag V`` or ``--flag=V``), before parsing."""
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(flag + "="):
            return arg[len(flag) + 1 :]
    return None


PREPROCESSING = ("crop_top", "crop_bottom", "image_scale", "num_points", "max_range", "num_nodes1", "num_nodes2", "voxel_size")


def training_preprocessing(checkpoint: dict) -> tuple[dict, str]:
    """The data settings a model was trained with, from a ``deepi2p fit``
    checkpoint's saved DataModule arguments, and where they came from. Settings
    the DataModule does not expose are its dataset class's defaults (Oxford's
    fixed crops); a checkpoint without DataModule arguments gets KITTI's."""
    from .datasets.kitti import KittiOdometry
    from .datasets.oxford import Oxford

    saved = checkpoint.get("datamodule_hyper_parameters") or {}
    path = str(saved.get("_class_path", ""))
    dataset = Oxford if path.endswith("OxfordDataModule") else KittiOdometry
    defaults = {name: p.default for name, p in inspect.signature(dataset.__init__).parameters.items()}
    # Oxford's images are not cropped at the top (its dataset passes 0)
    defaults.setdefault("crop_top", 0)
    defaults.setdefault("crop_bottom", 0)
    settings = {name: saved.get(name, defaults[name]) for name in PREPROCESSING}
    source = f"the checkpoint's {path.rsplit('.', 1)[-1]} settings" if saved else "KITTI's defaults (the checkpoint saved no data settings)"
    return settings, source


def build_parser() -> ArgumentParser:
    from . import solvers  # noqa: F401  (short solver names)

    parser = ArgumentParser(prog="deepi2p register", description=__doc__.splitlines()[0])
    parser.add_argument("--image", type=Optional[str], default=None, help="camera image (png / jpg); or --pairs")
    parser.add_argument(
        "--pairs", type=Optional[str], default=None,
        help="CSV of many registrations, one per row (the model and each cloud are read once): a header with "
        "'image' and optionally 'points', 'near_x', 'near_y', 'near_z', 'heading' (empty or absent: the flags' values); "
        "relative paths are relative to the CSV. Writes NNNNN_<image>.json / .png per row and registrations.csv",
    )  # fmt: skip
    parser.add_argument("--points", type=Optional[str], default=None, help="point cloud: .bin (KITTI), .npy (P x 3|4) or .ply (required unless every --pairs row names one)")
    parser.add_argument("--calib", type=str, required=True, help="KITTI calib.txt, or 9 numbers (K) / 12 numbers (P)")
    parser.add_argument("--camera", type=int, default=2, help="which P<camera> of a KITTI calib.txt")
    parser.add_argument("--ckpt", type=str, required=True, help="DeepI2P checkpoint of `deepi2p fit`")
    parser.add_subclass_arguments(
        PoseSolver, "solver", default=DEFAULT_SOLVER,
        help="the pose solver (default: the one the checkpoint validated best, else the KITTI / Oxford configs' "
        "label-noise-robust InverseProjectionSolver); --solver.init_args.* change the default's options",
    )  # fmt: skip
    parser.add_argument(
        "--reclassify", type=NonNegativeInt, default=0,
        help="passes of: move the cloud into the estimated camera frame, classify and solve again, one more network "
        "pass and solve each (default 0, whatever the model was trained with: they correct a pull towards the "
        "middle of the training perturbations, which is large far from the cloud's origin and heading; with "
        "--near / --heading priors within a few m / 10 deg one pass gained nothing, benchmarks/RESULTS.md)",
    )  # fmt: skip
    parser.add_argument(
        "--reclassify_radius", type=Optional[Union[PositiveFloat, Literal["full"]]], default=None,
        help="how far (m) each --reclassify pass's solve searches around the pose before it; 'full': the solver's "
        "whole search every pass (default: the checkpoint's, 2 m unless it was trained with another)",
    )  # fmt: skip
    parser.add_argument("--cloud_axes", type=str, default="lidar", help="lidar (x fwd, y left, z up) or camera (x right, y down, z fwd)")
    parser.add_argument(
        "--near", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
        help="the camera's approximate position in the cloud's frame, m (a lidar map: e.g. from GPS; "
        "the solver searches around it, within its translation_range); default: the cloud's origin (a scan of the car's lidar)",
    )  # fmt: skip
    parser.add_argument(
        "--heading", type=float, default=0.0,
        help="the camera's approximate viewing direction, degrees counter-clockwise seen from above from the "
        "cloud's forward axis (x for lidar axes, z for camera axes); matters for a model trained with a small yaw range",
    )  # fmt: skip
    # None: the checkpoint's training data settings (what `deepi2p fit` saved)
    parser.add_argument("--crop_top", type=Optional[int], default=None, help="image rows dropped from the top (default: as in training)")
    parser.add_argument("--crop_bottom", type=Optional[int], default=None, help="image rows dropped from the bottom (default: as in training)")
    parser.add_argument("--image_scale", type=Optional[float], default=None, help="image scale (default: as in training)")
    parser.add_argument("--num_points", type=Optional[int], default=None, help="points sampled from the cloud (default: as in training)")
    parser.add_argument("--max_range", type=Optional[float], default=None, help="points farther than this are dropped, m (default: as in training)")
    parser.add_argument("--voxel_size", type=Optional[float], default=None, help="voxel grid (m) before sampling the points, 0: none (default: as in training; Oxford's 0.2)")
    parser.add_argument(
        "--virtual_scan", type=Optional[bool], default=None,
        help="re-sample the cloud as a lidar at --near would scan it (each beam-and-azimuth bin keeps the nearest point), "
        "so that a lidar map reaches the model spread like the single scans it was trained on; default: on with --near "
        "(or near_x/y/z in --pairs) unless the model was trained on Oxford's accumulated clouds",
    )  # fmt: skip
    parser.add_argument(
        "--scan_elevation", type=float, nargs=2, default=None, metavar=("TOP", "BOTTOM"),
        help="the virtual lidar's highest and lowest beam, degrees above the horizon at --near, with --scan_beams evenly "
        "between (default: a Velodyne HDL-64E's 64 beams, KITTI's lidar: 32 from +2 to -8.33, 32 from -8.83 to -24.8)",
    )  # fmt: skip
    parser.add_argument("--scan_beams", type=int, default=64, help="the virtual lidar's beams, with --scan_elevation")
    parser.add_argument("--scan_columns", type=int, default=1024, help="the virtual scan's azimuth bins over 360 degrees")
    parser.add_argument("--output", type=str, default="runs/register", help="folder for registration.json / .png (--pairs: registrations.csv and a .json / .png per row)")
    parser.add_argument("--overwrite", type=bool, default=False, help="replace an earlier registration (or --pairs run) in --output")
    parser.add_argument("--device", type=str, default="cpu", help="torch device: cpu, cuda, cuda:1, mps")
    return parser


@dataclass
class Job:
    """One registration: an image, its cloud, the camera's approximate place."""

    image: str
    points: str
    near: Optional[list[float]]
    heading: float


def read_pairs(path: str | Path, points: Optional[str], near: Optional[list[float]], heading: float) -> list[Job]:
    """The rows of a ``--pairs`` CSV as jobs (see ``build_parser``), or a :class:`UserError`
    naming the file and row."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: pairs file not found")
    with path.open(newline="") as file:
        rows = list(csv.DictReader(file))
    if not rows or "image" not in rows[0]:
        raise UserError(f"{path}: expected a CSV with a header naming an 'image' column (and optionally points, near_x, near_y, near_z, heading)")

    def resolve(name: str) -> str:
        return str(Path(name) if Path(name).is_absolute() else path.parent / name)

    jobs = []
    for line, row in enumerate(rows, start=2):
        try:
            image = (row.get("image") or "").strip()
            cloud = (row.get("points") or "").strip()
            if not image or not (cloud or points):
                raise ValueError("needs an image and a points file (a 'points' column or --points)")
            given = [(row.get(f"near_{axis}") or "").strip() for axis in "xyz"]
            if any(given) and not all(given):
                raise ValueError("near_x, near_y and near_z go together")
            jobs.append(Job(
                resolve(image), resolve(cloud) if cloud else points,
                [float(v) for v in given] if all(given) else near,
                float(row["heading"]) if (row.get("heading") or "").strip() else heading,
            ))  # fmt: skip
        except ValueError as error:
            raise UserError(f"{path}, line {line}: {error}") from None
    return jobs


def parse_arguments(argv: list[str]):
    """``(parser, cfg, checkpoint, solver_source)``: the parsed command line, the
    checkpoint when it was read to pick the default solver (else None: read it
    later, where a bad path is reported), and why that solver (None: given)."""
    parser = build_parser()
    ckpt_path, checkpoint, solver_source = _argument(argv, "--ckpt"), None, None
    given_class = _argument(argv, "--solver")
    if given_class is not None:
        # a class named on the command line starts from its own defaults
        # (jsonargparse would carry the default solver's shared options over:
        # GridPnPSolver got the inverse projection's 20 iterations)
        if given_class.lstrip().startswith("{"):
            try:
                given_class = (yaml.safe_load(given_class) or {}).get("class_path")
            except (yaml.YAMLError, AttributeError):
                given_class = None  # jsonargparse reports it
        if isinstance(given_class, str) and given_class:
            try:
                parser.set_defaults(solver={"class_path": given_class})
            except Exception:  # not a solver: parse_args names the choices
                pass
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


def main(argv: list[str] | None = None) -> int:
    from .models import DeepI2P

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
        jobs = read_pairs(cfg.pairs, cfg.points, cfg.near, cfg.heading) if batch else [Job(cfg.image, cfg.points, cfg.near, cfg.heading)]
        device = check_device(cfg.device)
        solver = parser.instantiate(cfg).solver
        if checkpoint is None:
            checkpoint = read_checkpoint(cfg.ckpt)
        try:
            hparams = {k: v for k, v in checkpoint.get("hyper_parameters", {}).items() if not k.startswith("_")}
            hparams["reclassify"] = cfg.reclassify
            if cfg.reclassify_radius is not None:
                hparams["reclassify_radius"] = None if cfg.reclassify_radius == "full" else cfg.reclassify_radius
            model = DeepI2P(**hparams, solvers=[solver])
            model.load_state_dict(checkpoint["state_dict"])
        except (KeyError, TypeError, RuntimeError) as error:
            raise UserError(f"{cfg.ckpt}: not a DeepI2P checkpoint ({type(error).__name__}: {error})") from None
        K = read_intrinsics(cfg.calib, cfg.camera)
        pattern = scan_pattern(cfg, checkpoint)
        settings, source = training_preprocessing(checkpoint)
        given = {name: cfg[name] for name in PREPROCESSING if cfg.get(name) is not None}
        settings.update(given)
        print(f"preprocessing: {', '.join(f'{k} {v:g}' for k, v in settings.items())} "
              f"({source}{'; given: ' + ', '.join(given) if given else ''})")
        options = sorted({a.split("=")[0] for a in argv if a.startswith("--solver")})
        if "--solver" in options or solver_source is None:
            solver_source = "given"
        print(f"solver: {solver.name} ({solver_source}{'; given: ' + ', '.join(options) if options else ''})")
        if pattern is None and cfg.virtual_scan is None and any(job.near is not None for job in jobs):
            print("virtual scan: off (the model was trained on Oxford's accumulated clouds; --virtual_scan true turns it on)")
        model = model.to(device).eval()
        if not batch:
            register_one(model, solver, jobs[0], K, settings, cfg, device, output / "registration", pattern=pattern)
            return 0
    except (UserError, DatasetError, ValueError) as error:
        print(f"deepi2p register: error: {error}", file=sys.stderr)
        return 2
    return register_many(model, solver, jobs, K, settings, cfg, device, output, pattern)


def scan_pattern(cfg, checkpoint: dict):
    """The :class:`VirtualScan` of the flags, or None: ``--virtual_scan false``,
    or left to the default for a model trained on Oxford's clouds (accumulated
    pushbroom scans, map-like already; KITTI's and the synthetic world's are
    single scans). A :class:`UserError` for a nonsensical pattern."""
    from .datasets.single import VirtualScan

    saved = checkpoint.get("datamodule_hyper_parameters") or {}
    if cfg.virtual_scan is False or (cfg.virtual_scan is None and str(saved.get("_class_path", "")).endswith("OxfordDataModule")):
        return None
    try:
        if cfg.scan_elevation is None:
            return VirtualScan(columns=cfg.scan_columns)
        return VirtualScan.uniform(cfg.scan_beams, *cfg.scan_elevation, columns=cfg.scan_columns)
    except ValueError as error:
        raise UserError(f"--scan_elevation / --scan_beams / --scan_columns: {error}") from None


def job_scan(job: Job, cfg, pattern):
    """The virtual scan of one job: the pattern when ``--virtual_scan true``,
    by default only for a cloud with a ``near`` (a map, not the car's own scan)."""
    return pattern if cfg.virtual_scan or job.near is not None else None


def register_one(model, solver: PoseSolver, job: Job, K: np.ndarray, settings: dict, cfg, device, stem: Path,
                 cloud=None, pattern=None) -> dict:  # fmt: skip
    """Register one job; print the pose, write ``stem``.json / .png; return the report.
    ``cloud``: the job's points already read (one map for many images);
    ``pattern``: :func:`scan_pattern`'s, applied as :func:`job_scan` says."""
    from .datasets.single import SinglePair
    from .figures import projection_figure

    scan = job_scan(job, cfg, pattern)
    pair = SinglePair(job.image, job.points, K, cfg.cloud_axes, image_size=model.image_size, **settings,
                      near=job.near, heading=job.heading, cloud=cloud, virtual_scan=scan)  # fmt: skip
    sample = pair[0]
    if scan is not None:
        print(f"virtual scan at {'--near' if job.near is not None else 'the cloud origin'} ({scan}): {len(pair.local_cloud()):,} of "
              f"{pair.cropped_points:,} points within max_range; --virtual_scan false uses them all")  # fmt: skip
    batch = {k: v[None].to(device) if torch.is_tensor(v) else [v] for k, v in sample.items()}
    with torch.no_grad():
        out = model(batch)
        _, results, times = model.solve(batch, out, 0)
    result = results[solver.name]
    G_sample = result.pose[0].double().cpu().numpy()
    G = G_sample @ pair.to_sample
    np.set_printoptions(precision=6, suppress=True)
    print(f"{job.image}: pose (point-cloud frame -> camera frame), {solver.name}, cost {float(result.cost[0]):.4g}, "
          f"{'solved' if bool(result.success[0]) else 'FLAGGED AS FAILED'}, {times[solver.name]:.2f} s:")
    print(G)
    report = {
        "image": str(job.image), "points": str(job.points), "calib": str(cfg.calib), "checkpoint": str(cfg.ckpt),
        "solver": solver.name, "pose": G.tolist(), "camera_in_cloud": np.linalg.inv(G).tolist(),
        "cost": float(result.cost[0]), "success": bool(result.success[0]), "seconds": times[solver.name],
        "reclassify": model.reclassify, "reclassify_radius": model.reclassify_radius,
        "preprocessing": settings, "near": pair.near.tolist(), "heading": job.heading,
        "virtual_scan": None if scan is None else {"elevations": list(scan.elevations), "columns": scan.columns,
                                                   "points": len(pair.local_cloud()), "of": pair.cropped_points},
    }
    json_path, png_path = stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".png")
    write_atomic(json_path, (json.dumps(report, indent=2) + "\n").encode())
    image = torch.from_numpy(pair.image).permute(2, 0, 1).float() / 255.0
    # the points near the camera, centred on --near (a map's coordinates would lose precision)
    projection_figure(image, torch.from_numpy(pair.local_cloud()[:, :3]), torch.from_numpy(G_sample @ pair.rotation), torch.from_numpy(K),
                      png_path, title=f"{solver.name}: cost {float(result.cost[0]):.3g}")  # fmt: skip
    print(f"wrote {json_path} and {png_path}")
    return report


SUMMARY_COLUMNS = ("row", "image", "points", "success", "cost", "camera_x", "camera_y", "camera_z", "seconds", "json", "error")


def register_many(model, solver: PoseSolver, jobs: list[Job], K: np.ndarray, settings: dict, cfg, device, output: Path,
                  pattern=None) -> int:  # fmt: skip
    """Every ``--pairs`` row, each cloud read once (rows sharing a file in a run);
    a row that fails is reported and skipped. ``registrations.csv`` sums them up.
    Exit status 0 when every row was registered (solved or flagged), 2 otherwise."""
    from .datasets.single import read_points

    rows, cloud_path, cloud = [], None, None
    for index, job in enumerate(jobs):
        stem = output / f"{index:05d}_{Path(job.image).stem}"
        row = dict.fromkeys(SUMMARY_COLUMNS, "")
        row.update(row=index, image=job.image, points=job.points)
        print(f"[{index + 1}/{len(jobs)}] {job.image}")
        try:
            if job.points != cloud_path:
                cloud_path, cloud = job.points, None
                cloud = read_points(job.points)
            report = register_one(model, solver, job, K, settings, cfg, device, stem, cloud, pattern)
            centre = np.array(report["camera_in_cloud"])[:3, 3]
            row.update(success=report["success"], cost=f"{report['cost']:.6g}", seconds=f"{report['seconds']:.3f}",
                       camera_x=f"{centre[0]:.4f}", camera_y=f"{centre[1]:.4f}", camera_z=f"{centre[2]:.4f}",
                       json=stem.name + ".json")  # fmt: skip
        except (UserError, DatasetError, ValueError) as error:
            print(f"deepi2p register: error (row {index}, skipped): {error}", file=sys.stderr)
            row["error"] = str(error)
        rows.append(row)
    lines = io.StringIO()
    writer = csv.DictWriter(lines, SUMMARY_COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(output / "registrations.csv", lines.getvalue().encode())
    failed = sum(bool(row["error"]) for row in rows)
    print(f"registered {len(rows) - failed} of {len(rows)} images"
          f"{f' ({failed} failed to load: see the error column)' if failed else ''}; wrote {output / 'registrations.csv'}")
    return 2 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
