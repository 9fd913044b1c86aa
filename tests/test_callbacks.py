"""The callbacks: ModelCheckpoint after a smoke run, PredictionWriter's ranks, InitWeights."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from torch import nn

from deepi2p.callbacks import InitWeights


def test_fast_dev_run_leaves_an_earlier_last_checkpoint_alone(tmp_path):
    # a smoke run (--trainer.fast_dev_run) promises no checkpoints; Lightning's class still wrote
    # last-v1.ckpt beside the real run's last.ckpt, and --ckpt_path last picks the newest
    import lightning
    from lightning.pytorch.demos.boring_classes import BoringModel

    from deepi2p.callbacks import ModelCheckpoint

    def fit(**trainer_args):
        callback = ModelCheckpoint(dirpath=tmp_path, every_n_train_steps=2, save_last=True, filename="step-{step}")
        trainer = lightning.Trainer(
            callbacks=[callback],
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            accelerator="cpu",
            **trainer_args,
        )
        trainer.fit(BoringModel())

    fit(max_steps=3)
    before = (tmp_path / "last.ckpt").read_bytes()
    assert torch.load(tmp_path / "last.ckpt", map_location="cpu", weights_only=False)["global_step"] == 3
    fit(fast_dev_run=2)
    assert (tmp_path / "last.ckpt").read_bytes() == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["last.ckpt", "step-step=2.ckpt"]


def test_prediction_writer_ranks_write_beside_each_other_but_not_over_an_earlier_run(tmp_path):
    import types

    from deepi2p.callbacks import PredictionWriter

    writer = PredictionWriter(str(tmp_path))
    ranks = [types.SimpleNamespace(world_size=2, global_rank=r, is_global_zero=r == 0) for r in (0, 1)]
    for trainer in ranks:
        # rank 1 starts after rank 0 has written: its own files only are checked
        writer.on_predict_start(trainer, None)
        writer.write_on_batch_end(
            trainer,
            None,
            {"frustum_prob": torch.rand(1, 4)},
            None,
            {"points": torch.rand(1, 4, 3), "sequence": ["00"]},
            0,
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["batch_00000_rank_0.pt", "batch_00000_rank_1.pt"]
    saved = torch.load(tmp_path / "batch_00000_rank_1.pt", weights_only=False)
    assert saved["points"].shape == (1, 4, 3) and saved["sequence"] == ["00"]
    with pytest.raises(FileExistsError, match="1 prediction file"):
        writer.on_predict_start(ranks[0], None)


class _Net(nn.Module):
    def __init__(self, width: int = 4) -> None:
        super().__init__()
        self.layer = nn.Linear(3, width)


def test_init_weights_loads_another_runs_network_once(tmp_path):
    source, target = _Net(), _Net()
    path = tmp_path / "source.ckpt"
    torch.save({"state_dict": source.state_dict(), "epoch": 9}, path)
    fresh = SimpleNamespace(ckpt_path=None, global_step=0)
    target.device = torch.device("cpu")
    InitWeights(str(path)).on_fit_start(fresh, target)
    torch.testing.assert_close(target.layer.weight, source.layer.weight)
    # A resumed run keeps its own weights.
    other = _Net()
    other.device = torch.device("cpu")
    before = other.layer.weight.clone()
    InitWeights(str(path)).on_fit_start(SimpleNamespace(ckpt_path="last.ckpt", global_step=0), other)
    torch.testing.assert_close(other.layer.weight, before)
    wider = _Net(8)
    wider.device = torch.device("cpu")
    with pytest.raises(RuntimeError, match="size mismatch"):
        InitWeights(str(path)).on_fit_start(fresh, wider)
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        InitWeights(str(tmp_path / "missing.ckpt")).on_fit_start(fresh, target)


def test_init_weights_shipped_names_the_installed_weights_from_any_directory(tmp_path, monkeypatch):
    from deepi2p import callbacks

    source, target = _Net(), _Net()
    torch.save({"state_dict": source.state_dict()}, tmp_path / "installed.ckpt")
    monkeypatch.setattr(callbacks, "SHIPPED_WEIGHTS", tmp_path / "installed.ckpt")
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    target.device = torch.device("cpu")
    InitWeights("shipped").on_fit_start(SimpleNamespace(ckpt_path=None, global_step=0), target)
    torch.testing.assert_close(target.layer.weight, source.layer.weight)
