"""generate() and its writer: same seed same bytes, bad arguments, overwrite, resume, atomic writes, depth maps."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from deepi2p.cli.synth import main
from deepi2p.files import read_depth
from deepi2p.synth import Density, SynthConfig, generate, render_frame, writer

TINY = SynthConfig(width=160, height=48, beams=16, columns=128)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_world(tmp_path):
    first = generate(tmp_path / "a", sequences=1, frames=3, seed=3, config=TINY, progress=False)
    second = generate(tmp_path / "b", sequences=1, frames=3, seed=3, config=TINY, progress=False, workers=2)
    other = generate(tmp_path / "c", sequences=1, frames=3, seed=4, config=TINY, progress=False)
    assert _files(first) == _files(second)
    scans = [(root / "sequences/00/velodyne/000001.bin").read_bytes() for root in (first, other)]
    assert scans[0] != scans[1]


@pytest.mark.parametrize(
    ("kwargs", "option"),
    [
        ({"frames": 0}, "--frames"),
        ({"frames": -3}, "--frames"),
        ({"sequences": 0}, "--sequences"),
        ({"seed": -1}, "--seed"),
        ({"frames": 2.5}, "--frames"),
        ({"preview": 9}, "--preview"),
        ({"config": SynthConfig(width=0)}, "--width"),
        ({"config": SynthConfig(height=0)}, "--height"),
        ({"config": SynthConfig(beams=0)}, "--beams"),
        ({"config": SynthConfig(columns=-1)}, "--columns"),
        ({"config": SynthConfig(max_range=0.0)}, "--max-range"),
        ({"config": SynthConfig(density=Density(cars=1.5))}, "--car-density"),
        ({"config": SynthConfig(layout="spiral")}, "--layout"),
    ],
)
def test_bad_arguments_name_the_option_and_write_nothing(tmp_path, kwargs, option):
    arguments = {"sequences": 1, "frames": 2, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=option):
        generate(tmp_path / "out", progress=False, **arguments)
    assert list(tmp_path.iterdir()) == []


def test_refuses_a_non_empty_folder_and_overwrite_touches_only_its_own(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="--overwrite"):
        generate(out, sequences=1, frames=1, config=TINY, progress=False)
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(out), "--frames", "1", "--no-progress"])
    assert exit_info.value.code == 2 and "not empty" in capsys.readouterr().err
    generate(out, sequences=1, frames=3, config=TINY, overwrite=True, progress=False)
    generate(out, sequences=1, frames=2, config=TINY, overwrite=True, progress=False)
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in (out / "sequences/00/velodyne").iterdir()) == ["000000.bin", "000001.bin"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_an_interrupted_run_resumes_keeping_complete_frames(tmp_path, monkeypatch):
    reference = _files(generate(tmp_path / "clean", sequences=1, frames=5, config=TINY, progress=False))
    out = tmp_path / "crashed"
    rendered = []

    def crash_on_fourth(world, index, right=False):
        if len(rendered) == 3:
            raise RuntimeError("simulated crash")
        rendered.append(index)
        return render_frame(world, index, right)

    monkeypatch.setattr(writer, "render_frame", crash_on_fourth)
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate(out, sequences=1, frames=5, config=TINY, progress=False)
    monkeypatch.undo()
    # A crash inside a write leaves only a hidden temporary file, never a truncated frame.
    (out / "sequences/00/velodyne/.000004.bin.123.tmp").write_bytes(b"half")
    written = {p: p.stat().st_mtime_ns for p in (out / "sequences/00/velodyne").glob("*.bin")}
    assert len(written) == 3
    for path in written:
        assert path.read_bytes() == reference[str(path.relative_to(out))]
    with pytest.raises(FileExistsError):
        generate(out, sequences=1, frames=5, config=TINY, progress=False)
    with pytest.raises(ValueError, match="frames"):
        generate(out, sequences=1, frames=6, config=TINY, resume=True, progress=False)
    generate(out, sequences=1, frames=5, config=TINY, resume=True, progress=False)
    assert _files(out) == reference
    assert {p: p.stat().st_mtime_ns for p in written} == written


def test_write_atomic_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "000000.bin"

    def fail(*_):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        writer.write_atomic(target, b"\0" * 16)
    assert not target.exists()
    assert all(p.name.startswith(".") and p.name.endswith(".tmp") for p in tmp_path.iterdir())


@pytest.mark.parametrize("realism", [False, True])
def test_rendering_the_right_camera_leaves_the_scans_and_camera_2_the_same_bytes(tmp_path, realism):
    config = SynthConfig(width=160, height=48, beams=16, columns=128, realism=realism)
    left = generate(tmp_path / "left", sequences=1, frames=2, seed=3, config=config, progress=False, depth=True)
    both = generate(
        tmp_path / "both", sequences=1, frames=2, seed=3, config=config, progress=False, depth=True, cameras=(2, 3)
    )
    left_files, both_files = _files(left), _files(both)
    assert {k: v for k, v in both_files.items() if k != "synth.json"}.items() >= {
        k: v for k, v in left_files.items() if k != "synth.json"
    }.items()
    right = sorted(k for k in both_files if k not in left_files)
    assert right == [f"sequences/00/{kind}_3/00000{i}.png" for kind in ("depth", "image") for i in (0, 1)]
    assert writer.rendered_cameras(both) == [2, 3] and writer.rendered_cameras(left) == [2]
    assert "cameras" not in writer.read_manifest(left)  # a camera-2 world keeps the manifest it always had
    # An interrupted two-camera run resumes the frame whose right image is missing.
    (both / "sequences/00/image_3/000001.png").unlink()
    generate(
        both, sequences=1, frames=2, seed=3, config=config, progress=False, depth=True, cameras=(2, 3), resume=True
    )
    assert _files(both) == both_files
    with pytest.raises(ValueError, match="--cameras"):
        generate(tmp_path / "bad", sequences=1, frames=2, config=TINY, progress=False, cameras=(3,))


def _digest(root: Path) -> str:
    digest = hashlib.sha256()
    for name, data in _files(root).items():
        digest.update(name.encode())
        digest.update(data)
    return digest.hexdigest()


# SHA-256 of every file's name and bytes, recorded before the winding layout
# existed, with numpy 2.4.6 and OpenCV 5.1.0 on x86-64: other builds may round
# a float differently (numpy's SIMD paths differ between CPUs and versions).
_GRID_DIGESTS = {
    "tiny": "799b692729a2935032312c1078102db2d293a81449bdfce3743a7f26576e8ec2",
    "clutter, realism, depth, cameras 2 3": "7a69b0b70570fa67371f54cd17fba2e4686c4f0379adf67508796ace4b8a18ff",
}


@pytest.mark.skipif(
    (np.__version__, cv2.__version__) != ("2.4.6", "5.1.0"),
    reason="the digests hold for the numpy and OpenCV they were recorded with",
)
@pytest.mark.parametrize(
    ("case", "kwargs"),
    [
        ("tiny", {"sequences": 2, "frames": 3, "seed": 3, "config": TINY}),
        (
            "clutter, realism, depth, cameras 2 3",
            {
                "sequences": 1,
                "frames": 4,
                "seed": 5,
                "depth": True,
                "cameras": (2, 3),
                "config": SynthConfig(
                    width=200, height=64, beams=24, columns=256, realism=True, density=Density(clutter=0.6)
                ),
            },
        ),
    ],
)
def test_the_default_layout_writes_the_bytes_it_always_wrote(tmp_path, case, kwargs):
    root = generate(tmp_path / "world", progress=False, **kwargs)
    assert "layout" not in writer.read_manifest(root)["config"]
    assert _digest(root) == _GRID_DIGESTS[case]


def test_a_winding_world_is_the_same_bytes_for_the_same_seed(tmp_path):
    config = dataclasses.replace(TINY, layout="winding", density=Density(clutter=0.5))
    first = generate(tmp_path / "a", sequences=2, frames=3, seed=3, config=config, progress=False)
    second = generate(tmp_path / "b", sequences=2, frames=3, seed=3, config=config, progress=False, workers=2)
    other = generate(tmp_path / "c", sequences=2, frames=3, seed=4, config=config, progress=False)
    assert _files(first) == _files(second)
    assert _files(first)["sequences/00/velodyne/000001.bin"] != _files(other)["sequences/00/velodyne/000001.bin"]
    assert writer.read_manifest(first)["config"]["layout"] == "winding"
    grid = generate(tmp_path / "grid", sequences=2, frames=3, seed=3, config=TINY, progress=False)
    assert _files(grid)["poses/00.txt"] != _files(first)["poses/00.txt"]


def test_synth_writes_depth_maps_that_agree_with_the_scan(tmp_path):
    root = generate(tmp_path / "w", sequences=1, frames=2, seed=5, progress=False, depth=True)
    assert json.loads((root / "synth.json").read_text())["depth"] is True
    folder = root / "sequences" / "00"
    depth = read_depth(folder / "depth_2" / "000001.png")
    assert depth.shape == (376, 1241) and (depth == 0).any() and (depth > 0).mean() > 0.5  # sky is unknown
    calib = {
        line.split(":")[0]: np.array(line.split()[1:], float)
        for line in (folder / "calib.txt").read_text().splitlines()
    }
    P2 = calib["P2"].reshape(3, 4) @ np.vstack([calib["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    scan = np.fromfile(folder / "velodyne" / "000001.bin", np.float32).reshape(-1, 4)[:, :3]
    uvw = np.column_stack([scan, np.ones(len(scan))]) @ P2.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    inside = (uvw[:, 2] > 1) & (u >= 0) & (u < 1241) & (v >= 0) & (v < 376)
    z = depth[v[inside].astype(int), u[inside].astype(int)]
    # P2's third row is camera 2's z: the map holds depth along the optical axis
    error = np.abs(z - uvw[inside, 2]) / uvw[inside, 2]
    assert inside.sum() > 1000 and np.median(error) < 0.01
    # a world written without depth refuses to be resumed with it
    plain = generate(tmp_path / "plain", sequences=1, frames=1, seed=5, progress=False)
    assert not (plain / "sequences" / "00" / "depth_2").exists()
    with pytest.raises(ValueError, match="depth"):
        generate(plain, sequences=1, frames=1, seed=5, progress=False, resume=True, depth=True)
