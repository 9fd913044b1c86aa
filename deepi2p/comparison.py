"""``deepi2p report RUN_DIR ...``: compare runs without wandb.

Reads each run's CSV log (``metrics.csv`` written by Lightning's CSVLogger,
found anywhere below the run folder) and, where present, the ``metrics.json``
of ``deepi2p evaluate``; writes a Markdown and an HTML table of final metrics
and a PNG of the validation curves overlaid.
"""

from __future__ import annotations

import csv
import html
import json
import math
from pathlib import Path

DEFAULT_CURVES = ("success", "rte", "frustum_acc", "loss")


def read_csv_log(path: Path) -> dict[str, list[tuple[float, float]]]:
    """``metrics.csv`` as ``{column: [(step, value), ...]}``, skipping empty cells."""
    series: dict[str, list[tuple[float, float]]] = {}
    with path.open(newline="") as handle:
        for row in csv.DictReader(handle):
            step = float(row.get("step") or "nan")
            for key, value in row.items():
                if key in ("step", "epoch") or value in ("", None):
                    continue
                try:
                    series.setdefault(key, []).append((step, float(value)))
                except ValueError:
                    continue
    return series


def summarise_run(run: Path) -> dict:
    """Final value of every logged metric of one run, plus its evaluate results."""
    if not run.exists():
        raise FileNotFoundError(f"{run}: run folder not found")
    logs = sorted(run.rglob("metrics.csv"), key=lambda p: p.stat().st_mtime)
    evaluations = sorted(run.rglob("metrics.json"), key=lambda p: p.stat().st_mtime)
    if not logs and not evaluations:
        raise FileNotFoundError(f"{run}: no metrics.csv (CSV log) or metrics.json (deepi2p evaluate) below it")
    series = read_csv_log(logs[-1]) if logs else {}
    final = {key: values[-1][1] for key, values in series.items()}
    if evaluations:
        results = json.loads(evaluations[-1].read_text())
        for solver, numbers in results.get("solvers", {}).items():
            for key in ("success_rate", "rte_mean", "rre_mean", "rte_median", "rre_median"):
                if key in numbers:
                    final[f"eval/{solver}/{key}"] = numbers[key]
        if "frustum_accuracy" in results:
            final["eval/frustum_accuracy"] = results["frustum_accuracy"]
    return {"name": run.name or str(run), "final": final, "series": series}


def _columns(runs: list[dict]) -> list[str]:
    keys = sorted({k for run in runs for k in run["final"] if k.startswith(("val/", "test/", "eval/"))})
    return keys or sorted({k for run in runs for k in run["final"]})


def _fmt(value) -> str:
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.4g}"


def markdown_table(runs: list[dict]) -> str:
    columns = _columns(runs)
    lines = ["| metric | " + " | ".join(run["name"] for run in runs) + " |"]
    lines.append("|---" * (len(runs) + 1) + "|")
    for key in columns:
        lines.append(f"| {key} | " + " | ".join(_fmt(run["final"].get(key)) for run in runs) + " |")
    return "\n".join(lines) + "\n"


def html_table(runs: list[dict]) -> str:
    columns = _columns(runs)
    head = "".join(f"<th>{html.escape(run['name'])}</th>" for run in runs)
    body = "".join(
        f"<tr><td>{html.escape(key)}</td>"
        + "".join(f"<td>{_fmt(run['final'].get(key))}</td>" for run in runs)
        + "</tr>"
        for key in columns
    )
    return (
        "<!doctype html><meta charset='utf-8'><title>deepi2p report</title>"
        "<style>table{border-collapse:collapse}td,th{border:1px solid #999;padding:2px 8px}</style>"
        f"<table><tr><th>metric</th>{head}</tr>{body}</table>"
        "<p><img src='curves.png' alt='validation curves'></p>\n"
    )


def plot_curves(runs: list[dict], path: Path, patterns=DEFAULT_CURVES) -> list[str]:
    """Overlay each run's validation curves whose key contains one of ``patterns``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({k for run in runs for k in run["series"] if k.startswith("val/") and any(p in k for p in patterns)})
    keys = keys[:8] or sorted({k for run in runs for k in run["series"]})[:4]
    cols = min(2, max(1, len(keys)))
    rows = max(1, math.ceil(len(keys) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 3.5 * rows), squeeze=False)
    for ax, key in zip(axes.flat, keys):
        for run in runs:
            points = run["series"].get(key)
            if points:
                ax.plot([p[0] for p in points], [p[1] for p in points], marker=".", label=run["name"])
        ax.set_title(key)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return keys
