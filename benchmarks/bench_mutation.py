"""Mutation score of the geometric core: the share of mutants the fast tests kill.

Runs mutmut (``pip install mutmut``) over ``deepi2p/geometry/`` and the
solver's residual core in ``deepi2p/solvers/core.py`` (the Cauchy kernel, the
frustum residuals, their pose Jacobian, the cell bounds and
``FrustumProblem``'s cost and normal equations; not the starts or the
selection), each mutant tested by the fast tests that cover it (mutmut picks
them from a first coverage run of ``--tests``). The repository is copied into
``--workdir`` first, so the checkout gets no ``mutants/`` folder and no mutmut
settings; ``--resume`` goes on with the mutants a stopped run left unchecked
and checks again those that survived (against the tests as they are now).
Prints the counts and the score and writes the surviving mutants' diffs to
``<workdir>/survivors.txt``.

    .venv/bin/python benchmarks/bench_mutation.py [--workdir /tmp/deepi2p-mutation] [--max_children 2] [--resume]
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MUTATED = ["deepi2p/geometry/*", "deepi2p/solvers/core.py"]
# mutmut's names of the mutants scored (fnmatch patterns)
MUTANTS = [
    "deepi2p.geometry.*",
    *(f"deepi2p.solvers.core.x_{name}__mutmut_*" for name in ("cauchy", "frustum_residuals", "pose_jacobian", "cell_bounds")),
    "deepi2p.solvers.core.x\u01c1FrustumProblem\u01c1*",
]
KILLED = ("killed", "timeout")
NOT_KILLED = ("survived", "no tests", "suspicious")
# the tests of the geometry and the solvers, without the slow ones
TESTS = ["tests/test_geometry.py", "tests/test_solvers.py", "tests/test_robust_solvers.py"]


def mutmut_settings(tests: list[str]) -> str:
    quoted = lambda items: "[" + ", ".join(json.dumps(item) for item in items) + "]"  # noqa: E731
    return (
        "\n[tool.mutmut]\n"
        'source_paths = ["deepi2p"]\n'
        f"only_mutate = {quoted(MUTATED)}\n"
        f"pytest_add_cli_args_test_selection = {quoted(tests)}\n"
        f'pytest_add_cli_args = {quoted(["-m", "not slow", "-p", "no:cacheprovider", "-q"])}\n'
    )


def statuses(mutmut: str, workdir: Path, env: dict) -> dict[str, str]:
    """mutmut's state of each scored mutant (``killed``, ``survived``, ``not checked``, ...)."""
    listing = subprocess.run([mutmut, "results", "--all", "true"], cwd=workdir, env=env, capture_output=True, text=True).stdout
    status = {}
    for line in listing.splitlines():
        name, _, state = line.strip().rpartition(": ")
        if name and any(fnmatch.fnmatch(name, pattern) for pattern in MUTANTS):
            status[name] = state
    return status


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/deepi2p-mutation"))
    parser.add_argument("--max_children", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--tests", nargs="*", default=TESTS)
    parser.add_argument("--resume", action="store_true", help="keep --workdir; check what it left unchecked or alive")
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
        pyproject = (REPO / "pyproject.toml").read_text()
        # the copy's own settings: no doctest collection of the whole package
        (args.workdir / "pyproject.toml").write_text(pyproject.replace('addopts = "-ra --doctest-modules"', 'addopts = "-ra"')
                                                     + mutmut_settings(args.tests))
        # the real KITTI sample sits beside the checkout; the tests run in
        # <workdir>/mutants and look for it beside that folder
        shared = REPO.parent / "shared"
        if shared.is_dir():
            (args.workdir / "shared").symlink_to(shared)
    env = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    start = time.perf_counter()
    if args.resume:
        # the tests as they are now, beside the mutants' state; then the
        # mutants not checked and those that survived older tests, by name
        # (`mutmut run PATTERN` would check every match again)
        for folder in (args.workdir / "tests", args.workdir / "mutants" / "tests"):
            shutil.rmtree(folder)
            shutil.copytree(REPO / "tests", folder, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        todo = [name for name, state in statuses(mutmut, args.workdir, env).items() if state in ("not checked", *NOT_KILLED)]
    else:
        todo = MUTANTS
    if todo:
        run = subprocess.run([mutmut, "run", "--max-children", str(args.max_children), *todo], cwd=args.workdir, env=env)
        if run.returncode != 0:
            print(f"mutmut run failed ({run.returncode})", file=sys.stderr)
            return 1
    status = statuses(mutmut, args.workdir, env)
    counts = {state: sum(1 for s in status.values() if s == state) for state in sorted(set(status.values()))}
    killed = sum(counts.get(state, 0) for state in KILLED)
    scored = killed + sum(counts.get(state, 0) for state in NOT_KILLED)
    print(f"mutated: {', '.join(MUTANTS)}; tests: {' '.join(args.tests)} (not slow)")
    print(f"mutants: {counts}")
    print(f"killed {killed} of {scored} scored mutants: score {killed / max(scored, 1):.1%}"
          f" ({(time.perf_counter() - start) / 60:.1f} min)")
    survivors = [name for name, state in status.items() if state in NOT_KILLED]
    diffs = [subprocess.run([mutmut, "show", name], cwd=args.workdir, env=env, capture_output=True, text=True).stdout for name in survivors]
    (args.workdir / "survivors.txt").write_text("\n".join(diffs))
    print(f"{len(survivors)} not killed: {args.workdir / 'survivors.txt'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
