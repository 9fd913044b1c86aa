"""``deepi2p evaluate``: run a split through a model and its pose solvers, in
the model's own test loop (``Trainer.test``; the per-pair record is the
module's :class:`~deepi2p.models.registration_module.PairRecord`).

Takes the same config files as ``deepi2p fit`` (model, data, solvers) and a
checkpoint, or ``--oracle true`` to give the solvers the ground-truth labels
(optionally corrupted: ``--label_noise 0.05``). Writes into ``--output``:

- ``metrics.json``: per solver ``n``, ``rte_mean``, ``rte_std``, ``rte_median``,
  ``rre_mean``, ``rre_std``, ``rre_median``, ``rre_geodesic_mean``,
  ``success_rate`` (a failed solve is never a success), ``failure_rate`` (the
  share of solves the solver reported as failed), ``time_per_frame``; and ``frustum_accuracy`` and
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

import contextlib
import csv
import io
import json
import logging
import math
import warnings
from pathlib import Path

import torch
from lightning.pytorch import LightningDataModule, LightningModule, Trainer

from .datasets.files import write_atomic
from .geometry import random_yaw_pose, registration_errors, registration_success
from .solvers import OracleLabels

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
    "failure_rate",
)


# The weights the repository ships (trained on the synthetic world alone):
# what `deepi2p evaluate` and `deepi2p register` use when given no checkpoint.
SHIPPED_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "deepi2p_synthetic.ckpt"
# SyntheticDataModule's settings of the world it generates, which KittiDataModule has not
_WORLD_SETTINGS = ("num_sequences", "frames", "world_seed", "realism", "clutter_density")


def shipped_weights() -> str:
    """The path of the shipped weights, or a :class:`UserError` when this install has none."""
    if not SHIPPED_WEIGHTS.is_file():
        raise UserError(f"{SHIPPED_WEIGHTS}: the shipped weights are not in this install; give a checkpoint")
    return str(SHIPPED_WEIGHTS)


def checkpoint_config(checkpoint: dict, root: str | None = None) -> dict:
    """The ``{"model", "data"}`` config that a ``deepi2p fit`` checkpoint was
    trained with, from the settings it carries (its model's and data module's
    hyperparameters), with the data's ``root`` replaced by ``root`` when given.
    A synthetic-world data module whose ``root`` holds no generated world
    (no ``synth.json``) becomes a :class:`~deepi2p.datasets.KittiDataModule`
    with the same preprocessing and protocol: a real KITTI-layout folder is
    read as KITTI, never generated into."""
    from .synth.writer import read_manifest

    def component(settings: dict | None, what: str) -> dict:
        if not settings or "_class_path" not in settings:
            raise UserError(f"the checkpoint holds no {what} settings (not saved by `deepi2p fit`): give --config")
        init = {k: v for k, v in settings.items() if not k.startswith("_")}
        return {"class_path": settings["_class_path"], "init_args": init}

    model = component(checkpoint.get("hyper_parameters"), "model")
    data = component(checkpoint.get("datamodule_hyper_parameters"), "data")
    if root is not None:
        data["init_args"]["root"] = root
    if data["class_path"].endswith(".SyntheticDataModule") and read_manifest(data["init_args"]["root"]) is None:
        data["class_path"] = "deepi2p.datasets.KittiDataModule"
        for key in (*_WORLD_SETTINGS, "train_sequences", "val_sequences", "test_sequences"):
            data["init_args"].pop(key, None)
    return {"model": model, "data": data}


class UserError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


# what a weights-only checkpoint keeps of a training checkpoint
_WEIGHTS_KEYS = ("state_dict", "hyper_parameters", "hparams_name", "datamodule_hyper_parameters",
                 "datamodule_hparams_name", "deepi2p_solvers", "epoch", "global_step", "pytorch-lightning_version")


def export_weights(ckpt_path: str, out: str, overwrite: bool = False) -> Path:
    """Write the weights and settings of a ``deepi2p fit`` checkpoint to
    ``out`` (no optimiser state, loops or callbacks: a third of the size),
    which ``deepi2p evaluate`` and ``register`` read with no config file."""
    target = Path(out)
    if target.exists() and not overwrite:
        raise UserError(f"{target} exists: pass overwrite=True to replace it")
    checkpoint = read_checkpoint(ckpt_path)
    kept = {key: checkpoint[key] for key in _WEIGHTS_KEYS if key in checkpoint}
    buffer = io.BytesIO()
    torch.save(kept, buffer)
    write_atomic(target, buffer.getvalue())
    return target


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
    labels: OracleLabels | None = None,
) -> tuple[dict, list[dict], dict]:
    """Evaluate ``model`` on a split of ``datamodule`` through its own test
    loop (Lightning's ``Trainer.test``: the ``test_step`` that ``deepi2p fit``
    runs, its solvers given the network's labels or those of ``labels``,
    ground truth, optionally corrupted).

    Returns ``(summary, rows, first)``: the metrics.json content, per-pair rows and
    the first batch with its labels (for the classification figure)."""
    if split not in ("val", "test"):
        raise UserError(f"--split must be val or test, got {split!r}")
    target = check_device(device)
    datamodule.setup("validate" if split == "val" else "test")
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    accelerator = {"cuda": "gpu"}.get(target.type, target.type)
    model.label_source = labels
    try:
        with _quiet_lightning():
            trainer = Trainer(
                accelerator=accelerator,
                devices=[target.index] if target.index is not None else 1,
                logger=False,
                enable_checkpointing=False,
                enable_model_summary=False,
                limit_test_batches=1.0 if max_batches is None else max_batches,
            )
            trainer.test(model, dataloaders=loader, verbose=False)
    finally:
        model.label_source = None
    record = model.records["test"]
    summary = {
        "split": split,
        "frustum_accuracy": record.correct / record.total if record.total else None,
        "frustum_iou": record.intersection / record.union if record.union else None,
        "solvers": {},
        # everything the test loop logged (losses, a depth network's errors, ...)
        "logged": {name: float(value) for name, value in trainer.callback_metrics.items() if value.numel() == 1},
    }
    for name, computed in model.registration_results["test"].items():
        entry = {key: computed[key] for key in SUMMARY_KEYS}
        entry["n"] = int(entry["n"])
        entry["time_per_frame"] = record.seconds[name] / max(entry["n"], 1)
        summary["solvers"][name] = entry
    return summary, record.rows(model.registration_errors["test"]), record.first


@contextlib.contextmanager
def _quiet_lightning():
    """Lightning's start-up lines (accelerators, tips, batch limits) and its
    pytree deprecation warning left out of an evaluation's output."""
    logger = logging.getLogger("lightning.pytorch")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)")
            yield
    finally:
        logger.setLevel(level)


def trivial_baselines(datamodule, split: str = "test", seed: int = 0) -> dict:
    """What a model that learned nothing scores on ``split``: the accuracy of
    labelling every point outside, and the success rates of two guessed poses:
    the unperturbed one (identity: what the augmentation is centred on) and a
    random yaw drawn from the augmentation's own yaw range."""
    loader = datamodule.test_dataloader() if split == "test" else datamodule.val_dataloader()
    augmentation = getattr(datamodule, "options", {}).get("augmentation")
    yaw_range = float(augmentation.rotation_range[1]) if augmentation is not None else math.pi
    generator = torch.Generator().manual_seed(seed)
    outside = total = pairs = 0
    successes = {"identity": 0, "random_yaw": 0}
    for batch in loader:
        labels = batch["frustum_label"].bool()
        outside += int((~labels).sum())
        total += labels.numel()
        guesses = {
            "identity": torch.eye(4).expand(len(labels), 4, 4),
            "random_yaw": random_yaw_pose(len(labels), yaw_range, (0.0, 0.0, 0.0), generator=generator),
        }
        for name, guess in guesses.items():
            errors = registration_errors(guess, batch["G_gt"])
            successes[name] += int(registration_success(errors["rte"], errors["rre"]).sum())
        pairs += len(labels)
    return {
        "all_outside_accuracy": outside / max(total, 1),
        "inside_fraction": 1 - outside / max(total, 1),
        "identity_success_rate": successes["identity"] / max(pairs, 1),
        "random_yaw_success_rate": successes["random_yaw"] / max(pairs, 1),
        "random_yaw_range": yaw_range,
    }



def format_table(summary: dict) -> str:
    """The metrics as a fixed-width table for the terminal."""
    header = (f"{'solver':<28} {'n':>5} {'RTE mean':>9} {'RTE med':>8} {'RRE mean':>9} {'RRE med':>8} {'success':>8} "
              f"{'failed':>7} {'s/frame':>8}")
    lines = [header, "-" * len(header)]
    for name, m in summary["solvers"].items():
        lines.append(
            f"{name:<28} {m['n']:>5d} {m['rte_mean']:>9.3f} {m['rte_median']:>8.3f} {m['rre_mean']:>9.3f} "
            f"{m['rre_median']:>8.3f} {m['success_rate']:>8.1%} {m['failure_rate']:>7.1%} {m['time_per_frame']:>8.3f}"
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


def run_config(ckpt_path: str) -> Path | None:
    """The ``config.yaml`` that ``deepi2p fit`` saved in the run folder of
    ``ckpt_path`` (``<run>/checkpoints/x.ckpt`` -> ``<run>/config.yaml``), or None."""
    for folder in (Path(ckpt_path).parent.parent, Path(ckpt_path).parent):
        if (folder / "config.yaml").is_file():
            return folder / "config.yaml"
    return None

