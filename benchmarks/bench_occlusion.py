"""What a scan sees that the camera does not: the occlusion of the paper's
nearby pairing against the same-frame pairing, on the synthetic world's test
sequence (configs/synthetic_paper.yaml + configs/synthetic_paper_nearby.yaml).

    python benchmarks/bench_occlusion.py [--per_sample runs/paper_tables_nearby/nearby/per_sample.csv]

For each test pair, the points of the preprocessed cloud that project into
the image under the true pose (the frustum label) are compared with the
camera's depth map (``depth_<camera>/``, ``deepi2p synth --depth``) at their
pixel: a point more than 0.5 m + 5% behind the surface the camera sees there
(or on a pixel of sky) is one the camera does not see; an 8 x 8 px cell of
the 64 x 256 image (32 px of KITTI's full-size image) that shows a surface
(not only sky) and holds no point of the frustum on that surface is image
the scan does not see. Prints both shares per pairing
(mean, median, 90th percentile over pairs) and the camera offset of the pairs;
with ``--per_sample`` (a ``deepi2p evaluate`` /
``bench_paper_protocol`` CSV of the nearby pairs) the success of each solver
on the pairs with less and more occlusion than the median. Chooses nothing.
"""

from __future__ import annotations

import argparse
import csv
import platform
from pathlib import Path

import numpy as np
import torch

from deepi2p.build import build
from deepi2p.geometry import invert, project_points_masked, transform_points

CELL = 8  # px of the network's image
CONFIGS = ("configs/synthetic_paper.yaml", "configs/synthetic_paper_nearby.yaml")
PAIRINGS = {
    "same_frame": [
        "--data.init_args.pairing",
        "same_frame",
        "--data.init_args.augmentation.translation_range",
        "[10,0,10]",
    ],
    "nearby": [],
}


def occlusion(sample: dict) -> tuple[float, float, float]:
    """``(hidden, unseen, offset)``: the share of the frustum's points the
    camera does not see, the share of the image's cells with a surface that
    hold no point, and the camera's distance (m) from the scan's frame."""
    G, depth = sample["G_gt"].double(), sample["depth"][0].double()
    cam = transform_points(G, sample["points"].double())[sample["frustum_label"]]
    uv, _ = project_points_masked(cam, sample["K"].double())
    z = cam[:, 2]
    u = uv[:, 0].floor().long().clamp(0, depth.shape[1] - 1)
    v = uv[:, 1].floor().long().clamp(0, depth.shape[0] - 1)
    seen = depth[v, u]
    hidden = (seen <= 0) | (z > seen * 1.05 + 0.5)
    H, W = depth.shape
    surface = (depth > 0).reshape(H // CELL, CELL, W // CELL, CELL).any(3).any(1)
    covered = torch.zeros_like(surface)
    covered[v[~hidden] // CELL, u[~hidden] // CELL] = True
    unseen = float((surface & ~covered).sum() / surface.sum().clamp_min(1))
    # G_gt = G_pc_cam inv(G_r): the camera centre in the raw scan's frame is the offset of the pair
    G_pc_cam = G @ sample["G_r"].double()
    hidden_share = float(hidden.float().mean()) if len(z) else float("nan")
    return hidden_share, unseen, float(torch.linalg.norm(invert(G_pc_cam)[:3, 3]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max_pairs", type=int, help="only the first pairs of the test split")
    parser.add_argument(
        "--per_sample", type=Path, help="per_sample.csv of a nearby evaluation (its rows in the split's order)"
    )
    args = parser.parse_args()
    print(f"Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}")
    print(
        "\n| pairing | pairs | frustum points the camera does not see: mean / median / 90th pct | "
        "image cells with a surface and no point: mean / median / 90th pct | camera offset (m): mean / max |"
    )
    print("|---|---|---|---|---|")
    shares, frames = {}, {}
    for pairing, overrides in PAIRINGS.items():
        data = build(
            *CONFIGS, overrides=["--data.init_args.depth", "true", "--data.init_args.num_workers", "0", *overrides]
        ).data
        data.setup("test")
        dataset = data.datasets["test"]
        count = len(dataset) if args.max_pairs is None else min(args.max_pairs, len(dataset))
        samples = (dataset[i] for i in range(count))
        measured, frames[pairing] = [], []
        for sample in samples:
            measured.append(occlusion(sample))
            frames[pairing].append((int(sample["image_frame"]), int(sample["cloud_frame"])))
        measured = np.array(measured)
        shares[pairing] = measured[:, 0]
        spread = [
            f"{np.nanmean(s):.1%} / {np.nanmedian(s):.1%} / {np.nanpercentile(s, 90):.1%}" for s in measured[:, :2].T
        ]
        print(
            f"| {pairing} | {count} | {spread[0]} | {spread[1]} | "
            f"{measured[:, 2].mean():.2f} / {measured[:, 2].max():.2f} |"
        )
    if args.per_sample is None:
        return
    with args.per_sample.open() as f:
        rows = list(csv.DictReader(f))
    share = shares["nearby"]
    median = float(np.nanmedian(share))
    print(f"\nSuccess on the nearby pairs by occlusion (median {median:.1%}), `{args.per_sample}`:\n")
    print("| solver | occlusion below the median | above |\n|---|---|---|")
    for solver in dict.fromkeys(row["solver"] for row in rows):
        own = [row for row in rows if row["solver"] == solver][: len(share)]
        if [(int(r["image_frame"]), int(r["cloud_frame"])) for r in own] != frames["nearby"][: len(own)]:
            raise SystemExit(
                f"{args.per_sample}: its {solver} rows are not the pairs measured here (other data settings?)"
            )
        success = np.array([row["success"] == "True" for row in own])
        low = share[: len(success)] <= median
        print(f"| {solver} | {success[low].mean():.1%} | {success[~low].mean():.1%} |")


if __name__ == "__main__":
    main()
