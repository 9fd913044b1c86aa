"""Samples per second of one loader worker at the paper's KITTI settings.

20480 points, 160 x 512 crops, frustum and grid labels, 128 + 64 nodes, on the
shared real KITTI sample (same_frame pairing: it has no poses), in one process
with one torch thread, as a DataLoader worker runs (the DataLoader sets one
thread per worker).

    .venv/bin/python benchmarks/bench_datasets.py [--root ../shared/data/kitti_real_sample] [--samples 200]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import torch

from deepi2p.datasets import KittiOdometry, Preprocessing

SAMPLE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti_real_sample"


def bench(dataset: KittiOdometry, samples: int) -> float:
    dataset[0]  # warm the page cache and lazy imports
    start = time.perf_counter()
    for i in range(samples):
        dataset[i % len(dataset)]
    return samples / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=SAMPLE)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--cache-dir", type=Path, default=None, help="also time with a decoded-sample cache here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    settings = dict(
        pairing="same_frame", cameras=[2], preprocessing=Preprocessing(num_points=20480, num_nodes1=128, num_nodes2=64)
    )
    runs = {"train": dict(split="train"), "test": dict(split="test")}
    if args.cache_dir is not None:
        runs["train, cached"] = dict(split="train", cache_dir=args.cache_dir)
    for name, extra in runs.items():
        dataset = KittiOdometry(args.root, ["00"], **settings, **extra)
        print(f"{name:>14}: {bench(dataset, args.samples):6.1f} samples/s per worker")


if __name__ == "__main__":
    main()
