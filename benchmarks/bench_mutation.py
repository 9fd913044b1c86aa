"""Mutation score of the geometric core: the share of mutants the fast tests kill.

Runs mutmut (``pip install mutmut``) over ``deepi2p/geometry/`` and the
solver's residual core (``deepi2p/solvers/core.py``: the frustum residuals and
their Jacobian, the Levenberg-Marquardt loop, the starts), each mutant tested
by the fast tests that cover it (mutmut picks them from a first coverage run
of ``--tests``). The repository is copied into ``--workdir`` first, so the
checkout gets no ``mutants/`` folder and no mutmut settings. Prints the counts
and the score and writes the surviving mutants' diffs to
``<workdir>/survivors.txt``.

    .venv/bin/python benchmarks/bench_mutation.py [--workdir /tmp/deepi2p-mutation] [--max_children 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MUTATED = ["deepi2p/geometry/*", "deepi2p/solvers/core.py"]
# the tests of the geometry and the solvers, without the slow ones
TESTS = ["tests/test_geometry.py", "tests/test_solvers.py", "tests/test_robust_solvers.py", "deepi2p/geometry"]


def mutmut_settings(tests: list[str]) -> str:
    quoted = lambda items: "[" + ", ".join(json.dumps(item) for item in items) + "]"  # noqa: E731
    return (
        "\n[tool.mutmut]\n"
        'source_paths = ["deepi2p"]\n'
        f"only_mutate = {quoted(MUTATED)}\n"
        f"pytest_add_cli_args_test_selection = {quoted(tests)}\n"
        f'pytest_add_cli_args = {quoted(["-m", "not slow", "-p", "no:cacheprovider", "-q"])}\n'
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/deepi2p-mutation"))
    parser.add_argument("--max_children", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--tests", nargs="*", default=TESTS)
    args = parser.parse_args()
    mutmut = shutil.which("mutmut", path=str(Path(sys.executable).parent)) or shutil.which("mutmut")
    if mutmut is None:
        print("mutmut is not installed: pip install mutmut", file=sys.stderr)
        return 2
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
    run = subprocess.run([mutmut, "run", "--max-children", str(args.max_children)], cwd=args.workdir, env=env)
    if run.returncode != 0:
        print(f"mutmut run failed ({run.returncode})", file=sys.stderr)
        return 1
    subprocess.run([mutmut, "export-cicd-stats"], cwd=args.workdir, env=env, check=True, capture_output=True)
    stats = json.loads((args.workdir / "mutants" / "mutmut-cicd-stats.json").read_text())
    killed, survived = stats.get("killed", 0), stats.get("survived", 0)
    timeout = stats.get("timeout", 0)
    scored = killed + survived + timeout
    print(json.dumps(stats, indent=2))
    print(f"mutated: {', '.join(MUTATED)}; tests: {' '.join(args.tests)} (not slow)")
    print(f"killed {killed} (+{timeout} timed out) of {scored} scored mutants: score {(killed + timeout) / max(scored, 1):.1%}"
          f" in {(time.perf_counter() - start) / 60:.1f} min")
    listing = subprocess.run([mutmut, "results"], cwd=args.workdir, env=env, capture_output=True, text=True).stdout
    survivors = [line.split(":")[0].strip() for line in listing.splitlines() if line.strip().endswith("survived")]
    diffs = [subprocess.run([mutmut, "show", name], cwd=args.workdir, env=env, capture_output=True, text=True).stdout for name in survivors]
    (args.workdir / "survivors.txt").write_text("\n".join(diffs))
    print(f"{len(survivors)} survivors: {args.workdir / 'survivors.txt'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
