"""``deepi2p register``: the pose of one camera image in one point cloud.

Runs a trained DeepI2P checkpoint on the pair, solves the pose with the chosen
solver, prints the 4 x 4 pose (point-cloud frame -> camera frame) and its cost,
and writes ``registration.json`` and ``registration.png`` (the cloud projected
into the image with the solved pose) into ``--output``.
"""

from __future__ import annotations

import inspect
import json
import sys
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from jsonargparse import ArgumentParser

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


# The solver of configs/kitti.yaml and configs/oxford.yaml.
DEFAULT_SOLVER = {"class_path": "deepi2p.solvers.InverseProjectionSolver", "init_args": dict(ROBUST_OPTIONS)}

PREPROCESSING = ("crop_top", "crop_bottom", "image_scale", "num_points", "max_range", "num_nodes1", "num_nodes2")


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
    parser.add_argument("--image", type=str, required=True, help="camera image (png / jpg)")
    parser.add_argument("--points", type=str, required=True, help="point cloud: .bin (KITTI), .npy (P x 3|4) or .ply")
    parser.add_argument("--calib", type=str, required=True, help="KITTI calib.txt, or 9 numbers (K) / 12 numbers (P)")
    parser.add_argument("--camera", type=int, default=2, help="which P<camera> of a KITTI calib.txt")
    parser.add_argument("--ckpt", type=str, required=True, help="DeepI2P checkpoint of `deepi2p fit`")
    parser.add_subclass_arguments(PoseSolver, "solver", default=DEFAULT_SOLVER, help="the pose solver (default: the KITTI / Oxford configs' label-noise-robust InverseProjectionSolver)")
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
    parser.add_argument("--output", type=str, default="runs/register", help="folder for registration.json / .png")
    parser.add_argument("--overwrite", type=bool, default=False, help="replace an earlier registration in --output")
    parser.add_argument("--device", type=str, default="cpu", help="torch device: cpu, cuda, cuda:1, mps")
    return parser


def main(argv: list[str] | None = None) -> int:
    from .datasets.single import SinglePair
    from .figures import projection_figure
    from .models import DeepI2P

    parser = build_parser()
    cfg = parser.parse_args(argv)
    output = Path(cfg.output)
    try:
        # before the model runs: the default --output is shared by every registration
        if (output / "registration.json").exists() and not cfg.overwrite:
            raise UserError(f"{output / 'registration.json'} exists: choose another --output or pass --overwrite true")
        device = check_device(cfg.device)
        solver = parser.instantiate(cfg).solver
        checkpoint = read_checkpoint(cfg.ckpt)
        try:
            model = DeepI2P.load_from_checkpoint(cfg.ckpt, map_location="cpu", solvers=[solver])
        except (KeyError, TypeError, RuntimeError) as error:
            raise UserError(f"{cfg.ckpt}: not a DeepI2P checkpoint ({type(error).__name__}: {error})") from None
        K = read_intrinsics(cfg.calib, cfg.camera)
        settings, source = training_preprocessing(checkpoint)
        given = {name: cfg[name] for name in PREPROCESSING if cfg.get(name) is not None}
        settings.update(given)
        print(f"preprocessing: {', '.join(f'{k} {v:g}' for k, v in settings.items())} "
              f"({source}{'; given: ' + ', '.join(given) if given else ''})")
        pair = SinglePair(cfg.image, cfg.points, K, cfg.cloud_axes, image_size=model.image_size, **settings,
                          near=cfg.near, heading=cfg.heading)  # fmt: skip
        sample = pair[0]
    except (UserError, DatasetError, ValueError) as error:
        print(f"deepi2p register: error: {error}", file=sys.stderr)
        return 2
    batch = {k: v[None].to(device) if torch.is_tensor(v) else [v] for k, v in sample.items()}
    model = model.to(device).eval()
    with torch.no_grad():
        out = model(batch)
        _, results, times = model.solve(batch, out, 0)
    result = results[solver.name]
    G_sample = result.pose[0].double().cpu().numpy()
    G = G_sample @ pair.to_sample
    np.set_printoptions(precision=6, suppress=True)
    print(f"pose (point-cloud frame -> camera frame), {solver.name}, cost {float(result.cost[0]):.4g}, "
          f"{'solved' if bool(result.success[0]) else 'FLAGGED AS FAILED'}, {times[solver.name]:.2f} s:")
    print(G)
    report = {
        "image": str(cfg.image), "points": str(cfg.points), "calib": str(cfg.calib), "checkpoint": str(cfg.ckpt),
        "solver": solver.name, "pose": G.tolist(), "camera_in_cloud": np.linalg.inv(G).tolist(),
        "cost": float(result.cost[0]), "success": bool(result.success[0]), "seconds": times[solver.name],
        "preprocessing": settings, "near": pair.near.tolist(), "heading": cfg.heading,
    }
    write_atomic(output / "registration.json", (json.dumps(report, indent=2) + "\n").encode())
    image = torch.from_numpy(pair.image).permute(2, 0, 1).float() / 255.0
    # the points near the camera, centred on --near (a map's coordinates would lose precision)
    projection_figure(image, torch.from_numpy(pair.local_cloud()[:, :3]), torch.from_numpy(G_sample @ pair.rotation), torch.from_numpy(K),
                      output / "registration.png", title=f"{solver.name}: cost {float(result.cost[0]):.3g}")
    print(f"wrote {output / 'registration.json'} and {output / 'registration.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
