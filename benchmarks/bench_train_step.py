"""Where a training step of a config's model goes, and how fast it runs.

Builds the model and the data of a ``deepi2p fit`` config (default: the demo,
``configs/synthetic.yaml``), takes real training batches from its loader (the
world must exist: ``deepi2p synth`` or a first ``deepi2p fit``), and runs
forward, the module's own loss, backward and an Adam update in float32 (or
``--precision bf16``) on ``--threads`` threads:

- the median step time and steps/s over ``--steps`` steps after a warm-up;
- with ``--profile``, one step under ``torch.profiler``: the forward time of
  each part (point encoder, image encoder, fusion, decoder, heads), the loss
  and the backward, and the operators with the most self time;
- the data loader's own rate (samples/s of one worker), to see whether it
  can starve the step;
- with ``--fit_workers``, the rate of the same steps inside ``Trainer.fit``
  as ``deepi2p fit`` runs them (the config's loader with that many workers,
  its callbacks and checkpoints; no validation, logger or progress bar),
  measured after ``--warmup`` steps: what the loader, the callbacks and
  Lightning add to the bare step;
- with ``--variants``, the same steps side by side on fresh copies of the
  model: ``eager`` (as ``deepi2p fit`` runs it), ``channels_last`` (the image
  encoder's input in NHWC) and ``compile`` (``torch.compile`` of the model,
  its compile time reported apart; needs a C++ compiler on CPU).

    .venv/bin/python benchmarks/bench_train_step.py [--config configs/synthetic.yaml] [--threads 2] [--profile]
    .venv/bin/python benchmarks/bench_train_step.py --variants eager channels_last compile
    .venv/bin/python benchmarks/bench_train_step.py --fit_workers 0 1 2
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import statistics
import time
from pathlib import Path

import torch

PARTS = ("point_encoder", "image_encoder", "fusion", "decoder", "frustum_head", "grid_head")
VARIANTS = ("eager", "channels_last", "compile")


def model_and_data(config: str, batch_size: int | None):
    from deepi2p.build import build

    args = ["--data.init_args.num_workers", "0"]
    if batch_size is not None:
        args += ["--data.init_args.batch_size", str(batch_size)]
    built = build(config, overrides=args, pretrained=False)
    return built.model, built.data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/synthetic.yaml")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--batch_size", type=int, help="default: the config's")
    parser.add_argument("--precision", choices=["32", "bf16"], default="32")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--top", type=int, default=20, help="operators listed by self time")
    parser.add_argument("--variants", nargs="*", choices=VARIANTS, help="compare these ways of running the step")
    parser.add_argument(
        "--fit_workers", nargs="*", type=int, help="steps/s inside Trainer.fit with these loader workers"
    )
    args = parser.parse_args()
    if args.fit_workers:
        fit_rates(args)
        return
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model, data = model_and_data(args.config, args.batch_size)
    data.setup("fit")
    loader = iter(data.train_dataloader())
    batches = [next(loader) for _ in range(args.warmup + args.steps)]
    model.train()
    optimizer = model.configure_optimizers()["optimizer"]
    autocast = (
        (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if args.precision == "bf16" else contextlib.nullcontext
    )

    def step(batch) -> None:
        with autocast():
            loss = model.training_losses(model(batch), batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def timed(step) -> tuple[float, float]:
        """(seconds of the warm-up steps, median seconds of the timed steps)."""
        start = time.perf_counter()
        for batch in batches[: args.warmup]:
            step(batch)
        warmup = time.perf_counter() - start
        times = []
        for batch in batches[args.warmup :]:
            start = time.perf_counter()
            step(batch)
            times.append(time.perf_counter() - start)
        return warmup, statistics.median(times)

    B = len(batches[0]["points"])
    print(
        f"# {Path(args.config).name}: {platform.processor() or platform.machine()}, {args.threads} threads, "
        f"torch {torch.__version__}, precision {args.precision}, batch {B}"
    )
    if args.variants:
        compare(args, timed, autocast)
        return
    _, median = timed(step)
    print(f"step {median:.3f} s (median of {args.steps}), {1 / median:.2f} steps/s")

    # the loader alone: samples per second of one worker's work
    dataset = data.train_dataloader().dataset
    start = time.perf_counter()
    count = 16
    for i in range(count):
        dataset[i]
    rate = count / (time.perf_counter() - start)
    print(
        f"data: {rate:.1f} samples/s in one process "
        f"({rate / B:.2f} batches/s per worker; the step needs {1 / median:.2f})"
    )

    if not args.profile:
        return
    from torch.profiler import ProfilerActivity, profile, record_function

    scopes = {}

    def enter(name):
        def hook(module, inputs):
            scopes[name] = record_function(f"forward: {name}")
            scopes[name].__enter__()

        return hook

    def leave(name):
        def hook(module, inputs, output):
            scopes.pop(name).__exit__(None, None, None)

        return hook

    handles = []
    for name in PARTS:
        part = getattr(model, name)
        handles += [part.register_forward_pre_hook(enter(name)), part.register_forward_hook(leave(name))]
    batch = batches[-1]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        with record_function("forward + loss"), autocast():
            loss = model.training_losses(model(batch), batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        with record_function("backward"):
            loss.backward()
        with record_function("optimizer"):
            optimizer.step()
    for handle in handles:
        handle.remove()
    events = {e.key: e for e in prof.key_averages()}
    total = sum(events[k].cpu_time_total for k in ("forward + loss", "backward", "optimizer") if k in events)
    print("\n| part of one step | ms | share |\n|---|---|---|")
    for key in ("forward + loss", *(f"forward: {name}" for name in PARTS), "backward", "optimizer"):
        if key in events:
            ms = events[key].cpu_time_total / 1e3
            print(f"| {key} | {ms:.0f} | {events[key].cpu_time_total / total:.0%} |")
    print("\n| operator (self time) | ms | share | calls |\n|---|---|---|---|")
    ops = sorted(
        (e for e in prof.key_averages() if not e.key.startswith(("forward", "backward", "optimizer"))),
        key=lambda e: e.self_cpu_time_total,
        reverse=True,
    )
    for e in ops[: args.top]:
        print(f"| {e.key} | {e.self_cpu_time_total / 1e3:.0f} | {e.self_cpu_time_total / total:.0%} | {e.count} |")


def compare(args, timed, autocast) -> None:
    """Each of ``args.variants`` on a fresh model of the same seed, the same batches."""
    print(
        f"\n| variant | step s (median of {args.steps}) | steps/s | vs eager | first {args.warmup} steps s |\n"
        "|---|---|---|---|---|"
    )
    eager = None
    for variant in args.variants:
        torch.manual_seed(0)
        model, _ = model_and_data(args.config, args.batch_size)
        model.train()
        if variant == "channels_last":
            model.image_encoder.to(memory_format=torch.channels_last)
        forward = torch.compile(model) if variant == "compile" else model
        optimizer = model.configure_optimizers()["optimizer"]

        def step(batch) -> None:
            if variant == "channels_last":
                batch = {**batch, "image": batch["image"].contiguous(memory_format=torch.channels_last)}
            with autocast():
                loss = model.training_losses(forward(batch), batch)["loss"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

        warmup, median = timed(step)
        eager = median if variant == "eager" else eager
        versus = f"{eager / median:.2f}x" if eager else "-"
        print(f"| {variant} | {median:.3f} | {1 / median:.2f} | {versus} | {warmup:.1f} |")


def fit_rates(args) -> None:
    """Steps/s of ``Trainer.fit`` on the config for each of ``args.fit_workers``."""
    import tempfile

    from bench_gpu import StepTimer

    from deepi2p.build import build
    from deepi2p.trainer import DeepI2PTrainer

    precision = {"32": "32-true", "bf16": "bf16-mixed"}[args.precision]
    print(
        f"# {Path(args.config).name}: {platform.processor() or platform.machine()}, {args.threads} threads, "
        f"torch {torch.__version__}, precision {precision}, inside Trainer.fit"
    )
    print(f"\n| loader workers | steps/s (steps {args.warmup + 1}-{args.warmup + args.steps}) |\n|---|---|")
    for workers in args.fit_workers:
        with tempfile.TemporaryDirectory() as root:
            built = build(args.config, overrides=["--data.init_args.num_workers", str(workers)], pretrained=False)
            timer = StepTimer(args.warmup)
            trainer = DeepI2PTrainer(
                accelerator="cpu",
                devices=1,
                max_steps=args.warmup + args.steps,
                limit_val_batches=0,
                logger=False,
                enable_progress_bar=False,
                enable_checkpointing=False,
                precision=precision,
                default_root_dir=root,
                callbacks=[timer],
            )
            torch.set_num_threads(args.threads)
            trainer.fit(built.model, built.data)
        print(f"| {workers} | {timer.steps_per_second():.2f} |")


if __name__ == "__main__":
    main()
