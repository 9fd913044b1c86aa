"""deepi2p.parsing: the config a command line gives: its mistakes in one line, read from it, not from jsonargparse."""

import pickle
from pathlib import Path

import pytest

from deepi2p.errors import SettingError, UserError, user_error
from deepi2p.parsing import given_config, one_line

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
SYNTHETIC = ["--config", str(CONFIGS / "synthetic.yaml")]


def test_given_config_merges_files_text_and_options_in_order(tmp_path):
    first = tmp_path / "a.yaml"
    first.write_text("model:\n  class_path: DeepI2P\n  init_args:\n    fusion: NoFusion\n    lr: 1\n")
    argv = [
        "fit",
        "-c",
        str(first),
        "--config=model:\n  init_args:\n    lr: 2\n",
        "--model.init_args.fusion.init_args.x",
        "3",
        "--print_config",
        "--data=KittiDataModule",
    ]
    assert given_config(argv) == {
        "model": {
            "class_path": "DeepI2P",
            "init_args": {"fusion": {"class_path": "NoFusion", "init_args": {"x": 3}}, "lr": 2},
        },
        "data": "KittiDataModule",
    }
    # a component of another class replaces the earlier one whole (its init_args are not the new class's)
    argv = ["--config", str(first), "--model", "{class_path: MatchNet2D3D, init_args: {k: 1}}"]
    assert given_config(argv)["model"] == {"class_path": "MatchNet2D3D", "init_args": {"k": 1}}


@pytest.mark.parametrize("config", sorted(CONFIGS.glob("*.yaml")), ids=lambda path: path.name)
def test_a_shipped_config_has_no_mistake(config):
    assert one_line(["fit", "--config", str(config)], None) is None


@pytest.mark.parametrize(
    "given, line",
    [
        (["--model", "DeepI2Q"], "model: no LightningModule 'DeepI2Q'; choose one of DeepI2P, DirectRegression, "),
        (["--model.init_args.fusion", "NoFusoin"], "model.init_args.fusion: no Fusion 'NoFusoin'; choose one of "),
        (["--model.init_args.fusion", "deepi2p.models.Nope"], "model.init_args.fusion: no Fusion 'deepi2p.models.No"),
        (["--model.init_args.fusion", "deepi2p.models.DeepI2P"], "model.init_args.fusion: no Fusion 'deepi2p.models."),
        (["--model.init_args.solvers", "[GridPnPSolver, Grid]"], "model.init_args.solvers: no PoseSolver 'Grid'"),
        (["--model.init_args.fusion.init_args.hiddn", "3"], "model.init_args.fusion.init_args: AttentionFusion takes "),
        (["--data.init_args.num_points", "5"], "data.init_args: SyntheticDataModule takes no 'num_points'; it is "),
        (["--model.init_args.lr", "1"], "model.init_args: DeepI2P takes no 'lr'; it is model.init_args.schedule.lr"),
        (["--data.init_args.augmentation.mirorr", "1"], "data.init_args.augmentation: Augmentation has no 'mirorr'"),
        (["--data.init_args.batch_size", "8.5"], "data.init_args.batch_size: Expected a <class 'int'>. Got value: 8.5"),
        (["--data.init_args.batch_size", "true"], "data.init_args.batch_size: Expected a <class 'int'>. Got value: "),
        (["--data.init_args.augmentation.mirror", "x"], "data.init_args.augmentation.mirror: Expected a <class 'flo"),
        (["--solver", "GridPnP"], "solver: no PoseSolver 'GridPnP'; choose one of GridPnPSolver, "),
        (["--solver", "GridPnPSolver", "--solver.init_args.bogus", "1"], "solver.init_args: GridPnPSolver takes no "),
    ],
)
def test_a_mistake_is_one_line_naming_the_setting(given, line):
    argv = [*SYNTHETIC, *given] if given[0] != "--solver" else given
    found = one_line(argv, None)
    assert found is not None and found.startswith(line) and "\n" not in found, found


@pytest.mark.parametrize(
    "given",
    [
        ["--model.init_args.schedule.lr", "1e-3"],  # YAML reads it as text, jsonargparse as a number
        ["--model.init_args.fusion", "NoFusion"],  # a class of its own, without the earlier init_args
        ["--data.init_args.batch_size", "4", "--data.init_args.preprocessing.num_points", "64"],
        ["--trainer.max_epochs", "x"],  # not read here: jsonargparse's report
    ],
)
def test_what_is_no_mistake_here_is_none(given):
    assert one_line([*SYNTHETIC, *given], None) is None


def test_a_value_a_component_rejected_is_its_own_line():
    try:
        try:
            raise SettingError("num_points must be positive, not 0", owner=object())
        except ValueError as error:
            raise TypeError("Does not validate against any of the Union subtypes\n...") from error
    except TypeError as wrapped:
        assert one_line(SYNTHETIC, wrapped) == "object: num_points must be positive, not 0"
        assert user_error(wrapped) == "object: num_points must be positive, not 0"
    assert user_error(ValueError("a bug")) is None


def test_a_setting_error_is_a_value_error_and_a_user_error_that_pickles():
    from deepi2p.datasets import Preprocessing

    with pytest.raises(SettingError) as error:
        Preprocessing(num_points=0)
    assert isinstance(error.value, ValueError) and isinstance(error.value, UserError)
    assert str(error.value) == "Preprocessing: num_points must be positive, not 0"
    # (a DataLoader worker's error reaches the main process pickled)
    assert str(pickle.loads(pickle.dumps(error.value))) == str(error.value)
    from deepi2p.tasks import Schedule

    with pytest.raises(SettingError, match="schedule: lr > 0"):
        Schedule(lr=0)
