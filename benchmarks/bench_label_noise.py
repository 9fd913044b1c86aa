"""Registration from noisy frustum labels (issue 9): solver variants side by side.

Oracle labels of ``same_frame`` pairs, corrupted by the noise models of
:mod:`deepi2p.solvers.noise`: (a) random flips at 2, 5, 10%; (b) flips within
1 and 2 m of the frustum's side planes; (c) a network-like pattern (far points
just outside the image edges labelled inside). Frames: the shared real KITTI
sample and a synthetic street world (``deepi2p.synth``, written in the KITTI
layout and read back by the same dataset class). Every variant sees the same
corrupted labels; the paper's cost (Cauchy(1), lowest cost wins) is the baseline.

    python benchmarks/bench_label_noise.py [--perturbations 2] [--synthetic_frames 8]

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

from deepi2p.solvers import ROBUST_OPTIONS, InverseProjectionSolver, corrupt_labels
from deepi2p.synth.writer import generate

SIZE = (160, 512)

VARIANTS = {
    "paper (cauchy 1 px, min cost)": {},
    "consensus": {"selection": "consensus"},
    "min outside + consensus": {"outside_residual": "min", "selection": "consensus"},
    "cauchy 5 px + consensus": {"loss_scale": 5.0, "selection": "consensus"},
    "truncated 30 px + consensus": {"loss": "truncated", "loss_scale": 30.0, "selection": "consensus"},
    "metres, min outside": {"residual_units": "metres", "outside_residual": "min"},
    "metres, min outside, 2 m margin": {"residual_units": "metres", "outside_residual": "min", "margin": 2.0},
    "min outside + consensus + 2 m boundary hypothesis": {
        "outside_residual": "min", "selection": "consensus", "boundary_margin": 2.0,
    },  # fmt: skip
    "huber 5 px + consensus": {"loss": "huber", "loss_scale": 5.0, "selection": "consensus"},
    "capped behind 100 px + consensus": {"max_behind": 100.0, "selection": "consensus"},
    "robust default + inlier refinement 20 px": {**ROBUST_OPTIONS, "inlier_threshold": 20.0},
    # the configs' default: the same with the paper's sum residual in the coarse search
    "robust default (coarse sum, min outside, consensus, 2 m boundary)": ROBUST_OPTIONS,
    # the dead zone's width against the band of boundary errors
    "robust default, 1 m boundary": {**ROBUST_OPTIONS, "boundary_margin": 1.0},
    "robust default, 3 m boundary": {**ROBUST_OPTIONS, "boundary_margin": 3.0},
}

NOISES = {
    "clean": {},
    "random 2%": {"flip_rate": 0.02},
    "random 5%": {"flip_rate": 0.05},
    "random 10%": {"flip_rate": 0.10},
    "boundary 1 m": {"boundary_distance": 1.0},
    "boundary 2 m": {"boundary_distance": 2.0},
    "boundary 3 m": {"boundary_distance": 3.0},
    "network-like": {"far_edge_probability": 0.5},
}


def corrupted(problems: list[dict], noise: dict, seed: int = 0) -> list[torch.Tensor]:
    """The labels of each problem under ``noise`` (one generator for the set)."""
    generator = torch.Generator().manual_seed(seed)
    return [
        corrupt_labels(p["frustum_label"][None], p["points"][None], p["G_gt"][None], p["K"][None], SIZE,
                       generator=generator, **noise)[0]  # fmt: skip
        for p in problems
    ]


def table(name: str, problems: list[dict], device: torch.device, variants: dict) -> None:
    print(f"\n### {name}: {len(problems)} pairs, dof=2d; success / median RTE (m) / median RRE (deg) / s per frame\n")
    print("| noise | flipped | " + " | ".join(variants) + " | time vs the first |")
    print("|---|---|" + "---|" * (len(variants) + 1))
    solvers = [InverseProjectionSolver(**args) for args in variants.values()]
    for noise_name, noise in NOISES.items():
        labels = corrupted(problems, noise)
        flipped = np.mean([(lab != p["frustum_label"]).float().mean().item() for lab, p in zip(labels, problems)])
        # Variants take turns on each problem, so a machine that speeds up or
        # slows down during the run (this VM does, by +-20%) shifts them alike.
        runs: list[dict] = [{"ok": [], "rte": [], "rre": [], "seconds": []} for _ in solvers]
        for p, lab in zip(problems, labels):
            for solver, r in zip(solvers, runs):
                one = run_solver(solver, [p], device, noise=lambda _: lab)
                for key in r:
                    r[key] += one[key]
        cells = [
            f"{100 * np.mean(r['ok']):.0f}% / {np.median(r['rte']):.2f} / {np.median(r['rre']):.2f} / "
            f"{statistics.median(r['seconds']):.2f}"
            for r in runs
        ]
        base = statistics.median(runs[0]["seconds"])
        ratios = " / ".join(f"{statistics.median(r['seconds']) / base:.2f}x" for r in runs[1:])
        print(f"| {noise_name} | {100 * flipped:.1f}% | " + " | ".join(cells) + f" | {ratios} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=ROOT)
    parser.add_argument("--device", default="cpu")
    # Under a shared, loaded CPU 2 threads ran 3x slower than 1 (OpenMP spin-waits).
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--perturbations", type=int, default=1, help="random G_r per real frame")
    parser.add_argument("--synthetic_frames", type=int, default=8, help="0 skips the synthetic world")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    variants = {name: VARIANTS[name] for name in args.variants}
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
          f"device {device}, torch {torch.__version__}")  # fmt: skip
    table("Real KITTI (shared sample)", kitti_problems(args.root, args.perturbations), device, variants)
    if args.synthetic_frames:
        with tempfile.TemporaryDirectory() as world:
            generate(world, sequences=1, frames=args.synthetic_frames, seed=0)
            table("Synthetic street world", kitti_problems(Path(world), 1), device, variants)


if __name__ == "__main__":
    main()
