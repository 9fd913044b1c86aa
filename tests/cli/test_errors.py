"""The deepi2p command's usage errors: one line naming the key, the value or the choices; unknown subcommands."""

from __future__ import annotations

from pathlib import Path

import pytest

from deepi2p.cli import main

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"


def test_unknown_component_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), "--model.init_args.fusion", "NoFusoin"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    # one line naming the key, the name and the valid choices
    assert (
        err == "deepi2p: error: model.init_args.fusion: no Fusion 'NoFusoin'; choose one of AttentionFusion, NoFusion\n"
    )


def test_unknown_solver_in_yaml_is_one_line_with_the_choices(tmp_path, capsys):
    config = tmp_path / "typo.yaml"
    config.write_text("model:\n  init_args:\n    solvers:\n      - class_path: GridPnPSolvr\n")
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), "--config", str(config)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "GridPnPSolvr" in err[0] and "GridPnPSolver, InverseProjectionSolver" in err[0], err


@pytest.mark.parametrize(
    "given, line",
    [
        # a data setting given as the DataModule's own argument names the group that holds it
        (
            ["--data.init_args.num_points", "5"],
            "data.init_args: SyntheticDataModule takes no 'num_points'; it is data.init_args.preprocessing.num_points",
        ),
        (
            ["--data.init_args.preprocessing.num_pointz", "5"],
            "data.init_args.preprocessing: Preprocessing has no 'num_pointz'; choose from num_points, image_size",
        ),
        (["--data.init_args.bogus", "5"], "data.init_args: SyntheticDataModule takes no 'bogus'"),
    ],
)
def test_an_argument_a_class_does_not_take_is_one_line(capsys, given, line):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), *given])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"deepi2p: error: {line}"), err


@pytest.mark.parametrize("command", ["fit", "evaluate"])
def test_a_value_a_component_rejects_is_one_line_naming_it(command, tmp_path, capsys):
    # the constructor's own error, not jsonargparse's dump of the whole config
    args = [
        command,
        "--config",
        str(CONFIGS / "kitti.yaml"),
        "--data.init_args.root",
        str(tmp_path),
        "--data.init_args.preprocessing.num_points",
        "6",
        "--model.init_args.image_encoder.init_args.pretrained",
        "false",
    ]
    code = main([*args, *(["--oracle", "true", "--output", str(tmp_path / "out")] if command == "evaluate" else [])])
    # (the last line: before it Lightning may log "Seed set to 0", or an earlier test's closed stream a logging error)
    err = capsys.readouterr().err
    assert code == 2 and err.splitlines()[-1] == (
        f"deepi2p {command}: error: Preprocessing: num_points 6 / num_nodes1 128 / "
        "num_nodes2 64: 128 nodes requested from 6 points"
    ), err
    assert "Union subtypes" not in err and "Given value" not in err


def test_a_value_of_the_wrong_type_is_one_line_naming_the_setting(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(CONFIGS / "synthetic.yaml"), "--data.init_args.batch_size", "eight"])
    assert exit_info.value.code == 2
    assert (
        capsys.readouterr().err
        == "deepi2p: error: data.init_args.batch_size: Expected a <class 'int'>. Got value: eight\n"
    )


def test_top_level_help_and_unknown_subcommand(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("fit", "evaluate", "register", "synth", "prepare-oxford", "report"):
        assert name in out
    assert main(["frobnicate"]) == 2
    assert "unknown subcommand 'frobnicate'" in capsys.readouterr().err


def test_synth_and_prepare_oxford_usage_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["synth", "--out", str(tmp_path / "w"), "--frames", "0"])
    assert exit_info.value.code == 2 and "--frames" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit) as exit_info:
        main(["synth", "--out", str(tmp_path / "full"), "--frames", "2"])
    assert exit_info.value.code == 2 and (tmp_path / "full" / "keep.txt").read_text() == "mine"
    code = main(["prepare-oxford", "--raw", str(tmp_path / "absent"), "--out", str(tmp_path / "o")])
    assert code == 2 and "absent" in capsys.readouterr().err
