"""tests/conftest.py: the real_data marker, the summary line and CI's failure instead of a skip; no network."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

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


def test_no_test_reaches_the_network():
    # the autouse no_network fixture: a download fails at once, loopback works
    import socket
    import urllib.request
    from urllib.error import URLError

    with pytest.raises(URLError, match="may not reach the network"):
        urllib.request.urlopen("http://download.pytorch.org/models/resnet18-f37072fd.pth", timeout=5)
    with pytest.raises(ConnectionRefusedError, match="may not reach the network"):
        socket.create_connection(("192.0.2.1", 80), timeout=5)
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    with socket.create_connection(server.getsockname(), timeout=5):
        pass
    server.close()


def test_a_missing_shared_sample_fails_in_ci(monkeypatch, tmp_path):
    # CI runs every real-data test: there a missing ../shared is a failure, not a skip
    from tests import conftest

    monkeypatch.setattr(conftest, "KITTI_SAMPLE", tmp_path / "absent")
    fixture = conftest.kitti_sample.__wrapped__
    monkeypatch.setenv("CI", "true")
    try:
        fixture()
    except pytest.skip.Exception:
        pytest.fail("under CI the missing sample skipped its tests")
    except pytest.fail.Exception as failure:
        assert "CI runs every real-data test" in str(failure)
    else:
        pytest.fail("under CI the missing sample was not reported")
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception):
        fixture()
