"""GT-ICP's minimum fitness, chosen on validation: the least share of
corresponding points at which a registration counts as solved.

GT-ICP (``deepi2p.solvers.GroundTruthICP``) starts at the true pose, so a
registration that finds little to hold on to ends near where it started and
would look like a success. This registers the validation pairs of a synthetic
world (configs/synthetic_paper.yaml's protocol with configs/monodepth.yaml's
registration: yaw +-pi, +-10 m, same-frame) against depth maps of known
quality, all with ``min_fitness`` 0: the ray-cast depth (a perfect network),
the same scaled by 0.8 and 1.25 (a network with a scale error), with 20%
per-pixel noise, and a constant 10 m (a network that learned nothing). Prints
each variant's fitness and success, and for each candidate ``min_fitness``
how many pairs it classifies rightly (accepted exactly where the registration
is a success: RTE < 2 m and RRE < 5 deg); the least candidate with the most
right is the choice. The test sequence is not read.

    python benchmarks/bench_gt_icp_fitness.py [--world data/gt_icp_fitness] [--frames 40]
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

import numpy as np
import torch

from deepi2p.build import build
from deepi2p.geometry import registration_errors, registration_success
from deepi2p.solvers import GroundTruthICP

CONFIGS = ("configs/synthetic_paper.yaml", "configs/monodepth.yaml")
CANDIDATES = np.round(np.arange(0.0, 0.96, 0.05), 2)


def variants(depth: torch.Tensor, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Depth maps ``(B, 1, H, W)`` of known quality made from the ray-cast ``depth``."""
    known = depth > 0
    noise = 1.0 + 0.2 * torch.randn(depth.shape, generator=generator)
    return {
        "ray-cast": depth,
        "x0.8": depth * 0.8,
        "x1.25": depth * 1.25,
        "20% noise": torch.where(known, depth * noise.clamp_min(0.1), depth),
        "constant 10 m": torch.full_like(depth, 10.0),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--world",
        type=Path,
        default=Path("data/gt_icp_fitness"),
        help="synthetic world with depth maps (generated there when absent)",
    )
    parser.add_argument("--frames", type=int, default=40, help="frames per sequence of a generated world")
    args = parser.parse_args()

    overrides = [
        "--data.init_args.root",
        str(args.world),
        "--data.init_args.num_sequences",
        "3",
        "--data.init_args.frames",
        str(args.frames),
        "--data.init_args.batch_size",
        "4",
        "--data.init_args.num_workers",
        "0",
    ]
    built = build(*CONFIGS, overrides=overrides, pretrained=False)
    model, data = built.model, built.data
    model.registrations = [GroundTruthICP()]  # every registration kept: min_fitness 0
    data.prepare_data()
    data.setup("validate")
    generator = torch.Generator().manual_seed(0)
    found: dict[str, dict[str, list]] = {}
    for index, batch in enumerate(data.val_dataloader()):
        for name, depth in variants(batch["depth"], generator).items():
            _, results, _ = model.solve(batch, depth, index)
            result = results["GT-ICP"]
            errors = registration_errors(result.pose, batch["G_gt"])
            entry = found.setdefault(name, {"fitness": [], "success": []})
            entry["fitness"] += (1.0 - result.cost).tolist()
            entry["success"] += registration_success(errors["rte"], errors["rre"], solved=result.success).tolist()
    print(
        f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads; "
        f"world {args.world}, validation sequence {data.sequences['val']}\n"
    )
    print("| depth | pairs | success | fitness median | fitness min / max |")
    print("|---|---|---|---|---|")
    for name, entry in found.items():
        fitness = np.array(entry["fitness"])
        print(
            f"| {name} | {len(fitness)} | {np.mean(entry['success']):.1%} | {np.median(fitness):.3f} | "
            f"{fitness.min():.3f} / {fitness.max():.3f} |"
        )
    fitness = np.concatenate([entry["fitness"] for entry in found.values()])
    success = np.concatenate([entry["success"] for entry in found.values()])
    right = [int(((fitness > 0) & (fitness >= t) == success).sum()) for t in CANDIDATES]
    print("\n| min_fitness | " + " | ".join(f"{t:.2f}" for t in CANDIDATES) + " |")
    print("|---|" + "---|" * len(CANDIDATES))
    print(f"| pairs classified rightly (of {len(fitness)}) | " + " | ".join(map(str, right)) + " |")
    print(f"\nchosen min_fitness: {CANDIDATES[int(np.argmax(right))]:.2f}")


if __name__ == "__main__":
    main()
