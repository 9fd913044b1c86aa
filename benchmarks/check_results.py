"""Re-run the headline rows of benchmarks/RESULTS.md and compare every digit.

The headline table's first column is each row's key. A row that the
repository's own files reproduce (the shipped weights, the shared real KITTI
frames, oracle labels) is re-run with today's code; its published digits are
read from RESULTS.md's table and the new numbers are rounded to the same places. A row that needs a
training run's checkpoint (not in the repository) is listed with the commit
that scored it and the command that trains it.

    python benchmarks/check_results.py [--rows shipped-sample oracle-sample] [--list]

Exit status 1 when a re-run digit differs from the published one (the row,
the published and the new digits are printed), 2 when the table names a key
this script does not know or misses one it does.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from deepi2p.files import SHIPPED_WEIGHTS

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "RESULTS.md"
HEADLINE = "## Headline numbers"
SAMPLE = "../shared/data/kitti_real_sample"
DEV = "../shared/data/kitti_real_dev"
RAW = "../shared/data/kitti_raw_drive"
# the paper's protocol on KITTI-layout folders without poses (README, "Pretrained weights")
PAPER_PROTOCOL = [
    "--data.init_args.pairing",
    "same_frame",
    "--data.init_args.cameras",
    "[2]",
    "--data.init_args.eval_draws",
    "4",
    "--data.init_args.augmentation.rotation_range",
    "[0,3.141592653589793,0]",
    "--data.init_args.augmentation.translation_range",
    "[10,0,10]",
]
DEV_ALL = "[" + ",".join(f"{i:02d}" for i in range(21)) + "]"


@dataclass(frozen=True)
class Rerun:
    """A row the repository reproduces: ``deepi2p evaluate`` with ``args``
    on the shipped weights."""

    args: tuple[str, ...]
    oracle: bool = False
    protocol: tuple[str, ...] = tuple(PAPER_PROTOCOL)  # for a row whose args name no config of their own


@dataclass(frozen=True)
class Trained:
    """A row that needs a training run's checkpoint."""

    commit: str  # the commit that scored the published digits
    command: str  # what trains the checkpoint (the row's section has the scoring command)


ROWS: dict[str, Rerun | Trained] = {
    "demo": Trained("9a3e9c0", "make demo"),
    "paper-configured": Trained("efee34b", "deepi2p demo --config configs/synthetic_paper.yaml"),
    "paper-invproj2d": Trained("efee34b", "deepi2p demo --config configs/synthetic_paper.yaml"),
    "paper-regression": Trained(
        "dfb78c4", "deepi2p fit --config configs/synthetic_paper.yaml --config configs/regression.yaml"
    ),
    "folds-shipped-recipe": Trained(
        "9e87cf6", "bench_real_folds.py --folds A B --recipes plain-ft=finetune:PLAIN.ckpt (PLAIN: folds-plain's)"
    ),
    "folds-plain": Trained("401ce54", "deepi2p fit --config configs/synthetic_paper.yaml"),
    "shipped-dev": Rerun(("--data.init_args.root", DEV, "--data.init_args.test_sequences", DEV_ALL)),
    "shipped-sample": Rerun(("--data.init_args.root", SAMPLE, "--data.init_args.test_sequences", "[00]")),
    "oracle-sample": Rerun(("--data.init_args.root", SAMPLE, "--data.init_args.test_sequences", "[00]"), oracle=True),
    "shipped-raw-nearby": Rerun(
        ("--config", "configs/kitti_raw.yaml", "--data.init_args.root", RAW, "--data.init_args.pairing", "nearby"),
        protocol=(),
    ),
    "nearby-invproj2d": Trained(
        "705b01a", "deepi2p fit --config configs/synthetic_paper.yaml --config configs/synthetic_paper_nearby.yaml"
    ),
    "nearby-regression": Trained(
        "a219b83",
        "OMP_NUM_THREADS=1 deepi2p fit --config configs/synthetic_paper.yaml "
        "--config configs/synthetic_paper_nearby.yaml --config configs/regression.yaml",
    ),
}

# headline columns -> how a re-run gives them (metrics.json of deepi2p evaluate)
COLUMNS = {
    "frustum acc / inside IoU": lambda m, s: [100 * m["frustum_accuracy"], 100 * m["frustum_iou"]],
    "success": lambda m, s: [100 * s["success_rate"]],
    "median RTE / RRE": lambda m, s: [s["rte_median"], s["rre_median"]],
}
NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def headline(text: str) -> dict[str, dict[str, str]]:
    """The headline table of RESULTS.md: ``{key: {column: cell}}``, the key
    being the first cell without its backticks."""
    section = text.split(HEADLINE, 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("|")]
    names = [cell.strip() for cell in lines[0].strip("|").split("|")]
    rows = {}
    for line in lines[2:]:
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        rows[cells[0].strip("`")] = dict(zip(names, cells))
    return rows


def published_numbers(cell: str) -> list[str]:
    """The numbers of a cell as written (``**9.4%**`` -> ``['9.4']``); links and
    brackets are not part of a cell the checker compares."""
    return NUMBER.findall(cell.replace("*", ""))


def rounded_like(published: list[str], values: list[float]) -> list[str]:
    """``values`` with as many decimals as the published numbers have."""
    return [f"{value:.{len(p.split('.')[1]) if '.' in p else 0}f}" for p, value in zip(published, values)]


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "deepi2p.cli", *args]


def run(command: list[str], log: Path) -> None:
    with open(log, "w") as out:
        if subprocess.run(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT).returncode:
            raise RuntimeError(f"{' '.join(command)} failed: see {log}")


def rerun(key: str, row: Rerun, folder: Path) -> dict:
    """The row's ``deepi2p evaluate`` summary (metrics.json)."""
    output = folder / key
    run(
        cli(
            "evaluate",
            "--ckpt_path",
            str(SHIPPED_WEIGHTS),
            *(["--oracle", "true"] if row.oracle else []),
            *row.protocol,
            *row.args,
            "--output",
            str(output),
        ),
        folder / f"{key}.log",
    )
    return json.loads((output / "metrics.json").read_text())


def compare(cells: dict[str, str], metrics: dict) -> list[tuple[str, str, str]]:
    """``(column, published, new)`` of every compared column whose digits differ."""
    (solver,) = metrics["solvers"].values()
    differ = []
    for column, of in COLUMNS.items():
        published = published_numbers(cells.get(column, ""))
        if not published:
            continue
        new = rounded_like(published, of(metrics, solver))
        if new != published:
            differ.append((column, " / ".join(published), " / ".join(new)))
    return differ


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="Keys: " + ", ".join(ROWS))
    parser.add_argument(
        "--rows", nargs="+", default=["*"], help="keys (or shell patterns) of the rows to check (default: all)"
    )
    parser.add_argument("--list", action="store_true", help="list the rows and how each is checked, run nothing")
    parser.add_argument(
        "--output", type=Path, default=None, help="folder for the re-runs' logs and metrics (default: a temporary one)"
    )
    args = parser.parse_args(argv)

    table = headline(RESULTS.read_text())
    unknown, missing = sorted(set(table) - set(ROWS)), sorted(set(ROWS) - set(table))
    if unknown or missing:
        print(
            f"check_results: RESULTS.md's headline keys and this script's differ: unknown {unknown}, missing {missing}"
        )
        return 2
    keys = [key for key in table if any(fnmatch.fnmatch(key, pattern) for pattern in args.rows)]
    if not keys:
        parser.error(f"--rows {' '.join(args.rows)} matches no key ({', '.join(table)})")

    folder = None if args.list else args.output or Path(tempfile.mkdtemp(prefix="check_results-"))
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    failed, start = [], time.monotonic()
    for i, key in enumerate(keys, 1):
        row, cells = ROWS[key], table[key]
        label = f"[{i}/{len(keys)}] {key}: {cells.get('result', '')}"
        if isinstance(row, Trained):
            print(
                f"{label}\n    needs a training run's checkpoint: scored by {row.commit}, trained by `{row.command}`",
                flush=True,
            )
            continue
        if args.list:
            print(
                f"{label}\n    re-run: deepi2p evaluate{' --oracle true' if row.oracle else ''}",
                flush=True,
            )
            continue
        print(f"{label}\n    re-running ...", end="", flush=True)
        row_start = time.monotonic()
        try:
            differ = compare(cells, rerun(key, row, folder))
        except RuntimeError as error:
            print(f" FAILED: {error}")
            failed.append(key)
            continue
        print(
            f" {time.monotonic() - row_start:.0f} s: {'DIFFERS' if differ else 'every digit as published'}", flush=True
        )
        for column, published, new in differ:
            print(f"    {column}: published {published}, now {new}")
        if differ:
            failed.append(key)
    if args.list:
        return 0
    print(
        f"check_results: {len(keys)} rows, {len(failed)} differ or failed ({', '.join(failed) or 'none'}), "
        f"{(time.monotonic() - start) / 60:.1f} min; logs and metrics in {folder}"
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
