"""Mutation score of the geometric core and the solvers: the share of mutants the fast tests kill.

Runs mutmut (``pip install mutmut``) over ``deepi2p/geometry/`` and the
solvers the models register with: ``deepi2p/solvers/core.py`` (the residuals,
their Jacobian, ``FrustumProblem``, the Levenberg-Marquardt loop, the starts
and the selection), ``inverse_projection.py``, ``grid_pnp.py`` and
``reclassify.py``, and the cloud registrations of the depth baselines
(``clouds.py``: GT-ICP, ISS + FPFH RANSAC); each mutant is tested by the fast tests that cover it
(mutmut picks them from a first coverage run of ``--tests``). A mutant whose
tests run past 5 times their unmutated time is counted apart ("timeout"),
neither killed nor alive. The repository is copied into ``--workdir`` first, so the
checkout gets no ``mutants/`` folder and no mutmut settings; ``--resume`` goes
on with the mutants a stopped run left unchecked and checks again those that
survived (against the tests as they are now; mutmut forgets the results of
the mutants whose tests changed, so after a test edit only a fresh run gives
every mutant's state). ``--sample N`` checks at most N
mutants of each file, drawn at random (seed 0): the score is then that
sample's, with its 95% (Wilson) interval. Prints the counts per file and
the score and writes the surviving mutants' diffs to
``<workdir>/survivors.txt``.

    .venv/bin/python benchmarks/bench_mutation.py [--workdir /tmp/deepi2p-mutation] [--max_children 2]
        [--sample 120] [--resume]
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOLVERS = ("core", "inverse_projection", "grid_pnp", "reclassify", "clouds")
MUTATED = ["deepi2p/geometry/*", *(f"deepi2p/solvers/{name}.py" for name in SOLVERS)]
# mutmut's names of the mutants scored (fnmatch patterns)
MUTANTS = ["deepi2p.geometry.*", *(f"deepi2p.solvers.{name}.*" for name in SOLVERS)]
KILLED = ("killed", "segfault", "caught by type check")
TIMED_OUT = ("timeout",)
NOT_KILLED = ("survived", "no tests", "suspicious")
# the fast tests of the geometry and the solvers (the cloud registrations' included), the model test of the
# re-classification passes (in tests/solvers/test_reclassify.py), of RANSAC EPnP on matches and of the per-pair
# errors recomputed from the poses
SOLVER_TESTS = (
    "test_core",
    "test_inverse_projection",
    "test_inverse_projection_robust",
    "test_grid_pnp",
    "test_reclassify",
    "test_noise",
    "test_clouds",
)
TESTS = [
    "tests/geometry",
    *(f"tests/solvers/{name}.py" for name in SOLVER_TESTS),
    "tests/test_scoring.py::test_the_per_pair_rows_and_the_summary_recompute_from_the_pairs_poses",
    "tests/tasks/test_matchnet.py::test_pnp_ransac_recovers_the_pose_through_40_percent_wrong_matches",
]
# a mutant whose tests take 5 times their unmutated time (plus 1 s) is a timeout (mutmut's default: 15)
TIMEOUT_MULTIPLIER = 5.0


def mutmut_settings(tests: list[str]) -> str:
    quoted = lambda items: "[" + ", ".join(json.dumps(item) for item in items) + "]"  # noqa: E731
    return (
        "\n[tool.mutmut]\n"
        'source_paths = ["deepi2p"]\n'
        f"only_mutate = {quoted(MUTATED)}\n"
        f"pytest_add_cli_args_test_selection = {quoted(tests)}\n"
        f"pytest_add_cli_args = {quoted(['-m', 'not slow', '-p', 'no:cacheprovider', '-q'])}\n"
        f"timeout_multiplier = {TIMEOUT_MULTIPLIER}\n"
    )


def statuses(mutmut: str, workdir: Path, env: dict) -> dict[str, str]:
    """mutmut's state of each scored mutant (``killed``, ``survived``, ``not checked``, ...)."""
    listing = subprocess.run(
        [mutmut, "results", "--all", "true"], cwd=workdir, env=env, capture_output=True, text=True
    ).stdout
    status = {}
    for line in listing.splitlines():
        name, _, state = line.strip().rpartition(": ")
        if name and any(fnmatch.fnmatch(name, pattern) for pattern in MUTANTS):
            status[name] = state
    return status


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95% Wilson interval of a proportion of ``k`` in ``n``."""
    if n == 0:
        return 0.0, 1.0
    p, spread = k / n, z * math.sqrt(k * (n - k) / n + z * z / 4) / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    return centre - spread / (1 + z * z / n), centre + spread / (1 + z * z / n)


def module(name: str) -> str:
    """The file of a mutant: ``deepi2p.solvers.core.x_cauchy__mutmut_1`` -> ``deepi2p.solvers.core``."""
    return name.rsplit(".", 1)[0]


def sample(names: list[str], size: int) -> list[str]:
    """At most ``size`` of each file's mutants, drawn at random (seed 0)."""
    chosen = []
    for file in sorted({module(n) for n in names}):
        mine = sorted(n for n in names if module(n) == file)
        chosen += random.Random(0).sample(mine, min(size, len(mine)))
    return chosen


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/deepi2p-mutation"))
    parser.add_argument("--max_children", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--tests", nargs="*", default=TESTS)
    parser.add_argument("--resume", action="store_true", help="keep --workdir; check what it left unchecked or alive")
    parser.add_argument(
        "--sample", type=int, default=None, help="check at most this many mutants of each file, drawn at random"
    )
    args = parser.parse_args()
    mutmut = shutil.which("mutmut", path=str(Path(sys.executable).parent)) or shutil.which("mutmut")
    if mutmut is None:
        print("mutmut is not installed: pip install mutmut", file=sys.stderr)
        return 2
    if not (args.resume and (args.workdir / "mutants").is_dir()):
        if args.workdir.exists():
            shutil.rmtree(args.workdir)
        args.workdir.mkdir(parents=True)
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
        for name in ("deepi2p", "tests", "configs"):
            shutil.copytree(REPO / name, args.workdir / name, ignore=ignore)
        # the real KITTI sample sits beside the checkout; the tests run in
        # <workdir>/mutants and look for it beside that folder
        shared = REPO.parent / "shared"
        if shared.is_dir():
            (args.workdir / "shared").symlink_to(shared)
    pyproject = (REPO / "pyproject.toml").read_text()
    # the copy's own settings (also on --resume: the tests as they are now): no doctest collection of the whole package
    (args.workdir / "pyproject.toml").write_text(
        pyproject.replace('addopts = "-ra --doctest-modules"', 'addopts = "-ra"') + mutmut_settings(args.tests)
    )
    env = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    start = time.perf_counter()
    if args.resume:
        # the tests as they are now, beside the mutants' state; then the
        # mutants not checked and those that survived older tests, by name
        # (`mutmut run PATTERN` would check every match again)
        for folder in (args.workdir / "tests", args.workdir / "mutants" / "tests"):
            shutil.rmtree(folder)
            shutil.copytree(REPO / "tests", folder, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        todo = [
            name for name, state in statuses(mutmut, args.workdir, env).items() if state in ("not checked", *NOT_KILLED)
        ]
    elif args.sample is not None:
        # generate the mutants and the coverage only (a pattern nothing matches), then check the sample by name
        subprocess.run(
            [mutmut, "run", "--max-children", str(args.max_children), "deepi2p.no_such_module.*"],
            cwd=args.workdir,
            env=env,
        )
        todo = list(statuses(mutmut, args.workdir, env))
    else:
        todo = MUTANTS
    if args.sample is not None:
        chosen = set(sample(list(statuses(mutmut, args.workdir, env)), args.sample))
        todo = [name for name in todo if name in chosen]
    if todo:
        run = subprocess.run(
            [mutmut, "run", "--max-children", str(args.max_children), *todo], cwd=args.workdir, env=env
        )
        if run.returncode != 0:
            print(f"mutmut run failed ({run.returncode})", file=sys.stderr)
            return 1
    every = statuses(mutmut, args.workdir, env)
    status = {n: every[n] for n in (sample(list(every), args.sample) if args.sample is not None else every)}
    print(f"mutated: {', '.join(MUTATED)}; tests: {' '.join(args.tests)} (not slow)")
    print(
        "| file | mutants | checked | killed | timed out | not killed | score (95% interval) |\n"
        "|---|---|---|---|---|---|---|"
    )
    modules = sorted({module(name) for name in status})
    weighted = 0.0
    for label, names in [*((m, [n for n in status if module(n) == m]) for m in modules), ("all", list(status))]:
        states = [status[n] for n in names]
        killed, timed_out, alive = (sum(s in group for s in states) for group in (KILLED, TIMED_OUT, NOT_KILLED))
        total = sum(module(n) == label or label == "all" for n in every)
        low, high = wilson(killed, killed + alive)
        if label != "all":
            weighted += total / len(every) * killed / max(killed + alive, 1)
        print(
            f"| {label} | {total} | {len(states)} | {killed} | {timed_out} | {alive} | "
            f"{killed / max(killed + alive, 1):.1%} ({low:.1%}-{high:.1%}) |"
        )
    print(f"weighted by the files' mutant counts: {weighted:.1%} (the 'all' row pools the samples, each file alike)")
    left = sum(s not in (*KILLED, *TIMED_OUT, *NOT_KILLED) for s in status.values())
    print(
        f"score: killed / (killed + not killed), timeouts apart; {left} not checked"
        f" ({(time.perf_counter() - start) / 60:.1f} min)"
    )
    survivors = [name for name, state in status.items() if state in NOT_KILLED]
    diffs = [
        subprocess.run([mutmut, "show", name], cwd=args.workdir, env=env, capture_output=True, text=True).stdout
        for name in survivors
    ]
    (args.workdir / "survivors.txt").write_text("\n".join(diffs))
    print(f"{len(survivors)} not killed: {args.workdir / 'survivors.txt'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
