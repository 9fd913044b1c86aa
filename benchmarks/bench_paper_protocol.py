"""Table 1 and Table 2 of the paper on the synthetic world's held-out test
sequence, under the paper's protocol (configs/synthetic_paper.yaml).

    python benchmarks/bench_paper_protocol.py \\
        --ckpt runs/synthetic_paper/csv/version_0/checkpoints/final.ckpt \\
        [--regression_ckpt R.ckpt] [--no_attention_ckpt A.ckpt] [--matched_ckpt M.ckpt] \\
        [--baselines D.ckpt M.ckpt --without_rotation M.ckpt] \\
        --output runs/paper_tables

Every Table 1 row of the DeepI2P classifier comes from the one checkpoint
``--ckpt``: the network runs once per batch and every solver gets the same
labels. Each pairing in ``--pairings`` (CorrI2P's ``same_frame`` with +-10 m,
the paper's ``nearby``: a scan within 10 m of the image's frame) is scored on
the config's test sequence, with its ``deepi2p evaluate`` folder (metrics.json,
per_sample.csv, the figures, yaw_errors.png and accuracy_by_yaw.png among them)
under ``--output/<pairing>``. Table 2: the frustum and grid accuracy of
``--ckpt`` (and of ``--matched_ckpt``, the same run at the step count of the
ablation) beside ``--no_attention_ckpt``'s, and the success of Inv.Proj. 2D
against the number of random inits. ``--regression_ckpt`` adds the Direct
Regression row; ``--baselines`` the rows of the other families (monocular
depth + GT-ICP, + ISS/FPFH RANSAC; 2D-3D keypoint matching), each from its
checkpoint, under the protocol's yaw (and without rotation for those listed
in ``--without_rotation``). Nothing here chooses anything: the test split is
only scored.
Prints the Markdown tables and writes them to ``--output/tables.md``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from deepi2p.build import build, run_config
from deepi2p.scoring import evaluate, trivial_baselines, write_outputs
from deepi2p.solvers import PAPER_COST, GridPnPSolver, InverseProjectionSolver

# (row name, solver): the paper's rows first, then this project's solvers
TABLE1_SOLVERS = (
    ("Grid Cls. + PnP", GridPnPSolver()),
    ("Frus. Cls. + Inv.Proj. 3D", InverseProjectionSolver(dof="3d", **PAPER_COST)),
    ("Frus. Cls. + Inv.Proj. 2D", InverseProjectionSolver(dof="2d", **PAPER_COST)),
    (
        "Grid cells + Inv.Proj. 2D, min outside + consensus (configured)",
        InverseProjectionSolver(
            dof="2d",
            outside_residual="min",
            coarse_outside_residual=None,
            selection="consensus",
            boundary_margin=0.0,
            grid_cells=True,
        ),
    ),
    ("Grid cells + Inv.Proj. 3D", InverseProjectionSolver(dof="3d", grid_cells=True, **PAPER_COST)),
)

# The paper's Table 1 (mean RTE m / RRE deg): Oxford, KITTI (docs/conventions.md)
PAPER = {
    "Direct Regression": ("5.02 / 10.45", "4.94 / 21.98"),
    "Grid Cls. + PnP": ("1.91 / 5.94", "3.22 / 10.15"),
    "Frus. Cls. + Inv.Proj. 3D": ("2.27 / 15.00", "3.17 / 15.52"),
    "Frus. Cls. + Inv.Proj. 2D": ("1.65 / 4.14", "3.28 / 7.56"),
    "GT-ICP": ("1.3 / 6.4", "2.9 / 12.4"),
    "ISS+FPFH-RANSAC": ("33.2 / 142.5", "30.4 / 140.6"),
    "2D3D-MatchNet": ("1.41 / 6.40 (no rotation)", "NA"),
}

# Table 1's other families: a baseline checkpoint's methods (its log names) as rows
BASELINE_ROWS = {
    "GT-ICP": "MonoDepth + GT-ICP (`configs/monodepth.yaml`)",
    "ISS+FPFH-RANSAC": "MonoDepth + ISS/FPFH RANSAC, the USIP stand-in (`configs/monodepth.yaml`)",
    "2D3D-MatchNet": "2D-3D MatchNet (`configs/matchnet.yaml`)",
}
# the protocol's yaw, and none (2D3D-MatchNet's published number has no rotation)
ROTATIONS = {"yaw +-pi": "[0.0,3.141592653589793,0.0]", "no rotation": "[0.0,0.0,0.0]"}


def load(ckpt: str, pairing: str | None = None, overrides: list[str] = ()):
    """The model and data module of ``ckpt``'s run (its saved config.yaml) with
    its weights, the data's pairing replaced by ``pairing`` (``nearby`` with
    the dataset's own translation: none beyond the frames' offset)."""
    config = run_config(ckpt)
    if config is None:
        raise SystemExit(f"{ckpt}: no config.yaml in its run folder")
    args = list(overrides)
    if pairing == "nearby":
        # the paper's pairs: the frames' own offset (within 10 m) is the
        # translation, no random shift on top (the dataset's default for nearby)
        args += ["--data.init_args.pairing", pairing, "--data.init_args.augmentation.translation_range", "[0,0,0]"]
    elif pairing is not None:
        args += ["--data.init_args.pairing", pairing]
    built = build(config, overrides=args, ckpt_path=ckpt)
    return built.model, built.data


def row(name: str, m: dict, paper: tuple[str, str] = ("", "")) -> str:
    return (
        f"| {name} | {m['rte_mean']:.2f} +- {m['rte_std']:.2f} | {m['rre_mean']:.2f} +- {m['rre_std']:.2f} | "
        f"{m['rre_geodesic_mean']:.2f} | {m['rte_median']:.2f} / {m['rre_median']:.2f} | {m['success_rate']:.1%} | "
        f"{m.get('time_per_frame', 0.0):.2f} | {paper[0]} | {paper[1]} |"
    )


HEADER = (
    "| method | RTE (m) mean +- std | RRE (deg, Euler sum) mean +- std | RRE geodesic mean | median RTE / RRE "
    "| success | s / frame | paper Oxford | paper KITTI |\n"
    "|---|---|---|---|---|---|---|---|---|"
)


def table1(args, out: Path) -> tuple[list[str], dict]:
    lines, results = [], {}
    for pairing in args.pairings:
        model, data = load(args.ckpt, pairing)
        model.replace_solvers([solver for _, solver in TABLE1_SOLVERS])
        start = time.time()
        summary, rows, first = evaluate(model, data, "test", args.max_batches)
        write_outputs(out / pairing, summary, rows, first)
        base = trivial_baselines(data)
        results[pairing] = {"summary": summary, "baselines": base}
        names = {solver.name: name for name, solver in TABLE1_SOLVERS}
        n = next(iter(summary["solvers"].values()))["n"]
        lines += [
            f"\n**Table 1, {pairing} pairing** ({n} test pairs of sequence {data.sequences['test'][0]}; "
            f"labels of `{args.ckpt}`: frustum accuracy {summary['frustum_accuracy']:.2%}, "
            f"inside IoU {summary['frustum_iou']:.2%}; "
            f"{(time.time() - start) / 60:.1f} min)\n",
            HEADER,
        ]
        for solver_name, m in summary["solvers"].items():
            lines.append(row(names[solver_name], m, PAPER.get(names[solver_name], ("", ""))))
        lines.append(
            f"\nTrivial answers: all-outside frustum accuracy {base['all_outside_accuracy']:.2%}; success of the "
            f"unperturbed pose {base['identity_success_rate']:.1%}, "
            f"of a random yaw in +-{base['random_yaw_range']:.2f} rad "
            f"{base['random_yaw_success_rate']:.1%}."
        )
    return lines, results


def regression_row(args) -> tuple[list[str], dict]:
    """Table 1's Direct Regression row, on each pairing."""
    lines, results = ["\n**Table 1, Direct Regression**\n", HEADER], {}
    for pairing in args.pairings:
        model, data = load(args.regression_ckpt, pairing)
        summary, _, _ = evaluate(model, data, "test", args.max_batches)
        results[pairing] = summary
        lines.append(
            row(f"Direct Regression ({pairing})", summary["solvers"]["regression"], PAPER["Direct Regression"])
        )
    return lines, results


def baseline_rows(args) -> tuple[list[str], dict]:
    """Table 1's rows of the other families (``--baselines``), on each pairing,
    under the protocol's yaw and, for ``--without_rotation``, without it. The
    test loop's other numbers (a depth network's errors) follow the table."""
    lines, results, notes = ["\n**Table 1, the other families**\n", HEADER], {}, []
    for ckpt in args.baselines:
        rotations = ROTATIONS if ckpt in args.without_rotation else {"yaw +-pi": ROTATIONS["yaw +-pi"]}
        for pairing in args.pairings:
            for rotation, value in rotations.items():
                model, data = load(ckpt, pairing, ["--data.init_args.augmentation.rotation_range", value])
                start = time.time()
                summary, _, _ = evaluate(model, data, "test", args.max_batches)
                results[f"{ckpt} {pairing} {rotation}"] = summary
                for name, m in summary["solvers"].items():
                    label = f"{BASELINE_ROWS.get(name, name)}, {pairing}, {rotation}"
                    lines.append(row(label, m, PAPER.get(name, ("", ""))))
                logged = {k: v for k, v in summary["logged"].items() if "depth_" in k or k.endswith("match_precision")}
                if logged:
                    notes.append(
                        f"`{ckpt}` ({pairing}, {rotation}): "
                        + ", ".join(f"{k} {v:.3f}" for k, v in sorted(logged.items()))
                    )
                notes.append(f"`{ckpt}` ({pairing}, {rotation}): {(time.time() - start) / 60:.1f} min")
    return lines + [""] + [f"- {note}" for note in notes], results


def table2(args) -> tuple[list[str], dict]:
    pairing = args.pairings[0]
    lines = [
        f"\n**Table 2, {pairing} pairing** (test sequence)\n",
        "| model | frustum accuracy | inside IoU | grid accuracy | Inv.Proj. 2D success |",
        "|---|---|---|---|---|",
    ]
    results = {}
    for name, ckpt in (
        ("attention", args.ckpt),
        ("attention, matched steps", args.matched_ckpt),
        ("no attention", args.no_attention_ckpt),
    ):
        if not ckpt:
            continue
        model, data = load(ckpt, pairing)
        model.replace_solvers([InverseProjectionSolver(dof="2d", **PAPER_COST)])
        summary, rows, _ = evaluate(model, data, "test", args.max_batches)
        grid = grid_accuracy(model, data, args.max_batches)
        step = torch.load(ckpt, map_location="cpu", weights_only=False).get("global_step")
        results[name] = {"summary": summary, "grid_accuracy": grid, "step": step}
        m = summary["solvers"]["InverseProjection2D"]
        lines.append(
            f"| {name} (`{Path(ckpt).name}`, step {step}) | {summary['frustum_accuracy']:.2%} "
            f"| {summary['frustum_iou']:.2%} | {grid:.2%} | {m['success_rate']:.1%} |"
        )
    lines += [
        "\n| random inits (Inv.Proj. 2D, paper cost) | success | median RTE / RRE | s / frame |",
        "|---|---|---|---|",
    ]
    model, data = load(args.ckpt, pairing)
    for inits in args.inits:
        model.replace_solvers([InverseProjectionSolver(dof="2d", num_inits=inits, **PAPER_COST)])
        summary, _, _ = evaluate(model, data, "test", args.max_batches)
        m = summary["solvers"]["InverseProjection2D"]
        results[f"inits_{inits}"] = m
        lines.append(
            f"| {inits} | {m['success_rate']:.1%} | {m['rte_median']:.2f} m / {m['rre_median']:.2f} deg "
            f"| {m['time_per_frame']:.2f} |"
        )
    return lines, results


@torch.no_grad()
def grid_accuracy(model, data, max_batches: int | None) -> float:
    """Share of the points truly inside whose predicted grid cell is right."""
    correct = total = 0
    for i, batch in enumerate(data.test_dataloader()):
        if max_batches is not None and i == max_batches:
            break
        predicted = model(batch)["grid_logits"].argmax(1)
        inside = batch["grid_label"] >= 0
        correct += int((predicted[inside] == batch["grid_label"][inside]).sum())
        total += int(inside.sum())
    return correct / max(total, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", help="the DeepI2P checkpoint of configs/synthetic_paper.yaml (Tables 1 and 2)")
    parser.add_argument("--regression_ckpt", help="a DirectRegression checkpoint trained the same way")
    parser.add_argument("--no_attention_ckpt", help="a checkpoint trained with configs/no_attention.yaml")
    parser.add_argument(
        "--baselines",
        nargs="*",
        default=[],
        help="checkpoints of the other families (configs/monodepth.yaml, configs/matchnet.yaml): Table 1 rows",
    )
    parser.add_argument(
        "--without_rotation",
        nargs="*",
        default=[],
        help="those of --baselines also scored without the random yaw (2D3D-MatchNet's published setting)",
    )
    parser.add_argument("--matched_ckpt", help="--ckpt's run at the ablation's step count")
    parser.add_argument("--pairings", nargs="+", default=["same_frame", "nearby"], choices=["same_frame", "nearby"])
    parser.add_argument(
        "--inits", nargs="+", type=int, default=[1, 10, 30, 60], help="Table 2's numbers of random inits"
    )
    parser.add_argument("--max_batches", type=int, help="score only this many test batches")
    parser.add_argument("--output", type=Path, default=Path("runs/paper_tables"))
    parser.add_argument(
        "--tables",
        nargs="*",
        default=["1", "2"],
        choices=["1", "2"],
        help="which tables (the Direct Regression row comes with --regression_ckpt)",
    )
    args = parser.parse_args()
    if args.output.exists() and any(args.output.iterdir()):
        raise SystemExit(f"{args.output} is not empty: choose another --output")
    torch.manual_seed(0)
    lines = [
        f"Machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
        f"torch {torch.__version__}"
    ]
    results: dict = {}
    if ("1" in args.tables or "2" in args.tables) and not args.ckpt:
        raise SystemExit(
            "--tables 1 and 2 score --ckpt: give it, or --tables with none and --baselines / --regression_ckpt"
        )
    if "1" in args.tables:
        more, results["table1"] = table1(args, args.output)
        lines += more
    if args.regression_ckpt:
        more, results["regression"] = regression_row(args)
        lines += more
    if args.baselines:
        more, results["baselines"] = baseline_rows(args)
        lines += more
    if "2" in args.tables:
        more, results["table2"] = table2(args)
        lines += more
    text = "\n".join(lines) + "\n"
    print(text)
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "tables.md").write_text(text)
    (args.output / "tables.json").write_text(json.dumps(results, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
