"""The GPU recipe: the full-size KITTI model trained under the paper's protocol
on the synthetic world for a fixed time, then its speed and held-out success.

    python benchmarks/bench_gpu.py --world data/synthetic_paper --minutes 5

The network is configs/kitti.yaml's (20480 points, 160 x 512, ResNet-34 without
ImageNet weights, nodes 128 / 64, batch 8); the data is the world of
configs/synthetic_paper.yaml (generate it first with ``deepi2p fit --config
configs/synthetic_paper.yaml --trainer.max_steps 0`` or ``deepi2p synth``) read
at KITTI's size: yaw uniform in [-pi, pi], +-10 m along x and z, same-frame
pairs. Prints one JSON object: training steps/s (after ``--warmup`` steps),
peak GPU memory, the network's inference ms per frame, the configured solver's
ms per frame at 20480 points, and frustum accuracy and success on
``--test_batches`` batches of the held-out test sequence. On a CPU (``--device
cpu``) it runs the same code, only slowly: a check that the recipe works.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch
from lightning.pytorch import Callback, Trainer

from deepi2p.build import build
from deepi2p.datasets import Augmentation, Preprocessing, SyntheticDataModule
from deepi2p.scoring import evaluate
from deepi2p.tasks.deepi2p_module import predicted_labels

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "kitti.yaml"


class StepTimer(Callback):
    """Wall time of the training steps after the first ``warmup``, up to the
    end of the last one (not what runs after ``fit``)."""

    def __init__(self, warmup: int) -> None:
        self.warmup, self.steps, self.start, self.seconds = warmup, 0, None, 0.0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.warmup:
            sync()
            self.start = time.perf_counter()
        elif trainer.global_step > self.warmup and self.start is not None:
            sync()
            self.steps, self.seconds = trainer.global_step - self.warmup, time.perf_counter() - self.start

    def steps_per_second(self) -> float | None:
        return self.steps / self.seconds if self.steps else None


def sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def kitti_model():
    """configs/kitti.yaml's DeepI2P without ImageNet weights (none can be fetched offline)."""
    return build(CONFIG, pretrained=False).model


@torch.no_grad()
def timed(fn, repeats: int) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        sync()
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--world", default="data/synthetic_paper", help="the synthetic world (14 sequences: 12 train, 1 val, 1 test)"
    )
    parser.add_argument("--num_sequences", type=int, default=14)
    parser.add_argument("--minutes", type=float, default=5.0, help="training time")
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--warmup", type=int, default=10, help="steps before the timing starts")
    parser.add_argument("--test_batches", type=int, default=10, help="held-out batches scored")
    parser.add_argument("--num_workers", type=int, default=8)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--precision", default=None, help="default: bf16-mixed on a GPU, 32-true on a CPU")
    args = parser.parse_args()
    gpu = args.device.startswith("cuda")
    data = SyntheticDataModule(
        args.world,
        num_sequences=args.num_sequences,
        world_seed=1,
        pairing="same_frame",
        preprocessing=Preprocessing(num_points=20480, image_size=(160, 512)),
        augmentation=Augmentation(rotation_range=(0.0, torch.pi, 0.0), translation_range=(10.0, 0.0, 10.0)),
        batch_size=args.batch_size,
        num_workers=args.num_workers,
    )
    model = kitti_model()
    timer = StepTimer(args.warmup)
    trainer = Trainer(
        accelerator="gpu" if gpu else "cpu",
        devices=1,
        precision=args.precision or ("bf16-mixed" if gpu else "32-true"),
        max_time={"seconds": int(args.minutes * 60)},
        max_epochs=-1,
        limit_val_batches=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        callbacks=[timer],
    )
    if gpu:
        torch.cuda.reset_peak_memory_stats()
    start = time.time()
    trainer.fit(model, datamodule=data)
    trained = time.time() - start
    peak = torch.cuda.max_memory_allocated() / 2**30 if gpu else None

    model = model.to(args.device).eval()
    data.setup("test")
    batch = next(iter(data.test_dataloader()))
    batch = {k: v.to(args.device) if torch.is_tensor(v) else v for k, v in batch.items()}
    B = len(batch["points"])
    with torch.autocast(args.device.split(":")[0], dtype=torch.bfloat16, enabled=gpu):
        inference = timed(lambda: model(batch), 5) / B
    out = model(batch)
    labels = predicted_labels(out)
    solver = model.solvers[0]
    image_size = tuple(batch["image"].shape[-2:])
    solve = timed(lambda: solver(batch["points"], labels[solver.label_kind], batch["K"], image_size), 3) / B
    summary, _, _ = evaluate(model, data, "test", args.test_batches, args.device)
    result = {
        "device": torch.cuda.get_device_name(0) if gpu else platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "batch_size": args.batch_size,
        "trained_s": round(trained, 1),
        "steps": trainer.global_step,
        "train_steps_per_s": timer.steps_per_second(),
        "peak_gpu_memory_gib": peak,
        "inference_ms_per_frame": 1000 * inference,
        "solver": solver.name,
        "solver_ms_per_frame": 1000 * solve,
        "test_pairs": next(iter(summary["solvers"].values()))["n"],
        "test_frustum_accuracy": summary["frustum_accuracy"],
        "test_success": {name: m["success_rate"] for name, m in summary["solvers"].items()},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
