"""MixedDataModule: training draws shared out by part and by place, every part's evaluation splits, places apart."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
import torch
import yaml

from deepi2p.datasets import KittiDataModule, MixedDataModule, Preprocessing
from deepi2p.datasets.datamodules import training_places
from deepi2p.errors import DatasetError

SMALL = Preprocessing(num_points=256, image_size=(64, 128), image_scale=0.25, num_nodes1=8, num_nodes2=4)


def part(root, train, val=(), test=(), places=None) -> KittiDataModule:
    return KittiDataModule(
        str(root),
        list(train),
        list(val),
        list(test),
        pairing="same_frame",
        cameras=[2],
        preprocessing=SMALL,
        places=places,
    )


def drawn_places(data: MixedDataModule, draws: int) -> Counter:
    """The places of ``draws`` training draws of ``data``'s sampler (no sample is read)."""
    loader = data.train_dataloader()
    torch.manual_seed(0)
    names = []
    for index in list(iter(loader.sampler))[:draws]:
        part_index = next(i for i, end in enumerate(loader.dataset.cumulative_sizes) if index < end)
        dataset = loader.dataset.datasets[part_index]
        offset = index - ([0, *loader.dataset.cumulative_sizes][part_index])
        names.append(dataset.sequences[dataset.items[offset][0]].name)
    return Counter(names)


def test_training_draws_go_to_the_parts_by_share_and_to_places_alike(tiny_world):
    # part A: sequence 00 (6 frames) and frames 0-1 of 01 (2 frames), two places; part B: sequence 02
    a, b = part(tiny_world, ["00", "01:0-1"]), part(tiny_world, ["02"])
    by_frame = drawn_places(MixedDataModule([a, b], shares=[0.5, 0.5], epoch_size=8000), 8000)
    assert abs(by_frame["02"] / 8000 - 0.5) < 0.03
    assert abs(by_frame["00"] / (by_frame["00"] + by_frame["01"]) - 6 / 8) < 0.03, by_frame
    by_place = drawn_places(MixedDataModule([a, b], shares=[3, 1], weigh="place", epoch_size=8000), 8000)
    assert abs(by_place["02"] / 8000 - 0.25) < 0.03
    assert abs(by_place["00"] / by_place["01"] - 1.0) < 0.1, by_place
    # no shares: by the parts' training frames (8 and 6)
    by_size = drawn_places(MixedDataModule([a, b], epoch_size=7000), 7000)
    assert abs(by_size["02"] / 7000 - 6 / 14) < 0.03


def test_evaluation_splits_are_every_parts_in_turn_and_settings_rebuild_it(tiny_world):
    data = MixedDataModule([part(tiny_world, ["00"], ["01"]), part(tiny_world, [], ["02:0-2"])], batch_size=4)
    data.setup("validate")
    names = [name for batch in data.val_dataloader() for name in batch["sequence"]]
    assert names == ["01"] * 6 + ["02"] * 3
    rebuilt = MixedDataModule(**{k: v for k, v in data.hparams.items() if not k.startswith("_")})
    assert rebuilt.places("val") == data.places("val") == ["synthetic/01", "synthetic/02"]
    checkpoint = {"datamodule_hyper_parameters": {"_class_path": "deepi2p.datasets.MixedDataModule", **data.hparams}}
    assert training_places(checkpoint) == ["synthetic/00"]


def test_parts_that_share_a_place_across_splits_are_refused_at_fit(tiny_world):
    data = MixedDataModule([part(tiny_world, ["00", "01"]), part(tiny_world, [], [], ["02"], places={"02": "01"})])
    with pytest.raises(DatasetError, match="train and test share the place of synthetic/01"):
        data.setup("fit")
    with pytest.raises(ValueError, match="shares: one non-negative share per part"):
        MixedDataModule([part(tiny_world, ["00"])], shares=[1, 1])


def test_a_mixture_a_config_builds_records_each_parts_own_settings(tiny_world, tmp_path):
    from deepi2p.build import built_cli, with_model_and_data_configs

    parts = [
        {"class_path": "KittiDataModule", "init_args": {"root": str(tiny_world), "train_sequences": ["00"]}},
        {
            "class_path": "KittiDataModule",
            "init_args": {"root": str(tiny_world), "train_sequences": [], "val_sequences": ["02"]},
        },
    ]
    config = tmp_path / "mixed.yaml"
    config.write_text(yaml.safe_dump({"data": {"class_path": "MixedDataModule", "init_args": {"parts": parts}}}))
    base = Path(__file__).resolve().parents[2] / "configs" / "synthetic.yaml"
    cli = built_cli(with_model_and_data_configs(["--config", str(base), "--config", str(config)]), pretrained=False)
    recorded = cli.datamodule.hparams["parts"]
    assert [part["init_args"]["train_sequences"] for part in recorded] == [["00"], []]
    assert [part["class_path"] for part in recorded] == ["deepi2p.datasets.KittiDataModule"] * 2
    checkpoint = {
        "datamodule_hyper_parameters": {"_class_path": "deepi2p.datasets.MixedDataModule", **cli.datamodule.hparams}
    }
    assert training_places(checkpoint) == ["synthetic/00"]
