"""Recipes compared on real places they did not train on: two folds over the
shared real frames, each recipe trained per fold without the fold's places
and scored on them under the paper's protocol (same-frame pairs, yaw +-pi,
+-10 m, the configured solver), 16 draws a frame: the success rate of each
place, their mean over places (every place alike), with 95% intervals by a
bootstrap over places (the draws of one frame, and the frames of one place,
are not independent) and each recipe's difference from the first as a paired
difference on the same pairs. Not a test: run it by hand and copy the table
into benchmarks/RESULTS.md.

The places: the 20 of ``kitti_real_dev`` (01 and 06 one intersection), the
sample's street and the raw drive's street. Fold A holds out dev 00-09 and
the sample and trains on dev 10-20 and the drive; fold B the other way round
(of the drive, frames 0, 5, ..., 50 are scored: one place). ``--folds all``
trains a recipe on every shared real frame and scores nothing: the shipped
file's training; ``--export PATH`` then writes its weights there, carrying a
KITTI folder's protocol as its data settings (``deepi2p.build.export_weights``).

Recipes (``--recipes``; each trained per fold, or a checkpoint given):

- ``NAME=finetune:CKPT[,CONFIG...]``: the weights in ``CKPT`` fine-tuned by
  ``configs/shipped_finetune.yaml`` on the fold's real frames (the frames of
  every training root in one epoch, as one folder), the config files given
  after it last. The shipped file's recipe starts from the plain recipe's
  weights; the incumbent from the synthetic-only weights shipped before
  (``git show 6ee14ca:deepi2p/weights/deepi2p_synthetic.ckpt > synthetic.ckpt``);
- ``mixed``: ``configs/mixed_real.yaml`` on the fold's real frames, from ``--winding`` weights;
- ``NAME=CKPT``: a checkpoint scored as it is (e.g. the plain
  ``configs/synthetic_paper.yaml`` recipe, which trains on no real frame).

    .venv/bin/python benchmarks/bench_real_folds.py --out OUT --folds A B \
        --recipes plain=PLAIN.ckpt plain-ft=finetune:PLAIN.ckpt incumbent=finetune:synthetic.ckpt
    .venv/bin/python benchmarks/bench_real_folds.py --out OUT --report --recipes plain plain-ft incumbent

Each fold's training and scores land in ``OUT/<fold>/<recipe>/`` (kept: a
second run scores or reports what is there); ``--report`` prints the table.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
DRIVE = "2011_09_26_drive_0009_sync"
ROOTS = {
    "dev": ("deepi2p.datasets.KittiDataModule", SHARED / "kitti_real_dev", {"places": {"06": "01"}}),
    "sample": ("deepi2p.datasets.KittiDataModule", SHARED / "kitti_real_sample", {}),
    "drive": ("deepi2p.datasets.KittiRawDataModule", SHARED / "kitti_raw_drive", {}),
}
DEV_A, DEV_B = [f"{i:02d}" for i in range(10)], [f"{i:02d}" for i in range(10, 21)]
FOLDS = {
    "A": {"train": {"dev": DEV_B, "drive": [DRIVE]}, "held_out": {"dev": DEV_A, "sample": ["00"]}},
    "B": {
        "train": {"dev": DEV_A, "sample": ["00"]},
        "held_out": {"dev": DEV_B, "drive": [f"{DRIVE}:{k}-{k}" for k in range(0, 51, 5)]},
    },
}
# the shipped file's training: every shared real frame, none held out (`--folds all`, nothing scored)
FOLDS["all"] = {"train": {"dev": DEV_A + DEV_B, "sample": ["00"], "drive": [DRIVE]}, "held_out": {}}
DRAWS = 16
SOLVER = "InverseProjectionCells2D"


def places_of(root: str, sequences: list[str]) -> list[str]:
    """The places of ``root``'s ``sequences`` (dev 06 is 01's; a drive or the sample is one place)."""
    if root != "dev":
        return [root]
    return sorted({{"06": "01"}.get(s, s) for s in sequences})


def recipes_protocol(mirror: bool = True) -> dict:
    """The recipes' preprocessing and perturbation (the mixed recipe's
    synthetic part's: the paper's protocol), without its mirroring where
    ``mirror`` is false (the fine-tuning's, shipped_finetune's own)."""
    synthetic = mixed_config()["data"]["init_args"]["parts"][0]["init_args"]
    augmentation = {k: v for k, v in synthetic["augmentation"].items() if mirror or k != "mirror"}
    return {"preprocessing": synthetic["preprocessing"], "augmentation": augmentation}


def real_part(root: str, train: list[str], test: list[str], protocol: dict) -> dict:
    class_path, folder, extra = ROOTS[root]
    init = {"root": str(folder), "train_sequences": train, "val_sequences": [], "test_sequences": test}
    init |= {"pairing": "same_frame", "cameras": [2], **extra, **protocol}
    return {"class_path": class_path, "init_args": init}


def mixed_config() -> dict:
    return yaml.safe_load((REPO / "configs" / "mixed_real.yaml").read_text())


def overlay(fold: str, run: Path, winding: str | None, start: list[str] | None = None) -> list[str]:
    """The config files of a recipe trained on ``fold``'s real frames into ``run``:
    the fine-tuning from ``start``'s checkpoint, then its configs, where given,
    else the mixed recipe from ``winding``'s."""
    recipe_config = mixed_config()
    mixed = recipe_config["data"]["init_args"]
    synthetic = mixed["parts"][0]
    protocol = recipes_protocol(mirror=start is None)
    train = FOLDS[fold]["train"]
    if start is not None:
        # the frames of every root, one epoch each
        parts = [real_part(root, names, [], protocol) for root, names in train.items()]
        data = {"class_path": "deepi2p.datasets.MixedDataModule", "init_args": {"parts": parts, "weigh": "frame"}}
        data["init_args"] |= {"photometric": {"class_path": "deepi2p.datasets.PhotometricAugmentation"}}
        configs = ["synthetic_paper.yaml", "shipped_finetune.yaml"]
        callbacks = yaml.safe_load((REPO / "configs" / "shipped_finetune.yaml").read_text())["trainer"]["callbacks"]
        callbacks[-1]["init_args"]["checkpoint"] = start[0]
    else:
        places = {root: len(places_of(root, names)) for root, names in train.items()}
        total = sum(places.values())
        parts = [synthetic] + [real_part(root, names, [], protocol) for root, names in train.items()]
        shares = [0.5] + [0.5 * places[root] / total for root in train]
        data = {"class_path": "deepi2p.datasets.MixedDataModule", "init_args": {**mixed, "parts": parts}}
        data["init_args"]["shares"] = shares
        configs = ["synthetic_paper.yaml", "mixed_real.yaml"]
        callbacks = recipe_config["trainer"]["callbacks"]
        callbacks[-1]["init_args"]["checkpoint"] = winding
    trainer = {
        "default_root_dir": str(run),
        "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger", "init_args": {"save_dir": str(run)}}],
        "limit_val_batches": 0,
        "enable_progress_bar": False,
        "callbacks": callbacks,
    }
    path = run / "fold.yaml"
    path.write_text(yaml.safe_dump({"trainer": trainer, "data": data}))
    return [str(REPO / "configs" / c) for c in configs] + [str(path)] + (start[1:] if start else [])


def train(recipe: str, fold: str, out: Path, winding: str | None, start: list[str] | None = None) -> Path:
    run = out / fold / recipe
    done = sorted(run.rglob("last.ckpt"))
    if done:
        return done[-1]
    run.mkdir(parents=True, exist_ok=True)
    configs = overlay(fold, run, winding, start)
    command = [sys.executable, "-m", "deepi2p.cli", "fit", *(a for c in configs for a in ("--config", c))]
    with open(run / "fit.log", "w") as log:
        subprocess.run(command, check=True, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=os.environ)
    found = sorted(run.rglob("last.ckpt"))
    if not found:
        raise SystemExit(f"{run}: no last.ckpt after training (see fit.log)")
    return found[-1]


def score(ckpt: Path | str, fold: str, where: Path) -> None:
    """Per-pair rows of ``ckpt`` on ``fold``'s held-out frames, one CSV per root, in ``where``."""
    from lightning.pytorch.cli import instantiate_class

    from deepi2p.models import DeepI2P
    from deepi2p.scoring import evaluate

    protocol = recipes_protocol()
    where.mkdir(parents=True, exist_ok=True)
    model = DeepI2P.load_from_checkpoint(str(ckpt), map_location="cpu").eval()
    for root, names in FOLDS[fold]["held_out"].items():
        target = where / f"{root}.csv"
        if target.is_file():
            continue
        part = real_part(root, [], names, protocol)
        part["init_args"] |= {"eval_draws": DRAWS, "num_workers": 0}
        data = instantiate_class((), part)
        summary, rows, _ = evaluate(model, data, "test")
        rows = [row for row in rows if row["solver"] == SOLVER]
        with open(target, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]) + ["place", "frustum_iou_of_root"])
            writer.writeheader()
            for row in rows:
                place = places_of(root, [row["sequence"]])[0]
                writer.writerow(row | {"place": f"{root}/{place}", "frustum_iou_of_root": summary["frustum_iou"]})
        print(f"scored {ckpt} on {root} {names}: {summary['solvers'][SOLVER]['success_rate']:.3f}", flush=True)


def export(ckpt: Path, target: Path) -> None:
    """``ckpt``'s weights to ``target``, with the data settings of one KITTI
    folder under the recipes' protocol (no sequences: ``evaluate`` and
    ``register`` are given them), not those of the mixture it trained on."""
    from deepi2p.build import export_weights

    data = real_part("dev", [], [], recipes_protocol(mirror=False))
    data["init_args"].pop("places")
    data["init_args"]["root"] = os.path.relpath(data["init_args"]["root"], REPO)  # as a checkout's configs name it
    print(f"exported {ckpt} to {export_weights(str(ckpt), str(target), data=data)}", flush=True)


def read_rows(where: Path) -> list[dict]:
    rows = []
    for path in sorted(where.glob("*.csv")):
        with open(path) as f:
            rows += list(csv.DictReader(f))
    return rows


def bootstrap(values: dict[str, np.ndarray], resamples: int = 10000, seed: int = 0) -> tuple[float, float, float]:
    """The mean over places of each place's mean of ``values`` (place -> per-pair
    values: a place of 11 frames counts as much as a place of one) and its 95%
    interval by resampling places."""
    means = np.array([values[p].mean() for p in sorted(values)])
    rng = np.random.default_rng(seed)
    resampled = means[rng.integers(0, len(means), (resamples, len(means)))].mean(1)
    low, high = np.percentile(resampled, [2.5, 97.5])
    return float(means.mean()), float(low), float(high)


def report(out: Path, recipes: list[str]) -> None:
    names = [r.split("=")[0] for r in recipes]
    header = "| fold (held-out places) | recipe | pairs | success, mean of places [95% CI] | median RTE / RRE |"
    print(f"{header} minus {names[0]} |")
    print("|---|---|---|---|---|---|")
    tables = {fold: {name: read_rows(out / fold / name / "scores") for name in names} for fold in FOLDS}
    tables = {fold: rows for fold, rows in tables.items() if all(rows.values())}
    if {"A", "B"} <= set(tables):  # every place held out once: the folds together
        tables["A+B"] = {name: tables["A"][name] + tables["B"][name] for name in names}
    for fold, rows in tables.items():
        base = rows[names[0]]
        for name in names:
            own = rows[name]
            assert [(r["place"], r["image_frame"]) for r in own] == [(r["place"], r["image_frame"]) for r in base]
            success = {}
            difference = {}
            for r, b in zip(own, base):
                success.setdefault(r["place"], []).append(float(r["success"] == "True"))
                difference.setdefault(r["place"], []).append(
                    float(r["success"] == "True") - float(b["success"] == "True")
                )
            rate, low, high = bootstrap({p: np.array(v) for p, v in success.items()})
            d, dl, dh = bootstrap({p: np.array(v) for p, v in difference.items()})
            rte = np.median([float(r["rte"]) for r in own])
            rre = np.median([float(r["rre"]) for r in own])
            places = len(success)
            diff = "" if name == names[0] else f"{100 * d:+.1f} [{100 * dl:+.1f}, {100 * dh:+.1f}]"
            print(
                f"| {fold} ({places} places) | {name} | {len(own)} | {100 * rate:.1f}% [{100 * low:.1f}, "
                f"{100 * high:.1f}] | {rte:.2f} m / {rre:.2f} deg | {diff} |"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="folder of the folds' runs and scores")
    parser.add_argument(
        "--recipes",
        nargs="+",
        required=True,
        help="mixed, NAME=finetune:CKPT[,CONFIG...], NAME=CKPT",
    )
    parser.add_argument("--folds", nargs="+", default=["A", "B"], choices=list(FOLDS))
    parser.add_argument("--winding", help="the winding world's weights, where the mixed recipe starts")
    parser.add_argument("--report", action="store_true", help="only print the table of what is scored")
    parser.add_argument("--export", type=Path, help="with --folds all and one recipe: write its weights there")
    args = parser.parse_args()
    if args.export is not None and (args.folds != ["all"] or len(args.recipes) != 1):
        parser.error("--export writes one recipe trained on every real frame: give --folds all and one recipe")
    if args.export is not None and args.export.exists():
        parser.error(f"{args.export} exists: remove it first")
    if args.report:
        report(args.out, args.recipes)
        return
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    for fold in args.folds:
        for recipe in args.recipes:
            name, _, given = recipe.partition("=")
            if given.startswith("finetune:"):
                start = [str(Path(p).resolve()) for p in given.removeprefix("finetune:").split(",")]
                ckpt = train(name, fold, args.out, None, start)
            elif given:
                ckpt = Path(given)
            elif name != "mixed":
                raise SystemExit(f"{recipe}: a recipe is mixed, NAME=finetune:CKPT[,CONFIG...] or NAME=CKPT")
            elif not args.winding:
                raise SystemExit("the mixed recipe needs --winding CKPT (the weights it starts from)")
            else:
                ckpt = train(name, fold, args.out, args.winding)
            score(ckpt, fold, args.out / fold / name / "scores")
            if args.export is not None:
                export(ckpt, args.export)


if __name__ == "__main__":
    main()
