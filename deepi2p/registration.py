"""The pose of one camera image in one point cloud (``deepi2p register``).

Runs a trained DeepI2P checkpoint (:func:`load_model`) on the pair, solves the
pose with the chosen solver (:func:`checkpoint_solver`,
:func:`registration_solver`), and writes ``<stem>.json`` (the 4 x 4 pose,
point-cloud frame -> camera frame, its cost, ...) and ``<stem>.png`` (the
cloud projected into the image with the solved pose); returns the report.
:func:`register_many` registers every row of a CSV (images of a drive against
one lidar map, say), reading each cloud once.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from .datasets.kitti_io import read_calib
from .datasets.kitti_raw import raw_projection, read_raw_calib
from .datasets.settings import (
    KITTI_PREPROCESSING,
    OXFORD_PREPROCESSING,
    Preprocessing,
    as_dict,
)
from .errors import DatasetError, UserError
from .files import write_atomic
from .solvers import PoseSolver, Reclassified


def read_intrinsics(path: str | Path, camera: int = 2) -> np.ndarray:
    """``K (3, 3)`` from a KITTI odometry ``calib.txt`` (its ``P<camera>``), a
    raw release's ``calib_cam_to_cam.txt`` (its ``P_rect_0<camera>``) or a text
    file of 9 numbers (K) or 12 numbers (a 3 x 4 projection matrix), row-major."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: calibration file not found")
    text = path.read_text()
    if "P_rect_0" in text:
        return raw_projection(read_raw_calib(path), camera, path)[:, :3].copy()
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


# For a checkpoint that names no validated solver: the inverse projection with
# its label-noise-robust defaults (the solver of configs/kitti.yaml and oxford.yaml).
DEFAULT_SOLVER = {"class_path": "deepi2p.solvers.InverseProjectionSolver"}


def checkpoint_solver(checkpoint: dict) -> tuple[dict, str]:
    """The solver config ``register`` defaults to, and why: of the solvers a
    ``deepi2p fit`` checkpoint was validated with, the one with the best
    recorded ``val/<name>/success`` (the first configured on a tie, or when
    none was recorded); :data:`DEFAULT_SOLVER` for a checkpoint without
    solvers, or whose solver this installation cannot build."""
    from .tasks.deepi2p_module import SOLVERS_KEY
    from .upgrade import as_instance

    entries = [e for e in checkpoint.get(SOLVERS_KEY) or [] if isinstance(e, dict) and "config" in e]
    if not entries:
        return (
            DEFAULT_SOLVER,
            "the KITTI / Oxford configs' label-noise-robust solver; the checkpoint names no validated solver",
        )
    scored = [e for e in entries if e.get("val_success") is not None]
    # max keeps the first of equals: the configured order breaks ties
    chosen = max(scored, key=lambda e: e["val_success"]) if scored else entries[0]
    try:
        as_instance(chosen["config"], PoseSolver)
    except Exception as error:  # a solver of another version or of the user's own module
        return (
            DEFAULT_SOLVER,
            f"the configs' robust solver: the checkpoint's {chosen.get('name')} cannot be built here "
            f"({type(error).__name__}: {error})",
        )
    config = chosen["config"]
    if not scored:
        return config, "the checkpoint's first solver; no validation success recorded"
    others = ", ".join(f"{e['name']} {e['val_success']:.1%}" for e in scored if e is not chosen)
    return config, f"the checkpoint's best validated solver, val success {chosen['val_success']:.1%}" + (
        f" (vs {others})" if others else ""
    )


# the settings register takes from training, each also a flag (the image size is the model's)
PREPROCESSING = (
    "crop_top",
    "crop_bottom",
    "image_scale",
    "num_points",
    "max_range",
    "num_nodes1",
    "num_nodes2",
    "voxel_size",
)


def training_preprocessing(checkpoint: dict) -> tuple[Preprocessing, str]:
    """The :class:`Preprocessing` a model was trained with, from a ``deepi2p
    fit`` checkpoint's saved DataModule arguments, and where it came from.
    Settings the checkpoint does not name are its dataset's defaults
    (KITTI's, or Oxford's for an ``OxfordDataModule``); a checkpoint without
    DataModule arguments gets KITTI's."""
    saved = checkpoint.get("datamodule_hyper_parameters") or {}
    path = str(saved.get("_class_path", ""))
    default = OXFORD_PREPROCESSING if path.endswith("OxfordDataModule") else KITTI_PREPROCESSING
    given = saved.get("preprocessing")
    if isinstance(given, Preprocessing):
        given = as_dict(given)
    if not isinstance(given, dict):
        given = saved  # a checkpoint whose DataModule took each setting as its own argument
    names = {f.name for f in fields(Preprocessing)}
    settings = replace(default, **{name: value for name, value in given.items() if name in names})
    source = (
        f"the checkpoint's {path.rsplit('.', 1)[-1]} settings"
        if saved
        else "KITTI's defaults (the checkpoint saved no data settings)"
    )
    return settings, source


@dataclass
class Job:
    """One registration: an image, its cloud, the camera's approximate place."""

    image: str
    points: str
    near: list[float] | None
    heading: float


def read_pairs(path: str | Path, points: str | None, near: list[float] | None, heading: float) -> list[Job]:
    """The rows of a ``--pairs`` CSV as jobs (see ``build_parser``), or a :class:`UserError`
    naming the file and row."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: pairs file not found")
    with path.open(newline="") as file:
        rows = list(csv.DictReader(file))
    if not rows or "image" not in rows[0]:
        raise UserError(
            f"{path}: expected a CSV with a header naming an 'image' column "
            "(and optionally points, near_x, near_y, near_z, heading)"
        )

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
            jobs.append(
                Job(
                    resolve(image),
                    resolve(cloud) if cloud else points,
                    [float(v) for v in given] if all(given) else near,
                    float(row["heading"]) if (row.get("heading") or "").strip() else heading,
                )
            )
        except ValueError as error:
            raise UserError(f"{path}, line {line}: {error}") from None
    return jobs


def scan_pattern(
    checkpoint: dict,
    virtual_scan: bool | None = None,
    elevation: tuple[float, float] | None = None,
    beams: int = 64,
    columns: int = 1024,
):
    """The :class:`~deepi2p.datasets.single.VirtualScan` a map is re-sampled
    with, or None: ``virtual_scan`` False, or None (the default) for a model
    trained on Oxford's clouds (accumulated pushbroom scans, map-like already;
    KITTI's and the synthetic world's are single scans). ``elevation``: the
    highest and lowest beam (degrees) of ``beams`` evenly spaced ones (None: a
    Velodyne HDL-64E's). A :class:`UserError` for a pattern that cannot be."""
    from .datasets.single import VirtualScan

    saved = checkpoint.get("datamodule_hyper_parameters") or {}
    if virtual_scan is False or (
        virtual_scan is None and str(saved.get("_class_path", "")).endswith("OxfordDataModule")
    ):
        return None
    try:
        return (
            VirtualScan(columns=columns)
            if elevation is None
            else VirtualScan.uniform(beams, *elevation, columns=columns)
        )
    except ValueError as error:
        raise UserError(f"--scan_elevation / --scan_beams / --scan_columns: {error}") from None


def load_model(ckpt_path: str, device="cpu"):
    """The DeepI2P of a ``deepi2p fit`` checkpoint, on ``device``, in eval mode."""
    from .tasks import DeepI2P

    try:
        model = DeepI2P.load_from_checkpoint(ckpt_path, map_location="cpu", weights_only=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise UserError(f"{ckpt_path}: not a DeepI2P checkpoint ({type(error).__name__}: {error})") from None
    return model.to(device).eval()


def registration_solver(solver: PoseSolver, reclassify: int = 0, radius: float | None = 2.0) -> PoseSolver:
    """``solver`` (a validated one's re-classification passes dropped) with
    ``reclassify`` passes searching ``radius`` m around each pose (None: the
    solver's full search)."""
    if isinstance(solver, Reclassified):
        solver = solver.solver
    return Reclassified(solver, reclassify, radius) if reclassify else solver


def job_scan(job: Job, pattern, always: bool = False):
    """The virtual scan of one job: ``pattern`` for a cloud with a ``near`` (a
    map, not the car's own scan), or for every cloud when ``always``."""
    return pattern if always or job.near is not None else None


def register_one(
    model,
    solver: PoseSolver,
    job: Job,
    K: np.ndarray,
    preprocessing: Preprocessing,
    stem: Path,
    cloud_axes: str = "lidar",
    virtual_scan=None,
    cloud=None,
    device="cpu",
    sources: dict | None = None,
) -> dict:
    """Register one job with ``model`` (its solvers replaced by ``solver``);
    write ``stem``.json / .png and return the report (what the JSON holds).

    ``preprocessing``: as in training (:func:`training_preprocessing`), the
    image size the model's; ``cloud_axes``: ``lidar`` or ``camera``;
    ``virtual_scan``: a :class:`~deepi2p.datasets.single.VirtualScan` the cloud
    is re-sampled with (None: as it is); ``cloud``: the job's points already
    read (one map for many images); ``sources``: recorded in the report as
    they are (the calibration and checkpoint files, say)."""
    from .datasets.single import SinglePair
    from .figures import projection_figure

    model.replace_solvers([solver])  # this registration's, not those the model was validated with
    pair = SinglePair(
        job.image,
        job.points,
        K,
        cloud_axes,
        replace(preprocessing, image_size=tuple(model.image_size)),
        near=job.near,
        heading=job.heading,
        cloud=cloud,
        virtual_scan=virtual_scan,
    )
    sample = pair[0]
    batch = {k: v[None].to(device) if torch.is_tensor(v) else [v] for k, v in sample.items()}
    with torch.no_grad():
        out = model(batch)
        _, results, times = model.solve(batch, out, 0)
    result = results[solver.name]
    G_sample = result.pose[0].double().cpu().numpy()
    G = G_sample @ pair.to_sample
    report = {
        "image": str(job.image),
        "points": str(job.points),
        **(sources or {}),
        "solver": solver.name,
        "pose": G.tolist(),
        "camera_in_cloud": np.linalg.inv(G).tolist(),
        "cost": float(result.cost[0]),
        "success": bool(result.success[0]),
        "seconds": times[solver.name],
        "reclassify": solver.passes if isinstance(solver, Reclassified) else 0,
        "reclassify_radius": solver.radius if isinstance(solver, Reclassified) else None,
        "preprocessing": {name: getattr(preprocessing, name) for name in PREPROCESSING},
        "near": pair.near.tolist(),
        "heading": job.heading,
        "virtual_scan": None
        if virtual_scan is None
        else {
            "pattern": str(virtual_scan),
            "elevations": list(virtual_scan.elevations),
            "columns": virtual_scan.columns,
            "points": len(pair.local_cloud()),
            "of": pair.cropped_points,
        },
        "json": str(stem.with_name(stem.name + ".json")),
        "png": str(stem.with_name(stem.name + ".png")),
    }
    json_path, png_path = stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".png")
    write_atomic(json_path, (json.dumps(report, indent=2) + "\n").encode())
    image = torch.from_numpy(pair.image).permute(2, 0, 1).float() / 255.0
    # the points near the camera, centred on --near (a map's coordinates would lose precision)
    projection_figure(
        image,
        torch.from_numpy(pair.local_cloud()[:, :3]),
        torch.from_numpy(G_sample @ pair.rotation),
        torch.from_numpy(K),
        png_path,
        title=f"{solver.name}: cost {float(result.cost[0]):.3g}",
    )
    return report


SUMMARY_COLUMNS = (
    "row",
    "image",
    "points",
    "success",
    "cost",
    "camera_x",
    "camera_y",
    "camera_z",
    "seconds",
    "json",
    "error",
)


def register_many(
    model,
    solver: PoseSolver,
    jobs: list[Job],
    K: np.ndarray,
    preprocessing: Preprocessing,
    output: Path,
    cloud_axes: str = "lidar",
    pattern=None,
    scan_always: bool = False,
    device="cpu",
    sources: dict | None = None,
    on_row: Callable[[int, Job, dict | None, Exception | None], None] | None = None,
) -> list[dict]:
    """Every job (``--pairs`` rows) as :func:`register_one`, each cloud read
    once (rows sharing a file in a run), virtually scanned with ``pattern`` as
    :func:`job_scan` says; a row that fails to load is skipped with its
    error. ``registrations.csv`` sums them up; returns its rows (``error``
    empty where the row was registered, solved or flagged). ``on_row(index,
    job, report, error)`` follows each row (the command line prints it)."""
    from .datasets.single import read_points

    rows, cloud_path, cloud = [], None, None
    for index, job in enumerate(jobs):
        stem = output / f"{index:05d}_{Path(job.image).stem}"
        row = dict.fromkeys(SUMMARY_COLUMNS, "")
        row.update(row=index, image=job.image, points=job.points)
        report = failure = None
        try:
            if job.points != cloud_path:
                cloud_path, cloud = job.points, None
                cloud = read_points(job.points)
            report = register_one(
                model,
                solver,
                job,
                K,
                preprocessing,
                stem,
                cloud_axes,
                job_scan(job, pattern, scan_always),
                cloud,
                device,
                sources,
            )
            centre = np.array(report["camera_in_cloud"])[:3, 3]
            row.update(
                success=report["success"],
                cost=f"{report['cost']:.6g}",
                seconds=f"{report['seconds']:.3f}",
                camera_x=f"{centre[0]:.4f}",
                camera_y=f"{centre[1]:.4f}",
                camera_z=f"{centre[2]:.4f}",
                json=stem.name + ".json",
            )
        except (UserError, DatasetError, ValueError) as error:
            failure, row["error"] = error, str(error)
        rows.append(row)
        if on_row is not None:
            on_row(index, job, report, failure)
    lines = io.StringIO()
    writer = csv.DictWriter(lines, SUMMARY_COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(output / "registrations.csv", lines.getvalue().encode())
    return rows
