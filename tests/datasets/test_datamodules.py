"""The data modules: overlapping splits refused, the synthetic world's splits and generation, training places."""

from __future__ import annotations

import pytest

from deepi2p.datasets import KittiDataModule, SyntheticDataModule
from deepi2p.errors import DatasetError
from tests.datasets.helpers import make_world


def test_a_checkpoints_training_places_come_from_its_recorded_data_module():
    from deepi2p.datasets.datamodules import training_places

    recorded = {
        "_class_path": "deepi2p.datasets.KittiDataModule",
        "root": "/data/odometry",
        "train_sequences": ["00", "06"],
        "places": {"06": "01"},
    }
    assert training_places({"datamodule_hyper_parameters": recorded}) == ["odometry/00", "odometry/01"]
    assert training_places({}) is None  # not recorded: unknown
    assert training_places({"datamodule_hyper_parameters": {**recorded, "no_such_setting": 1}}) is None
    assert (
        training_places({"datamodule_hyper_parameters": {**recorded, "_class_path": "deepi2p.datasets.NoSuchModule"}})
        is None
    )


def test_fit_refuses_a_validation_split_that_shares_frames_with_test(tiny_world):
    from deepi2p.datasets import KittiDataModule
    from deepi2p.errors import DatasetError

    module = KittiDataModule(
        str(tiny_world),
        pairing="same_frame",
        cameras=[2],
        train_sequences=["00"],
        val_sequences=["01:0-2"],
        test_sequences=["01:2-5"],
        num_workers=0,
    )
    with pytest.raises(DatasetError, match="val and test share frames of 01:0-2"):
        module.setup("fit")
    with pytest.warns(UserWarning, match="share"):
        module.setup("validate")


@pytest.mark.parametrize(
    ("splits", "shared"),
    [
        ((["00", "09"], ["01"], ["09", "10"]), "train and test share frames of 09"),
        ((["00:0-2"], ["01"], ["00:3-5"]), "train and test share the place of 00"),
        ((["00"], ["00:3-5"], ["02"]), "train and val share frames of 00"),
        ((["00"], ["01"], ["06"]), "val and test share the place of 01"),  # 06 declared the place of 01
    ],
)
def test_fit_refuses_any_two_splits_that_share_a_frame_or_a_declared_place(tiny_world, splits, shared):
    from deepi2p.datasets import KittiDataModule
    from deepi2p.errors import DatasetError

    train, val, test = splits
    module = KittiDataModule(
        str(tiny_world),
        train_sequences=train,
        val_sequences=val,
        test_sequences=test,
        places={"06": "01"},
        num_workers=0,
    )
    with pytest.raises(DatasetError, match=shared):
        module.check_splits("fit")
    with pytest.warns(UserWarning, match=shared):
        module.check_splits("test")
    apart = KittiDataModule(
        str(tiny_world), train_sequences=["00"], val_sequences=["01"], test_sequences=["02:0-2"], places={"06": "01"}
    )
    apart.check_splits("fit")
    assert apart.places("test") == [f"{tiny_world.name}/02"] and apart.places("val") == [f"{tiny_world.name}/01"]


def test_synthetic_datamodule_splits_and_cli_options(tmp_path):
    root = make_world(tmp_path / "synthetic", sequences=("00", "01", "02"), frames=3)
    module = SyntheticDataModule(str(root), num_sequences=3, batch_size=2, num_workers=0)
    # three splits, each its own street grid: the test sequence chooses nothing
    assert module.sequences == {"train": ["00"], "val": ["01"], "test": ["02"]}
    module.prepare_data()  # the world exists: nothing generated
    assert sorted(p.name for p in (root / "sequences").iterdir()) == ["00", "01", "02"]

    from lightning.pytorch.cli import LightningArgumentParser

    parser = LightningArgumentParser()
    parser.add_lightning_class_args(KittiDataModule, "data")
    config = parser.parse_args(["--data.root", "DIR", "--data.pairing", "same_frame"]).data
    assert config.root == "DIR" and config.pairing == "same_frame" and config.train_sequences[0] == "00"
    with pytest.raises(SystemExit):
        parser.parse_args(["--data.root", "DIR", "--data.pairing", "sideways"])


def test_synthetic_datamodule_with_two_sequences_validates_and_tests_on_halves_of_the_last():
    module = SyntheticDataModule("unused", num_sequences=2, frames=10)
    assert module.sequences == {"train": ["00"], "val": ["01:0-4"], "test": ["01:5-9"]}
    # no frame twice, but one street: evaluation is warned, fit refused
    assert module.split_overlaps() == ["val and test share the place of 01"]
    with pytest.raises(DatasetError, match="val and test share the place of 01"):
        module.check_splits("fit")


@pytest.mark.slow
def test_synthetic_world_is_generated_on_first_use(tmp_path):
    synth = pytest.importorskip("deepi2p.synth")
    if not hasattr(synth, "generate"):
        pytest.skip("deepi2p.synth.generate not available yet")
    module = SyntheticDataModule(str(tmp_path / "world"), num_sequences=3, frames=4, batch_size=2, num_workers=0)
    module.prepare_data()
    module.setup("fit")
    batch = next(iter(module.train_dataloader()))
    assert batch["image"].shape == (2, 3, 160, 512) and batch["points"].shape == (2, 20480, 3)
    assert batch["frustum_label"].float().mean() > 0.01


def test_the_data_module_generates_the_world_it_is_configured_for(tmp_path, tiny_world):
    import shutil

    from deepi2p.synth.writer import sensor_settings

    root = tmp_path / "kitti_like"
    data = SyntheticDataModule(
        root=str(root), num_sequences=1, frames=2, realism=True, clutter_density=0.5, num_workers=0
    )
    data.prepare_data()
    assert sensor_settings(root) == (True, 0.5, "grid")
    # A world made with other settings is refused rather than read as this one.
    copy = tmp_path / "ideal"
    shutil.copytree(tiny_world, copy)
    with pytest.raises(
        DatasetError, match="realism=False, clutter_density=0.0, layout=grid, not the configured realism=True"
    ):
        SyntheticDataModule(root=str(copy), num_sequences=3, frames=6, realism=True, clutter_density=0.5).prepare_data()
    with pytest.raises(DatasetError, match="layout=grid, not the configured .* layout=winding"):
        SyntheticDataModule(root=str(copy), num_sequences=3, frames=6, layout="winding").prepare_data()
    winding = tmp_path / "winding"
    SyntheticDataModule(root=str(winding), num_sequences=1, frames=2, layout="winding", num_workers=0).prepare_data()
    assert sensor_settings(winding) == (False, 0.0, "winding")
    with pytest.raises(ValueError, match="layout must be one of grid, winding, not 'curvy'"):
        SyntheticDataModule(root=str(winding), layout="curvy")
