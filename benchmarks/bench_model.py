"""Forward + backward time and peak memory of the DeepI2P classifier.

    python benchmarks/bench_model.py                       # CPU: full and demo sizes
    python benchmarks/bench_model.py --device cuda --steps 20   # GPU: training steps per second

``full``: the paper's KITTI model (20480 points, 160 x 512, ResNet-34, nodes
128 / 64, batch 8). ``demo``: the small configuration for CPU training
(ResNet-18 with narrow projections, 4096 points, 64 x 256, nodes 64 / 32).
A step is forward, loss, backward and an Adam update; the median step is
reported. Each configuration runs in its own process, so the CPU peak memory
(peak RSS of that process, Python and torch included) is its own; on GPU it is
``torch.cuda.max_memory_allocated``.
"""

from __future__ import annotations

import argparse
import platform
import resource
import subprocess
import sys
import time

import torch

from deepi2p.geometry import frustum_labels, grid_labels, invert, random_yaw_pose, transform_points
from deepi2p.models import AttentionFusion, Decoder, ResNetEncoder, SONetEncoder
from deepi2p.tasks import DeepI2P

CONFIGS = {
    "demo": dict(points=4096, image_size=(64, 256), batch=8),
    "full": dict(points=20480, image_size=(160, 512), batch=8),
}


def build(name: str) -> DeepI2P:
    size = CONFIGS[name]["image_size"]
    if name == "full":
        parts = dict(
            point_encoder=SONetEncoder(),
            image_encoder=ResNetEncoder("resnet34"),
            fusion=AttentionFusion(size),
            decoder=Decoder(),
        )
    else:
        parts = dict(
            point_encoder=SONetEncoder(num_nodes=(64, 32), k=16, channels=(32, 64, 128)),
            image_encoder=ResNetEncoder("resnet18", channels=(64, 128, 128)),
            fusion=AttentionFusion(size, (32, 64), 128, hidden=64),
            decoder=Decoder((32, 64, 128), (64, 128, 128), channels=(128, 64, 64), k_interp=16),
        )
    return DeepI2P(**parts, image_size=size)


def make_batch(name: str, device: str) -> dict[str, torch.Tensor]:
    cfg = CONFIGS[name]
    B, N, (H, W) = cfg["batch"], cfg["points"], cfg["image_size"]
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[W / 2, 0.0, W / 2], [0.0, W / 2, H / 2], [0.0, 0.0, 1.0]]).expand(B, 3, 3).clone()
    G = random_yaw_pose(B, generator=g)
    cam = (torch.rand(B, N, 3, generator=g) * 2 - 1) * torch.tensor([40.0, 2.0, 40.0])
    points = transform_points(invert(G), cam)
    batch = {
        "image": torch.rand(B, 3, H, W, generator=g),
        "points": points,
        "features": torch.rand(B, N, 1, generator=g),
        "frustum_label": frustum_labels(points, G, K, (H, W)),
        "grid_label": grid_labels(points, G, K, (H, W)),
    }
    return {k: v.to(device) for k, v in batch.items()}


def bench(name: str, device: str, steps: int, warmup: int) -> dict[str, float]:
    model = build(name).to(device)
    batch = make_batch(name, device)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)

    def step() -> None:
        loss = model.training_losses(model(batch), batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    for _ in range(warmup):
        step()
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        step()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    if device == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    median = sorted(times)[len(times) // 2]
    return {
        "step_s": median,
        "steps_per_s": 1 / median,
        "peak_mib": peak,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--row", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.row:
        name = args.configs[0]
        cfg = CONFIGS[name]
        r = bench(name, args.device, args.steps, args.warmup)
        H, W = cfg["image_size"]
        print(
            f"| {name} | {cfg['points']} | {H}x{W} | {cfg['batch']} | {r['params_m']:.1f} | "
            f"{r['step_s']:.2f} | {r['steps_per_s']:.2f} | {r['peak_mib']:.0f} |",
            flush=True,
        )
        return
    machine = (
        torch.cuda.get_device_name()
        if args.device == "cuda"
        else f"{platform.processor() or platform.machine()}, {args.threads} threads"
    )
    print(f"# torch {torch.__version__}, {args.device}: {machine}")
    print("| config | points | image | batch | params (M) | step (s) | steps/s | peak memory (MiB) |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.configs:
        command = [
            sys.executable,
            __file__,
            "--row",
            "--configs",
            name,
            "--device",
            args.device,
            "--steps",
            str(args.steps),
            "--warmup",
            str(args.warmup),
            "--threads",
            str(args.threads),
        ]
        subprocess.run(command, check=True)


if __name__ == "__main__":
    main()
