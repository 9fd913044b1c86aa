"""How much a trained DeepI2P classifier relies on the image and on the
lidar intensity: its frustum labels on a KITTI-layout root as they are, with
every image blanked, with the images of a batch rolled by one (each cloud
meets another frame's image), with the intensities shuffled, and with each
cloud turned by +-1.2 deg about the camera's x axis (the ground's tilt in the
camera frame changed, the labels recomputed for the turned points).

If rolling the images costs nothing, the network reads the perturbation from
the cloud alone; if blanking them costs nothing, the image it is given tells
it nothing; if turning the cloud by a degree costs most of the IoU, the
network reads which way the camera looks from the ground's tilt. Not a test:
run it by hand and copy the table into benchmarks/RESULTS.md.

    .venv/bin/python benchmarks/bench_image_reliance.py --ckpt runs/synthetic/csv/version_0/checkpoints/final.ckpt \\
        --root ../shared/data/kitti_real_sample --sequences 0 --draws 4

The pairs are the checkpoint's protocol (its preprocessing and perturbation
ranges, same-frame pairing, validation-style fixed draws of seed 0).
"""

from __future__ import annotations

import argparse
import math

import torch

from deepi2p.datasets import KittiDataModule
from deepi2p.datasets.settings import Augmentation, Preprocessing
from deepi2p.geometry import grid_labels, invert, make_pose, rotation_about_axis, transform_points
from deepi2p.tasks import DeepI2P

TILT = 1.2  # degrees


def tilted(batch: dict, degrees: float, image_size: tuple[int, int]) -> dict:
    """``batch`` with each cloud turned by ``degrees`` about its camera's x
    axis (positive: the points ahead of the camera rise, ``y`` pointing
    down), its nodes with it, and its frustum and grid labels those of the
    turned points."""
    angle = torch.tensor(math.radians(degrees), dtype=torch.float64)
    turn = make_pose(rotation_about_axis(angle, 0), torch.zeros(3, dtype=torch.float64))
    G_gt = batch["G_gt"].double()
    # points are in the cloud's frame, P_camera = G_gt P: turn them in the camera's frame
    change = (invert(G_gt) @ turn @ G_gt).float()
    moved = {key: transform_points(change, batch[key]) for key in ("points", "nodes1", "nodes2") if key in batch}
    grid = grid_labels(moved["points"], batch["G_gt"], batch["K"], image_size)
    return batch | moved | {"grid_label": grid, "frustum_label": grid >= 0}


def variants(shift: int, image_size: tuple[int, int]) -> dict:
    """Name -> a change of the whole split's stacked batch."""
    return {
        "as given": lambda b: b,
        "images blanked (0)": lambda b: b | {"image": torch.zeros_like(b["image"])},
        f"images of the pair {shift} on": lambda b: b | {"image": b["image"].roll(shift, 0)},
        "intensities shuffled": lambda b: (
            b | {"features": b["features"].flatten()[torch.randperm(b["features"].numel())].view_as(b["features"])}
        ),
        f"cloud turned +{TILT} deg about the camera's x axis": lambda b: tilted(b, TILT, image_size),
        f"cloud turned -{TILT} deg about the camera's x axis": lambda b: tilted(b, -TILT, image_size),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="a DeepI2P checkpoint")
    parser.add_argument("--root", required=True, help="KITTI-layout root (sequences/NN/image_2, velodyne, calib.txt)")
    parser.add_argument("--sequences", nargs="+", default=["0"], help="sequence names (default 0)")
    parser.add_argument("--draws", type=int, default=1, help="perturbation draws per frame (default 1)")
    parser.add_argument("--max_batches", type=int, default=None, help="batches of 8 scored (default all)")
    args = parser.parse_args()
    torch.manual_seed(0)
    checkpoint = torch.load(args.ckpt, map_location="cpu", weights_only=False)
    settings = checkpoint["datamodule_hyper_parameters"]
    model = DeepI2P.load_from_checkpoint(args.ckpt, map_location="cpu").eval()
    sequences = [int(s) if s.isdigit() else s for s in args.sequences]
    data = KittiDataModule(
        root=args.root,
        pairing="same_frame",
        cameras=[2],
        train_sequences=sequences,
        val_sequences=sequences,
        test_sequences=sequences,
        eval_draws=args.draws,
        num_workers=0,
        preprocessing=Preprocessing(**settings["preprocessing"]),
        augmentation=Augmentation(**settings["augmentation"]),
    )
    batches = list(data.test_dataloader())[: args.max_batches]
    split = {k: torch.cat([b[k] for b in batches]) for k, v in batches[0].items() if torch.is_tensor(v)}
    pairs = len(split["points"])
    print(f"{pairs} pairs of {args.root} {args.sequences}, weights {args.ckpt}")
    print("| input | frustum accuracy | inside-class IoU |\n|---|---|---|")
    image_size = tuple(settings["preprocessing"]["image_size"])
    for name, change in variants(max(1, pairs // args.draws // 2), image_size).items():
        tp = fp = fn = correct = total = 0
        changed = change(dict(split))
        with torch.no_grad():
            for start in range(0, pairs, 8):
                batch = {k: v[start : start + 8] for k, v in changed.items()}
                predicted = model(batch)["frustum_logits"].argmax(1)
                label = batch["frustum_label"].long()
                tp += int(((predicted == 1) & (label == 1)).sum())
                fp += int(((predicted == 1) & (label == 0)).sum())
                fn += int(((predicted == 0) & (label == 1)).sum())
                correct += int((predicted == label).sum())
                total += label.numel()
        print(f"| {name} | {100 * correct / total:.2f}% | {100 * tp / (tp + fp + fn):.2f}% |")


if __name__ == "__main__":
    main()
