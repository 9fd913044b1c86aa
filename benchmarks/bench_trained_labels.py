"""Solver variants on a trained model's labels.

Runs the model of a ``deepi2p fit`` checkpoint once over the validation split
(``--split val``, the default: the variants are compared to choose one, so
never on the test split; ``--split test`` reports a chosen one), keeps
its frustum probabilities and grid cells, then solves every pair with each
variant of ``bench_label_noise.VARIANTS`` (frustum labels: the probabilities,
which the solver thresholds at 0.5) and of ``GRID_VARIANTS`` (grid labels,
``grid_cells=True``) on exactly those labels (batches of 8, as ``deepi2p
evaluate``), so the variants differ only in the solver.

    python benchmarks/bench_trained_labels.py --config configs/synthetic.yaml \\
        --ckpt_path runs/synthetic/csv/version_0/checkpoints/last.ckpt [--seeds 0 1 2 3]

Prints a markdown table for benchmarks/RESULTS.md. ``--true_cells 0.5`` gives
half of the points the model labels inside correctly (drawn at random) their
true grid cell first: what the grid variants would do with a better grid head.
``--reclassify 2`` wraps every variant in two re-classification passes
(``Reclassified(solver, passes=2)``: the cloud moved into the estimated camera
frame, classified and solved again, within ``--reclassify_radius`` m of the
pose before it); the first pass's labels are still the same for every
variant. ``--dof 3d`` solves every variant in 6 DoF (the paper's Inv.Proj. 3D).
"""

from __future__ import annotations

import argparse
import platform
import time
from typing import get_args

import numpy as np
import torch
from bench_label_noise import GRID_VARIANTS, VARIANTS

from deepi2p.build import build
from deepi2p.geometry import registration_errors, registration_success
from deepi2p.solvers import PAPER_COST, InverseProjectionSolver, Reclassified
from deepi2p.solvers.core import Dof
from deepi2p.tasks.deepi2p_module import predicted_labels

# what a re-classification pass needs of each pair besides the labels
MODEL_INPUTS = ("image", "points", "features", "nodes1", "nodes2", "K", "G_gt")


def model_labels(
    config: str, ckpt_path: str, seed: int | None = None, keep_inputs: bool = False, split: str = "val"
) -> dict:
    """The ``split``'s (``val`` or ``test``) points, K, G_gt, true labels and the model's probabilities.

    ``seed``: the data module's seed of the test draws (each frame's ``G_r`` and
    point sample), instead of the config's: another seed is another set of pairs.
    ``keep_inputs``: also keep the model's inputs (``MODEL_INPUTS``) and the model
    itself (key ``model``), for re-classification passes.
    """
    overrides = [] if seed is None else ["--data.init_args.seed", str(seed)]
    built = build(config, overrides=overrides, ckpt_path=ckpt_path)
    model, datamodule = built.model, built.data
    datamodule.setup("validate" if split == "val" else "test")
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    model.eval()
    keep: dict[str, list] = {"points": [], "prob": [], "grid": [], "truth": [], "true_grid": [], "K": [], "G_gt": []}
    inputs = [key for key in MODEL_INPUTS if key not in keep] if keep_inputs else []  # kept as the batch has them
    keep.update({key: [] for key in inputs})
    with torch.no_grad():
        for batch in loader:
            labels = predicted_labels(model(batch))
            for key, value in (
                ("points", batch["points"]),
                ("prob", labels["frustum"].float()),
                ("grid", labels["grid"]),
                ("truth", batch["frustum_label"].bool()),
                ("true_grid", batch["grid_label"]),
                ("K", batch["K"]),
                ("G_gt", batch["G_gt"]),
            ):
                keep[key].append(value)
            for key in inputs:
                keep[key].append(batch[key])
            image_size = tuple(batch["image"].shape[-2:])
    data = {key: torch.cat(values) for key, values in keep.items()}
    data["image_size"] = image_size
    if keep_inputs:
        data["model"] = model
    return data


def cells_right(grid: torch.Tensor, true_grid: torch.Tensor, mask: torch.Tensor) -> float:
    """Share of the ``mask``ed points whose grid cell is the true one."""
    return (grid[mask] == true_grid[mask]).float().mean().item()


def radius(text: str) -> float | None:
    """``--reclassify_radius``: metres > 0, or 'none'."""
    if text.lower() == "none":
        return None
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0 m or 'none', got {text}")
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/synthetic.yaml")
    parser.add_argument("--ckpt_path", required=True)
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument(
        "--split",
        choices=("val", "test"),
        default="val",
        help="the split solved (default val: comparing variants chooses one)",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="*",
        default=None,
        help="seeds of the test draws (G_r, point sample), one test split each, all pooled: "
        "4 seeds = 4 x 150 pairs, for a rate with half the binomial error (default: the config's seed)",
    )
    parser.add_argument(
        "--true_cells",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="an upper bound for better grid heads: give this fraction (drawn at random, seed 0) of the points the "
        "model labels inside correctly their true cell before the grid variants solve (default 0: the model's cells)",
    )
    parser.add_argument(
        "--reclassify",
        type=int,
        default=0,
        metavar="PASSES",
        help="re-classification passes after each solve, as Reclassified(solver, PASSES) "
        "(default 0: labels of one pass)",
    )
    parser.add_argument(
        "--reclassify_radius",
        type=radius,
        default=2.0,
        metavar="M",
        help="how far (m) each pass's solve searches around the pose before it, as Reclassified(radius=M); "
        "'none': the solver's full search every pass (default 2, as configs/synthetic.yaml)",
    )
    parser.add_argument(
        "--dof",
        choices=get_args(Dof),
        default="2d",
        help="every variant's degrees of freedom (default 2d, the configs'; 3d: the paper's Inv.Proj. 3D)",
    )
    every = {**VARIANTS, **GRID_VARIANTS}
    parser.add_argument("--variants", nargs="*", default=list(every), choices=list(every))
    args = parser.parse_args()
    if not 0.0 <= args.true_cells <= 1.0:
        parser.error(f"--true_cells must be a fraction in [0, 1], got {args.true_cells}")
    if args.reclassify < 0:
        parser.error(f"--reclassify must be >= 0, got {args.reclassify}")
    keep_inputs = args.reclassify > 0
    splits = [
        model_labels(args.config, args.ckpt_path, seed, keep_inputs, args.split) for seed in (args.seeds or [None])
    ]
    data = {key: torch.cat([split[key] for split in splits]) for key in splits[0] if key not in ("image_size", "model")}
    data["image_size"] = splits[0]["image_size"]
    model = splits[0].get("model")
    predicted, truth = data["prob"] > 0.5, data["truth"]
    n = len(truth)
    both = predicted & truth  # the points whose cell the grid variants use and the truth defines
    cells = (
        f"cells right for {cells_right(data['grid'], data['true_grid'], both):.2%} "
        "of the points correctly labelled inside"
    )
    if args.true_cells > 0:
        draw = torch.rand(data["grid"].shape, generator=torch.Generator().manual_seed(0)) < args.true_cells
        data["grid"] = torch.where(both & draw, data["true_grid"], data["grid"])
        cells += f" ({cells_right(data['grid'], data['true_grid'], both):.2%} with --true_cells {args.true_cells:g})"
    print(
        f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
        f"torch {torch.__version__}"
    )
    print(
        f"{n} test pairs (test-draw seeds: {args.seeds or 'the config'}), {args.reclassify} re-classification passes"
        f"{f' (radius {args.reclassify_radius} m)' if args.reclassify else ''}; "
        f"model labels: frustum accuracy {(predicted == truth).float().mean():.2%}, "
        f"inside IoU {both.sum() / (predicted | truth).sum():.2%}, {cells}\n"
    )
    print(
        f"| InverseProjectionSolver (dof {args.dof}) | success | RTE mean / median (m) | RRE mean / median (deg) "
        "| s / frame |"
    )
    print("|---|---|---|---|---|")
    for name in args.variants:
        # the variant's options over the paper's cost
        solver = InverseProjectionSolver(**{**PAPER_COST, **every[name], "dof": args.dof})
        labels = data["grid"] if solver.grid_cells else data["prob"]
        wrapped = Reclassified(solver, args.reclassify, args.reclassify_radius) if keep_inputs else None
        poses, solved, start = [], [], time.perf_counter()
        for i in range(0, n, args.batch_size):
            items = slice(i, i + args.batch_size)
            if keep_inputs:
                batch = {key: data[key][items] for key in MODEL_INPUTS}
                with torch.no_grad():
                    result = wrapped.solve(
                        batch, {solver.label_kind: labels[items]}, lambda moved: predicted_labels(model(moved))
                    )
            else:
                result = solver(data["points"][items], labels[items], data["K"][items], data["image_size"])
            poses.append(result.pose)
            solved.append(result.success.cpu())
        seconds = (time.perf_counter() - start) / n
        errors = registration_errors(torch.cat(poses), data["G_gt"])
        rte, rre = errors["rte"].numpy(), errors["rre"].numpy()
        success = registration_success(errors["rte"], errors["rre"], solved=torch.cat(solved)).float().mean().item()
        print(
            f"| {name} | {success:.1%} | {rte.mean():.2f} / {np.median(rte):.2f} "
            f"| {rre.mean():.2f} / {np.median(rre):.2f} | {seconds:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
