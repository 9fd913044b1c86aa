"""Frames per second of the synthetic world generator.

Measures, for the default sensors (64 x 1024 lidar scan plus a 1241 x 376
image): rendering alone in one process, rendering plus PNG / .bin writing in
one process, and ``generate`` end to end with ``--workers`` processes (worker
start-up included). Not a test: run it by hand and copy the table into
benchmarks/RESULTS.md.

    .venv/bin/python benchmarks/bench_synth.py [--frames 30] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

from deepi2p.synth import SynthConfig, build_world, generate, render_frame
from deepi2p.synth.writer import _write_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=30, help="frames per measurement (default 30)")
    parser.add_argument("--workers", type=int, default=2, help="processes for the generate measurement (default 2)")
    args = parser.parse_args()
    config = SynthConfig()
    load = os.getloadavg()[0]

    start = time.perf_counter()
    world = build_world(0, 0, args.frames, config)
    world_s = time.perf_counter() - start
    render_frame(world, 0)  # first-touch costs (page faults, caches) out of the measurement

    start, cpu = time.perf_counter(), time.process_time()
    points = sum(len(render_frame(world, i).scan) for i in range(args.frames))
    render_fps = args.frames / (time.perf_counter() - start)
    # CPU seconds do not count time other processes took from this one: the rate on an idle core.
    render_cpu_fps = args.frames / (time.process_time() - cpu)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "single"
        generate(out, sequences=1, frames=1, config=config, progress=False)  # folders and world, then time the frames
        start = time.perf_counter()
        _write_frames(out, 0, 0, args.frames, config, list(range(args.frames)), frozenset())
        write_fps = args.frames / (time.perf_counter() - start)

        start = time.perf_counter()
        generate(
            Path(tmp) / "parallel", sequences=1, frames=args.frames, config=config, workers=args.workers, progress=False
        )
        generate_fps = args.frames / (time.perf_counter() - start)

    print(
        f"machine: {platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} CPU cores, "
        f"load average {load:.1f} before, {os.getloadavg()[0]:.1f} after"
    )
    print(
        f"sensors: {config.beams} x {config.columns} scan, {config.width} x {config.height} image; "
        f"{points / args.frames:.0f} points per scan"
    )
    print(f"| measurement ({args.frames} frames) | frames/s |")
    print("|---|---|")
    print(f"| build_world (scene + drive), once per sequence | {world_s:.2f} s |")
    print(f"| render_frame, 1 process | {render_fps:.1f} |")
    print(f"| render_frame, 1 process, per CPU second | {render_cpu_fps:.1f} |")
    print(f"| render + write PNG/.bin, 1 process | {write_fps:.1f} |")
    print(f"| generate, {args.workers} workers, end to end | {generate_fps:.1f} |")


if __name__ == "__main__":
    main()
