"""Registration from noisy frustum labels: solver variants side by side.

Oracle labels of ``same_frame`` pairs, corrupted by the noise models of
:mod:`deepi2p.solvers.noise`: (a) random flips at 2, 5, 10%; (b) flips within
1 and 2 m of the frustum's side planes; (c) a network-like pattern (far points
just outside the image edges labelled inside); (d) for the grid-cell variants
(``GRID_VARIANTS``, which take grid labels: the cells of the points labelled
inside), 40% of the cells moved to a neighbour, alone, with 5% flips, and all
of a pair's the same way (coherent).
Frames: the shared real KITTI
sample and a synthetic street world (``deepi2p.synth``, written in the KITTI
layout and read back by the same dataset class). Every variant sees the same
corrupted labels; the paper's cost (Cauchy(1), lowest cost wins) is the baseline.

    python benchmarks/bench_label_noise.py [--perturbations 2] [--synthetic_frames 8] \
        [--variants NAME ...] [--noises NAME ...]

Prints markdown tables for benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
from pathlib import Path

import numpy as np
import torch
from bench_solvers import ROOT, kitti_problems, run_solver

from deepi2p.solvers import (
    PAPER_COST,
    ROBUST_OPTIONS,
    FrustumCost,
    InverseProjectionSolver,
    corrupt_labels,
    grid_from_frustum,
    shift_cells,
)
from deepi2p.synth.writer import generate

SIZE = (160, 512)

# Each variant: what it changes in the paper's cost (deepi2p.solvers.PAPER_COST).
VARIANTS = {
    "paper (cauchy 1 px, min cost)": {},
    "consensus": {"selection": "consensus"},
    "min outside + consensus": {"outside_residual": "min", "selection": "consensus"},
    "cauchy 5 px + consensus": {"frustum_cost": FrustumCost(loss_scale=5.0), "selection": "consensus"},
    "min outside + consensus + 2 m boundary hypothesis": {
        "outside_residual": "min",
        "selection": "consensus",
        "boundary_margin": 2.0,
    },
    # the configs' default: the same with the paper's sum residual in the coarse search
    "robust default (coarse sum, min outside, consensus, 2 m boundary)": ROBUST_OPTIONS,
    # the dead zone's width against the band of boundary errors
    "robust default, 1 m boundary": {**ROBUST_OPTIONS, "boundary_margin": 1.0},
    "robust default, 3 m boundary": {**ROBUST_OPTIONS, "boundary_margin": 3.0},
}

# Grid labels (``grid_cells=True``): each point labelled inside held to its
# grid cell (configs/synthetic.yaml's solver; bench_trained_labels.py too).
GRID_VARIANTS = {
    "grid cells + min outside + consensus": {"grid_cells": True, "outside_residual": "min", "selection": "consensus"},
    "grid cells + min outside": {"grid_cells": True, "outside_residual": "min"},
    "grid cells, paper cost": {"grid_cells": True},
    "grid cells + consensus": {"grid_cells": True, "selection": "consensus"},
    "grid cells + robust default (coarse sum, min outside, consensus, 2 m boundary)": {
        "grid_cells": True,
        **ROBUST_OPTIONS,
    },
}

# `cell_shift`: the probability that a cell is moved to a neighbour, `coherent`:
# all of a pair's the same way (grid labels only; the frustum labels of such a
# row are those of the row without them).
NOISES = {
    "clean": {},
    "random 2%": {"flip_rate": 0.02},
    "random 5%": {"flip_rate": 0.05},
    "random 10%": {"flip_rate": 0.10},
    "boundary 1 m": {"boundary_distance": 1.0},
    "boundary 2 m": {"boundary_distance": 2.0},
    "boundary 3 m": {"boundary_distance": 3.0},
    "network-like": {"far_edge_probability": 0.5},
    "neighbour cells 40%": {"cell_shift": 0.4},
    "random 5% + neighbour cells 40%": {"flip_rate": 0.05, "cell_shift": 0.4},
    # every moved cell of a pair in one direction (the trained grid head's pattern)
    "coherent neighbour cells 40%": {"cell_shift": 0.4, "coherent": True},
}


def corrupted(problems: list[dict], noise: dict, seed: int = 0) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """The frustum and the grid labels of each problem under ``noise`` (one
    generator for the set; the cell shifts draw after every frustum flip, so a
    row with ``cell_shift`` has the frustum labels of the row without it)."""
    noise = dict(noise)
    cell_shift = noise.pop("cell_shift", 0.0)
    coherent = noise.pop("coherent", False)
    generator = torch.Generator().manual_seed(seed)
    frustum = [
        corrupt_labels(
            p["frustum_label"][None],
            p["points"][None],
            p["G_gt"][None],
            p["K"][None],
            SIZE,
            generator=generator,
            **noise,
        )[0]
        for p in problems
    ]
    grid = []
    for p, lab in zip(problems, frustum):
        cells = grid_from_frustum(
            lab[None], p["grid_label"][None], p["points"][None], p["G_gt"][None], p["K"][None], SIZE
        )
        grid.append(
            shift_cells(cells, SIZE, cell_shift, generator=generator, coherent=coherent)[0]
            if cell_shift > 0
            else cells[0]
        )
    return frustum, grid


def table(name: str, problems: list[dict], device: torch.device, variants: dict, noises: dict) -> None:
    print(f"\n### {name}: {len(problems)} pairs, dof=2d; success / median RTE (m) / median RRE (deg) / s per frame\n")
    print("| noise | flipped | " + " | ".join(variants) + " | time vs the first |")
    print("|---|---|" + "---|" * (len(variants) + 1))
    # each variant's options over the paper's cost
    solvers = [InverseProjectionSolver(**{**PAPER_COST, **args}) for args in variants.values()]
    done: dict[tuple, tuple[dict, str]] = {}  # a frustum-label variant's runs (and row) by its labels' noise
    for noise_name, noise in noises.items():
        frustum, grid = corrupted(problems, noise)
        flipped = np.mean([(lab != p["frustum_label"]).float().mean().item() for lab, p in zip(frustum, problems)])
        same = tuple(sorted((k, v) for k, v in noise.items() if k not in ("cell_shift", "coherent")))
        # Variants take turns on each problem, so a machine that speeds up or
        # slows down during the run (a shared 2-core AMD EPYC does, by +-20%)
        # shifts them alike.
        runs: list[dict] = [{"ok": [], "rte": [], "rre": [], "seconds": []} for _ in solvers]
        reused = [not s.grid_cells and (i, same) in done for i, s in enumerate(solvers)]
        for p, lab, cells in zip(problems, frustum, grid):
            for i, (solver, r) in enumerate(zip(solvers, runs)):
                if reused[i]:
                    continue
                one = run_solver(solver, [p], device, noise=lambda _: cells if solver.grid_cells else lab)
                for key in r:
                    r[key] += one[key]
        for i, solver in enumerate(solvers):
            if reused[i]:
                runs[i] = done[(i, same)][0]
            elif not solver.grid_cells:
                done[(i, same)] = (runs[i], noise_name)
        cells_text = [
            f"{100 * np.mean(r['ok']):.0f}% / {np.median(r['rte']):.2f} / {np.median(r['rre']):.2f} / "
            f"{statistics.median(r['seconds']):.2f}" + (f" (the labels of {done[(i, same)][1]})" if reused[i] else "")
            for i, r in enumerate(runs)
        ]
        base = statistics.median(runs[0]["seconds"])
        ratios = " / ".join(f"{statistics.median(r['seconds']) / base:.2f}x" for r in runs[1:])
        print(f"| {noise_name} | {100 * flipped:.1f}% | " + " | ".join(cells_text) + f" | {ratios} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=ROOT)
    parser.add_argument("--device", default="cpu")
    # Under a shared, loaded CPU 2 threads ran 3x slower than 1 (OpenMP spin-waits).
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--perturbations", type=int, default=1, help="random G_r per real frame (0 skips the real frames)"
    )
    parser.add_argument("--synthetic_frames", type=int, default=8, help="0 skips the synthetic world")
    every = {**VARIANTS, **GRID_VARIANTS}
    parser.add_argument("--variants", nargs="*", default=list(every), choices=list(every))
    parser.add_argument("--noises", nargs="*", default=list(NOISES), choices=list(NOISES))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    variants = {name: every[name] for name in args.variants}
    noises = {name: NOISES[name] for name in args.noises}
    print(
        f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
        f"device {device}, torch {torch.__version__}"
    )
    if args.perturbations:
        table("Real KITTI (shared sample)", kitti_problems(args.root, args.perturbations), device, variants, noises)
    if args.synthetic_frames:
        with tempfile.TemporaryDirectory() as world:
            generate(world, sequences=1, frames=args.synthetic_frames, seed=0)
            table("Synthetic street world", kitti_problems(Path(world), 1), device, variants, noises)


if __name__ == "__main__":
    main()
