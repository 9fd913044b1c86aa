"""``deepi2p evaluate``: run a split through a model and its pose solvers.

Takes the same config files as ``deepi2p fit`` (model, data, solvers) and a
checkpoint, or ``--oracle true`` to give the solvers the ground-truth labels
(optionally corrupted: ``--label_noise 0.05``). Writes into ``--output``:

- ``metrics.json``: per solver ``n``, ``rte_mean``, ``rte_std``, ``rte_median``,
  ``rre_mean``, ``rre_std``, ``rre_median``, ``rre_geodesic_mean``,
  ``success_rate``, ``time_per_frame``; and ``frustum_accuracy`` and
  ``frustum_iou`` (inside class) of the frustum labels the solvers were given
  (the model's predictions at 0.5, or the oracle labels after corruption);
- ``per_sample.csv``: one row per pair and solver, with its identifiers, the
  true heading, the signed heading error and the pair's frustum accuracy;
- ``histograms.png`` (Fig. 4), ``classification.png`` (Fig. 5, first pair),
  ``iterations.png`` (Fig. 3, the first inverse-projection solver on that pair),
  ``yaw_errors.png`` (the signed heading errors) and ``accuracy_by_yaw.png``
  (frustum accuracy and success binned by the true heading).
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from pathlib import Path

import torch
from jsonargparse import ActionConfigFile, ArgumentParser
from lightning.pytorch import LightningDataModule, LightningModule
from tqdm import tqdm

from .datasets.files import write_atomic
from .datasets.kitti_io import DatasetError, error_message, find_cause
from .geometry import RegistrationMetrics, invert, pose_yaw, registration_success

SUMMARY_KEYS = (
    "n",
    "rte_mean",
    "rte_std",
    "rte_median",
    "rre_mean",
    "rre_std",
    "rre_median",
    "rre_geodesic_mean",
    "rre_geodesic_median",
    "success_rate",
)


class UserError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


def build_parser() -> ArgumentParser:
    from . import datasets, models, solvers  # noqa: F401  (short class names in configs)

    parser = ArgumentParser(
        prog="deepi2p evaluate",
        description="Run the pose solvers on a split and write metrics.json, per_sample.csv and figures.",
        exit_on_error=True,
    )
    parser.add_argument("--config", action=ActionConfigFile, help="config file(s) of `deepi2p fit` (default: the config.yaml that fit saved in the checkpoint's run folder)")
    parser.add_subclass_arguments(LightningModule, "model", required=True, help="the model (and its solvers)")
    parser.add_subclass_arguments(LightningDataModule, "data", required=True, help="the data module")
    # keys of a `deepi2p fit` config (and of the config.yaml a run saves) that evaluation does not use
    for key in ("trainer", "optimizer", "lr_scheduler"):
        parser.add_argument(f"--{key}", type=dict | None, default=None, help="accepted from fit configs; unused here")
    parser.add_argument("--seed_everything", type=int | bool | None, default=None, help="accepted from fit configs")
    parser.add_argument("--weights_only", type=bool | None, default=None, help="accepted from fit configs")
    parser.add_argument("--ckpt_path", type=str | None, default=None, help="checkpoint of `deepi2p fit`")
    parser.add_argument("--oracle", type=bool, default=False, help="give the solvers the ground-truth labels")
    parser.add_argument("--label_noise", type=float, default=0.0, help="with --oracle: flip each label with this probability")
    parser.add_argument("--boundary_noise", type=float, default=0.0, help="with --oracle: flip (p=0.5) labels within this many m of the frustum boundary")
    parser.add_argument("--split", type=str, default="test", help="val or test")
    parser.add_argument("--max_batches", type=int | None, default=None, help="evaluate only this many batches")
    parser.add_argument("--device", type=str, default="cpu", help="cpu, cuda, cuda:1, ...")
    parser.add_argument("--output", type=str, default="runs/evaluate", help="folder for metrics.json, CSV and figures")
    parser.add_argument("--overwrite", type=bool, default=False, help="replace an earlier evaluation in --output")
    return parser


def check_device(name: str) -> torch.device:
    """``name`` as a torch device this machine has, or a UserError saying why not."""
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise UserError(f"--device {name}: not a torch device (cpu, cuda, cuda:1, mps)") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise UserError(f"--device {name}: this machine has no usable CUDA GPU; use --device cpu")
        if device.index is not None and device.index >= count:
            raise UserError(f"--device {name}: this machine has {count} CUDA GPU(s) (cuda:0 to cuda:{count - 1})")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise UserError(f"--device {name}: MPS is not available here; use --device cpu")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise UserError(f"--device {name}: use cpu, cuda or mps")
    return device


def read_checkpoint(path: str) -> dict:
    """The contents of a Lightning checkpoint file, or a :class:`UserError` naming it."""
    if not Path(path).is_file():
        raise UserError(f"{path}: checkpoint not found")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # a corrupt file raises anything from pickle / zip
        raise UserError(f"{path}: not a readable checkpoint ({type(error).__name__}: {error})") from None
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise UserError(f"{path}: not a Lightning checkpoint (no state_dict)")
    return checkpoint


def check_checkpoint_fits(model: LightningModule, checkpoint: dict, path: str) -> None:
    """Raise a :class:`UserError` naming ``path`` when ``checkpoint``'s weights
    are not the ones ``model`` has (other keys or shapes: a checkpoint of
    another config), before ``load_state_dict`` fails with its traceback."""
    state = checkpoint["state_dict"]
    own = model.state_dict()
    missing = [key for key in own if key not in state]
    unexpected = [key for key in state if key not in own]
    reshaped = [
        f"{key} {tuple(state[key].shape)} here {tuple(value.shape)}"
        for key, value in own.items()
        if key in state and hasattr(state[key], "shape") and tuple(state[key].shape) != tuple(value.shape)
    ]
    problems = [
        f"{len(keys)} {what} ({', '.join(keys[:3])}{', ...' if len(keys) > 3 else ''})"
        for what, keys in (("missing", missing), ("unexpected", unexpected), ("of another shape", reshaped))
        if keys
    ]
    if problems:
        config = Path(path).parent.parent / "config.yaml"
        trained = f"; it was trained with {config}" if config.is_file() else ""
        raise UserError(
            f"{path}: checkpoint does not fit the configured {type(model).__name__}: weights {'; '.join(problems)}"
            f"{trained}: give the config it was trained with, or another checkpoint"
        )


def load_checkpoint(model: LightningModule, path: str) -> None:
    """Load the weights of a ``deepi2p fit`` checkpoint into ``model`` (built from the config)."""
    checkpoint = read_checkpoint(path)
    check_checkpoint_fits(model, checkpoint, path)
    model.load_state_dict(checkpoint["state_dict"], strict=True)


def evaluate(
    model: LightningModule,
    datamodule: LightningDataModule,
    split: str = "test",
    max_batches: int | None = None,
    device: str = "cpu",
) -> tuple[dict, list[dict], dict]:
    """Evaluate ``model`` (its ``solve`` hook) on a split of ``datamodule``.

    Returns ``(summary, rows, first)``: the metrics.json content, per-pair rows and
    the first batch with its labels (for the classification figure)."""
    if split not in ("val", "test"):
        raise UserError(f"--split must be val or test, got {split!r}")
    datamodule.setup("validate" if split == "val" else "test")
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    model = model.to(device).eval()
    metrics: dict[str, RegistrationMetrics] = {}
    seconds: dict[str, float] = {}
    pairs: dict[str, list[dict]] = {}
    rows: list[dict] = []
    correct = total = intersection = union = 0
    first: dict = {}
    total_batches = len(loader) if max_batches is None else min(max_batches, len(loader))
    with torch.no_grad():
        for batch_idx, batch in enumerate(tqdm(loader, total=total_batches, desc=f"evaluate {split}", unit="batch")):
            if batch_idx == total_batches:
                break
            batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
            out = model(batch)
            labels, results, times = model.solve(batch, out, batch_idx)
            pair_accuracy = torch.full((len(batch["G_gt"]),), math.nan)
            if "frustum" in labels:
                given = labels["frustum"] > 0.5 if labels["frustum"].is_floating_point() else labels["frustum"]
                truth = batch["frustum_label"].bool()
                pair_accuracy = (given == truth).float().mean(1).cpu()
                correct += int((given == truth).sum())
                total += given.numel()
                intersection += int((given & truth).sum())
                union += int((given | truth).sum())
                if not first:
                    first = {"batch": batch, "frustum": given, "labels": labels, "solvers": getattr(model, "solvers", [])}
            true_yaw = pose_yaw(batch["G_gt"].cpu().double())
            for name, result in results.items():
                metrics.setdefault(name, RegistrationMetrics()).update(result.pose.cpu(), batch["G_gt"].cpu())
                seconds[name] = seconds.get(name, 0.0) + times[name]
                # signed heading error in (-pi, pi]: inv(G_pred) @ G_gt's yaw
                yaw_error = pose_yaw(invert(result.pose.cpu().double()) @ batch["G_gt"].cpu().double())
                for i in range(len(result.pose)):
                    pairs.setdefault(name, []).append(
                        {
                            "solver": name,
                            "sequence": batch["sequence"][i] if "sequence" in batch else "",
                            "image_frame": int(batch["image_frame"][i]) if "image_frame" in batch else -1,
                            "cloud_frame": int(batch["cloud_frame"][i]) if "cloud_frame" in batch else -1,
                            "solver_success": bool(result.success[i]),
                            "cost": float(result.cost[i]),
                            "true_yaw_deg": math.degrees(float(true_yaw[i])),
                            "yaw_error_deg": math.degrees(float(yaw_error[i])),
                            "frustum_accuracy": float(pair_accuracy[i]),
                        }
                    )
    # the per-pair errors the metrics already computed, in the order of the pairs
    for name, metric in metrics.items():
        errors = metric.per_sample()
        success = registration_success(errors["rte"], errors["rre"])
        for i, pair in enumerate(pairs[name]):
            rows.append({
                **pair,
                "rte": float(errors["rte"][i]),
                "rre": float(errors["rre"][i]),
                "rre_geodesic": float(errors["rre_geodesic"][i]),
                "success": bool(success[i]),
            })
    summary = {
        "split": split,
        "frustum_accuracy": correct / total if total else None,
        "frustum_iou": intersection / union if union else None,
        "solvers": {},
    }
    for name, metric in metrics.items():
        computed = {key: float(value) for key, value in metric.compute().items()}
        entry = {key: computed[key] for key in SUMMARY_KEYS}
        entry["n"] = int(entry["n"])
        entry["time_per_frame"] = seconds[name] / max(entry["n"], 1)
        summary["solvers"][name] = entry
    return summary, rows, first


def format_table(summary: dict) -> str:
    """The metrics as a fixed-width table for the terminal."""
    header = f"{'solver':<28} {'n':>5} {'RTE mean':>9} {'RTE med':>8} {'RRE mean':>9} {'RRE med':>8} {'success':>8} {'s/frame':>8}"
    lines = [header, "-" * len(header)]
    for name, m in summary["solvers"].items():
        lines.append(
            f"{name:<28} {m['n']:>5d} {m['rte_mean']:>9.3f} {m['rte_median']:>8.3f} {m['rre_mean']:>9.3f} "
            f"{m['rre_median']:>8.3f} {m['success_rate']:>8.1%} {m['time_per_frame']:>8.3f}"
        )
    if summary.get("frustum_accuracy") is not None:
        lines.append(
            f"labels given to the solvers: frustum accuracy {summary['frustum_accuracy']:.2%}, "
            f"inside-class IoU {summary['frustum_iou'] or 0.0:.2%}"
        )
    return "\n".join(lines)


def write_outputs(output: Path, summary: dict, rows: list[dict], first: dict) -> None:
    """metrics.json (atomically), per_sample.csv and the figures into ``output``."""
    from .figures import accuracy_by_yaw, classification_figure, error_histograms, solver_iterations_figure, yaw_error_histogram

    table = io.StringIO(newline="")
    writer = csv.DictWriter(table, fieldnames=list(rows[0]) if rows else ["solver"])
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(output / "per_sample.csv", table.getvalue().encode())
    errors: dict[str, dict[str, list]] = {}
    for row in rows:
        entry = errors.setdefault(row["solver"], {"rte": [], "rre": [], "yaw_error": [], "success": []})
        entry["rte"].append(row["rte"])
        entry["rre"].append(row["rre"])
        entry["yaw_error"].append(row["yaw_error_deg"])
        entry["success"].append(row["success"])
    if errors:
        error_histograms(errors, output / "histograms.png")
        yaw_error_histogram({name: e["yaw_error"] for name, e in errors.items()}, output / "yaw_errors.png")
        # the pairs of one solver: each solver sees the same pairs and labels
        pairs = [row for row in rows if row["solver"] == rows[0]["solver"]]
        accuracy_by_yaw(
            [row["true_yaw_deg"] for row in pairs], [row["frustum_accuracy"] for row in pairs],
            {name: e["success"] for name, e in errors.items()}, output / "accuracy_by_yaw.png",
        )
    if first:
        batch = first["batch"]
        classification_figure(
            batch["image"][0], batch["points"][0], batch["G_gt"][0], batch["K"][0],
            batch["frustum_label"][0], first["frustum"][0], output / "classification.png",
        )
        solver_iterations_figure(first.get("solvers", []), batch, first["labels"], output / "iterations.png")
    # metrics.json last: its presence says the evaluation finished.
    write_atomic(output / "metrics.json", (json.dumps(_finite(summary), indent=2) + "\n").encode())


def _finite(value):
    # JSON has no Infinity: failed solves give infinite means, written as null.
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _flag(argv: list[str], name: str) -> str | None:
    """The value of ``name`` in ``argv`` (``--name V`` or ``--name=V``; the last wins)."""
    value = None
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def run_config(ckpt_path: str) -> Path | None:
    """The ``config.yaml`` that ``deepi2p fit`` saved in the run folder of
    ``ckpt_path`` (``<run>/checkpoints/x.ckpt`` -> ``<run>/config.yaml``), or None."""
    for folder in (Path(ckpt_path).parent.parent, Path(ckpt_path).parent):
        if (folder / "config.yaml").is_file():
            return folder / "config.yaml"
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not any(a.split("=")[0] in ("--config", "--model", "--data", "-h", "--help", "--print_config") for a in argv):
        ckpt_path = _flag(argv, "--ckpt_path")
        saved = run_config(ckpt_path) if ckpt_path else None
        if saved is None:
            beside = f"; no config.yaml in the run folder of {ckpt_path}" if ckpt_path else ""
            print(f"deepi2p evaluate: error: give --config CONFIG (the config of `deepi2p fit`){beside}", file=sys.stderr)
            return 2
        # the run's own config first, so the command line still overrides it
        print(f"deepi2p evaluate: using the run's config {saved}")
        argv = ["--config", str(saved), *argv]
    cfg = parser.parse_args(argv)
    output = Path(cfg.output)
    if cfg.ckpt_path is not None or cfg.oracle:
        # the checkpoint's weights replace the ImageNet ones (and oracle labels
        # need none): an evaluation machine, often offline, need not fetch them
        for key, value in (("pretrained", False), ("weights_path", None)):
            if f"model.init_args.image_encoder.init_args.{key}" in cfg:
                cfg[f"model.init_args.image_encoder.init_args.{key}"] = value
    try:
        if (output / "metrics.json").exists() and not cfg.overwrite:
            raise UserError(f"{output / 'metrics.json'} exists: choose another --output or pass --overwrite true")
        check_device(cfg.device)
        if cfg.ckpt_path is None and not cfg.oracle:
            raise UserError("give --ckpt_path CHECKPOINT, or --oracle true to evaluate the solvers on ground-truth labels")
        objects = parser.instantiate(cfg)
        model, datamodule = objects.model, objects.data
        if not hasattr(model, "solve"):
            raise UserError(f"{type(model).__name__} has no solve hook: it cannot be evaluated")
        if cfg.ckpt_path is not None:
            load_checkpoint(model, cfg.ckpt_path)
        if cfg.oracle:
            model.configure_oracle(True, cfg.label_noise, cfg.boundary_noise)
        summary, rows, first = evaluate(model, datamodule, cfg.split, cfg.max_batches, cfg.device)
        summary.update(checkpoint=cfg.ckpt_path, oracle=cfg.oracle, label_noise=cfg.label_noise, boundary_noise=cfg.boundary_noise)
        write_outputs(output, summary, rows, first)
    except UserError as error:
        print(f"deepi2p evaluate: error: {error}", file=sys.stderr)
        return 2
    except Exception as error:
        # a data or set-up problem, also when jsonargparse wrapped it while
        # building the model or the data: its own message, no traceback
        from .models import WeightsUnavailableError

        cause = find_cause(error, (DatasetError, FileNotFoundError, WeightsUnavailableError))
        if cause is None and not isinstance(error, ValueError):
            raise
        print(f"deepi2p evaluate: error: {error_message(cause or error)}", file=sys.stderr)
        return 2
    print(format_table(summary))
    print(f"wrote {output / 'metrics.json'}, per_sample.csv, histograms.png, classification.png, iterations.png, yaw_errors.png, accuracy_by_yaw.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
