"""`deepi2p register` in a lidar map: --near and --heading, a CSV of pairs, the virtual scan."""

from __future__ import annotations

import csv
import json

import numpy as np

from deepi2p.cli import main
from tests.cli.helpers import register_args
from tests.datasets.helpers import write_map


def test_register_in_a_lidar_map_with_near_and_heading(kitti_sample, tiny_checkpoint, tmp_path, capsys):
    # The scan placed in a "map" frame at UTM-like coordinates (float64 .npy),
    # turned 30 deg: with --near at the scan's origin and --heading 30 the same
    # registration comes back, expressed in the map's frame.
    M = write_map(kitti_sample, tmp_path / "map.npy", 30.0)
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path / "a")) == 0
    G_scan = np.array(json.loads((tmp_path / "a" / "reg" / "registration.json").read_text())["pose"])
    args = register_args(kitti_sample, tiny_checkpoint, tmp_path / "b", **{"--points": tmp_path / "map.npy"})
    # (the scan itself, so --virtual_scan false: the same points as the scan's registration)
    assert main(args + ["--near", *map(str, M[:3, 3]), "--heading", "30", "--virtual_scan", "false"]) == 0
    report = json.loads((tmp_path / "b" / "reg" / "registration.json").read_text())
    # (the untrained model's solve may fail, giving the identity in the sample's
    # frame; the frames' algebra is checked on real samples in tests/datasets/test_single.py)
    G_map = np.array(report["pose"])
    np.testing.assert_allclose(G_map @ M, G_scan, atol=2e-3)
    assert report["near"] == list(M[:3, 3]) and report["heading"] == 30.0
    # without --near the map's points are hundreds of km from its origin
    capsys.readouterr()
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path / "c", **{"--points": tmp_path / "map.npy"})) == 2
    assert "no points within" in capsys.readouterr().err


def test_register_pairs_reads_the_map_once_and_keeps_going(
    kitti_sample, tiny_checkpoint, tmp_path, capsys, monkeypatch
):
    import deepi2p.datasets.single as single

    M = write_map(kitti_sample, tmp_path / "map.npy", 30.0)
    images = kitti_sample / "sequences" / "00" / "image_2"
    near = ",".join(map(str, M[:3, 3]))
    (tmp_path / "pairs.csv").write_text(
        "image,points,near_x,near_y,near_z,heading\n"
        f"{images / '000000.png'},map.npy,{near},30\n"
        f"missing.png,map.npy,{near},30\n"
        f"{images / '000001.png'},map.npy,{near},\n"
    )
    reads = []
    monkeypatch.setattr(single, "read_points", lambda path, real=single.read_points: reads.append(path) or real(path))
    args = register_args(kitti_sample, tiny_checkpoint, tmp_path)
    del args[args.index("--image") : args.index("--image") + 2]
    del args[args.index("--points") : args.index("--points") + 2]
    assert main(args + ["--pairs", str(tmp_path / "pairs.csv"), "--heading", "10"]) == 2  # one row failed
    captured = capsys.readouterr()
    assert "row 1, skipped" in captured.err and "missing.png" in captured.err and "registered 2 of 3" in captured.out
    assert reads == [str(tmp_path / "map.npy")]  # one map for the three rows
    with (tmp_path / "reg" / "registrations.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert [bool(row["error"]) for row in rows] == [False, True, False]
    first = json.loads((tmp_path / "reg" / rows[0]["json"]).read_text())
    third = json.loads((tmp_path / "reg" / rows[2]["json"]).read_text())
    assert first["near"] == list(M[:3, 3]) and first["heading"] == 30.0 and third["heading"] == 10.0  # empty: the flag
    assert (tmp_path / "reg" / "00000_000000.png").stat().st_size > 1000
    # the batch's row is the single registration of the same image
    single_args = register_args(kitti_sample, tiny_checkpoint, tmp_path / "one", **{"--points": tmp_path / "map.npy"})
    assert main(single_args + ["--near", *map(str, M[:3, 3]), "--heading", "30"]) == 0
    alone = json.loads((tmp_path / "one" / "reg" / "registration.json").read_text())
    np.testing.assert_allclose(first["pose"], alone["pose"])
    # a second run into the same folder is refused; bad CSVs name the file and line
    capsys.readouterr()
    assert main(args + ["--pairs", str(tmp_path / "pairs.csv")]) == 2
    assert "registrations.csv exists" in capsys.readouterr().err
    (tmp_path / "bad.csv").write_text("image,points,near_x\nx.png,map.npy,3\n")
    (tmp_path / "nohead.csv").write_text("x.png,map.npy\n")
    for name, message in (
        ("bad.csv", "bad.csv, line 2: near_x, near_y and near_z go together"),
        ("nohead.csv", "'image' column"),
    ):
        assert main(args + ["--pairs", str(tmp_path / name), "--output", str(tmp_path / name)]) == 2
        assert message in capsys.readouterr().err
    assert (
        main(args + ["--pairs", str(tmp_path / "pairs.csv"), "--image", "x.png", "--output", str(tmp_path / "both")])
        == 2
    )
    assert "not both or neither" in capsys.readouterr().err


def test_register_virtually_scans_a_map_by_default(kitti_sample, tiny_checkpoint, tmp_path, capsys):
    from deepi2p.registration import scan_pattern

    M = write_map(kitti_sample, tmp_path / "map.npy", 30.0)
    near = ["--near", *map(str, M[:3, 3]), "--heading", "30"]
    args = register_args(kitti_sample, tiny_checkpoint, tmp_path / "a", **{"--points": tmp_path / "map.npy"})
    assert main(args + near) == 0
    assert "virtual scan at --near (64 beams +2..-24.8 deg, 1024 columns)" in capsys.readouterr().out
    report = json.loads((tmp_path / "a" / "reg" / "registration.json").read_text())
    # KITTI's scan (~2000 columns) scanned again from its own origin with 1024 columns keeps about 40%
    # of its points; the map's copy 400 m away is cropped first
    assert 0.25 * report["virtual_scan"]["of"] < report["virtual_scan"]["points"] < 0.6 * report["virtual_scan"]["of"]
    assert report["virtual_scan"]["of"] == len(np.load(tmp_path / "map.npy")) - 5000
    # --virtual_scan false: the map's points as they are; no --near (the car's own scan): none either
    assert (
        main(
            register_args(kitti_sample, tiny_checkpoint, tmp_path / "b", **{"--points": tmp_path / "map.npy"})
            + near
            + ["--virtual_scan", "false"]
        )
        == 0
    )
    assert json.loads((tmp_path / "b" / "reg" / "registration.json").read_text())["virtual_scan"] is None
    assert main(register_args(kitti_sample, tiny_checkpoint, tmp_path / "c")) == 0
    assert "virtual scan" not in capsys.readouterr().out
    assert json.loads((tmp_path / "c" / "reg" / "registration.json").read_text())["virtual_scan"] is None
    # a pattern that cannot be is named before the model runs
    assert (
        main(args + near + ["--scan_elevation", "2", "-24.8", "--scan_beams", "1", "--output", str(tmp_path / "d")])
        == 2
    )
    assert (
        "--scan_elevation / --scan_beams / --scan_columns: a virtual scan needs beams >= 2" in capsys.readouterr().err
    )
    # a model trained on Oxford's accumulated (map-like) clouds gets no virtual scan unless asked
    oxford = {"datamodule_hyper_parameters": {"_class_path": "deepi2p.datasets.OxfordDataModule"}}
    kitti = {"datamodule_hyper_parameters": {"_class_path": "deepi2p.datasets.KittiDataModule"}}
    assert scan_pattern(oxford) is None and scan_pattern(kitti) is not None
    assert scan_pattern(oxford, virtual_scan=True) is not None
