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
