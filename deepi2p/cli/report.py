"""``deepi2p report RUN_DIR ...``: the command line of :mod:`deepi2p.comparison`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..comparison import html_table, markdown_table, plot_curves, summarise_run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="deepi2p report",
        description="Compare runs: a Markdown and HTML table of final metrics and a PNG of their validation curves.",
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (each holding a CSV log and/or metrics.json)")
    parser.add_argument(
        "--output", type=Path, default=Path("report"), help="folder for report.md, report.html, curves.png"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier report in --output")
    args = parser.parse_args(argv)
    written = [args.output / name for name in ("report.md", "report.html", "curves.png")]
    if not args.overwrite and any(path.exists() for path in written):
        parser.error(f"{args.output} already holds a report: choose another --output or pass --overwrite")
    try:
        runs = [summarise_run(run) for run in args.runs]
    except FileNotFoundError as error:
        parser.error(str(error))
    names = [run["name"] for run in runs]
    for run, path in zip(runs, args.runs):
        if names.count(run["name"]) > 1:
            run["name"] = str(path)
    args.output.mkdir(parents=True, exist_ok=True)
    table = markdown_table(runs)
    written[0].write_text(table)
    written[1].write_text(html_table(runs))
    plot_curves(runs, written[2])
    print(table)
    print(f"wrote {', '.join(str(path) for path in written)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
