"""``deepi2p prepare-oxford``: the command line of :mod:`deepi2p.datasets.oxford_prepare`."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ..datasets.oxford_prepare import PROG, run
from ..errors import DatasetError


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Build the Oxford RobotCar layout of DeepI2P (clouds every 2 m from 100 m of front "
        "pushbroom scans, demosaiced centre images, poses, train.txt / val.txt / test.txt) from the raw release.",
    )
    p.add_argument("--raw", type=Path, required=True, help="folder of raw traversals (and extrinsics/)")
    p.add_argument("--out", type=Path, required=True, help="output folder (the Oxford dataset root)")
    p.add_argument("--extrinsics", type=Path, help="robotcar-dataset-sdk extrinsics folder (default: RAW/extrinsics)")
    p.add_argument("--traversals", nargs="+", help="traversal names (default: every RAW subfolder with lms_front/)")
    p.add_argument(
        "--val", nargs="+", help="validation traversals (default: the one before the last, given three or more)"
    )
    p.add_argument("--test", nargs="+", help="test traversals (default: the last one, given two or more)")
    p.add_argument("--poses", choices=("auto", "vo", "ins"), default="auto", help="pose source (auto: VO, else INS)")
    p.add_argument("--cloud-interval", type=float, default=2.0, help="metres between clouds (2)")
    p.add_argument("--accumulation", type=float, default=100.0, help="metres of scans per cloud (100)")
    p.add_argument("--voxel", type=float, default=0.1, help="voxel grid in metres, 0 disables (0.1)")
    p.add_argument(
        "--skip-seconds", type=float, default=20.0, help="seconds left out at the start while VO settles (20)"
    )
    p.add_argument(
        "--night-brightness",
        type=float,
        default=0.15,
        help="skip traversals whose mean image brightness (0-1) is below this, 0 disables (0.15)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = parser().parse_args(argv)
    except SystemExit as exit:
        return int(exit.code or 0)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    try:
        return run(args)
    except DatasetError as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
