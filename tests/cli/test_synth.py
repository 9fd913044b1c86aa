"""`deepi2p synth`: usage errors exit 2 with a message; the help and the previews."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from deepi2p.cli.synth import main


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--frames", "0"], "--frames"),
        (["--frames", "-1"], "--frames"),
        (["--width", "0"], "--width"),
        (["--sequences", "0"], "--sequences"),
        (["--frames", "two"], "--frames"),
        (["--tree-density", "-0.1"], "--tree-density"),
        (["--layout", "spiral"], "--layout"),
    ],
)
def test_cli_usage_errors_exit_2_with_a_message(tmp_path, capsys, argv, option):
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(tmp_path / "out"), "--no-progress", *argv])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert option in error and "Traceback" not in error
    assert not (tmp_path / "out").exists()


def test_cli_help_and_preview(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    help_text = capsys.readouterr().out
    assert "--columns" in help_text and "--layout {grid,winding}" in help_text
    out = tmp_path / "out"
    assert (
        main(
            [
                "--out",
                str(out),
                "--sequences",
                "1",
                "--frames",
                "2",
                "--width",
                "160",
                "--height",
                "48",
                "--beams",
                "16",
                "--columns",
                "128",
                "--preview",
                "2",
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    previews = sorted(p.name for p in (out / "preview").iterdir())
    assert previews == ["00_000000.png", "00_000001.png"]
    overlay = cv2.imread(str(out / "preview" / previews[0]))
    image = cv2.imread(str(out / "sequences/00/image_2/000000.png"))
    assert overlay.shape == image.shape and not np.array_equal(overlay, image)
