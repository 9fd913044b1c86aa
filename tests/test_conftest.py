"""tests/conftest.py's real-data plumbing, in a pytest run of its own where
../shared/data is missing: the ``real_data`` marker, the summary line and CI's
failure instead of a skip."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def run_pytest(folder: Path, *args: str, ci: bool) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "CI"} | ({"CI": "1"} if ci else {})
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_frames.py", *args],
        cwd=folder,
        env=env,
        capture_output=True,
        text=True,
    )
    return done.stdout.splitlines()


def test_real_data_tests_are_marked_counted_and_fail_in_ci_without_the_data(tmp_path):
    # a checkout without ../shared beside it: the copied conftest looks in tmp_path's parents
    folder = tmp_path / "checkout" / "tests"
    folder.mkdir(parents=True)
    shutil.copy(TESTS / "conftest.py", folder)
    shutil.copy(TESTS.parent / "pyproject.toml", folder.parent)
    (folder / "test_frames.py").write_text(
        "def test_reads_the_sample(kitti_sample):\n    pass\n\n\ndef test_reads_nothing():\n    pass\n"
    )
    lines = run_pytest(folder, "-m", "real_data", ci=False)
    assert "real-data tests: 0 passed, 1 skipped" in lines and lines[-1].startswith("1 skipped, 1 deselected in")
    lines = run_pytest(folder, ci=True)
    summary = lines.index("real-data tests: 0 passed, 0 skipped, 1 error")
    # CI reads pytest's own last line: the real-data line comes before it
    assert summary < len(lines) - 1 and lines[-1].startswith("1 passed, 1 error in")
