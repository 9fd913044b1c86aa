"""deepi2p.build.build: a config's model and data module, and its errors as one line."""

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def test_build_makes_a_configs_model_and_data_and_raises_one_line(tmp_path):
    from deepi2p.build import build
    from deepi2p.datasets import SyntheticDataModule
    from deepi2p.errors import UserError
    from deepi2p.tasks import DeepI2P

    # a fit config's trainer, optimiser and seed are not the model's: read and left
    built = build(CONFIGS / "synthetic.yaml", overrides=["--data.init_args.batch_size", "3"], pretrained=False)
    assert isinstance(built.model, DeepI2P) and isinstance(built.data, SyntheticDataModule)
    assert built.data.batch_size == 3 and built.source == str(CONFIGS / "synthetic.yaml")
    for overrides, line in [
        (["--data.init_args.preprocessing.num_points", "6"], "Preprocessing: num_points 6"),
        (["--model.init_args.fusion", "NoFusoin"], "model.init_args.fusion: no Fusion 'NoFusoin'"),
    ]:
        with pytest.raises(UserError) as error:
            build(CONFIGS / "synthetic.yaml", overrides=overrides, pretrained=False)
        assert str(error.value).startswith(line) and "\n" not in str(error.value)
    with pytest.raises(UserError, match="config file not found"):
        build(tmp_path / "missing.yaml")


def test_the_data_states_the_image_size_and_node_counts_and_the_encoders_the_widths():
    # the model's image size and node counts are the data's (linked), for one
    # data module and for a mix (its first part's); the fusion and decoder widths the encoders'
    from deepi2p.build import build

    size = ["--data.init_args.preprocessing.image_size", "[96, 320]", "--data.init_args.preprocessing.num_nodes1", "48"]
    model = build(CONFIGS / "synthetic.yaml", overrides=size, pretrained=False).model
    assert model.image_size == model.fusion.image_size == (96, 320) and model.grid_head.num_cells == 3 * 10
    assert model.point_encoder.num_nodes == (48, 32)
    assert model.fusion.node_channels == model.point_encoder.out_channels[:2]
    assert model.decoder.point_channels == model.point_encoder.out_channels
    assert model.decoder.image_channels == model.image_encoder.out_channels
    mixed = build(CONFIGS / "synthetic_paper.yaml", CONFIGS / "mixed_real.yaml", pretrained=False)
    assert mixed.model.image_size == tuple(mixed.data.parts[0].options["preprocessing"].image_size) == (64, 256)


def test_exported_weights_carry_the_data_settings_given_and_refuse_to_overwrite(tmp_path):
    from deepi2p.build import checkpoint_config, export_weights, read_checkpoint
    from deepi2p.errors import UserError
    from deepi2p.files import SHIPPED_WEIGHTS

    data = {"class_path": "deepi2p.datasets.KittiDataModule", "init_args": {"root": "trained", "cameras": [2]}}
    target = export_weights(str(SHIPPED_WEIGHTS), str(tmp_path / "w.ckpt"), data=data)
    exported, shipped = read_checkpoint(str(target)), read_checkpoint(str(SHIPPED_WEIGHTS))
    assert exported["state_dict"].keys() == shipped["state_dict"].keys()
    assert exported["hyper_parameters"] == shipped["hyper_parameters"] and "optimizer_states" not in exported
    config = checkpoint_config(exported, "mine")
    assert config["data"] == {"class_path": data["class_path"], "init_args": {"root": "mine", "cameras": [2]}}
    with pytest.raises(UserError, match="exists"):
        export_weights(str(SHIPPED_WEIGHTS), str(target))
