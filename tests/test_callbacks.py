"""The callbacks: the registration recorder's rows and summaries, ModelCheckpoint after a smoke run,
PredictionWriter's ranks, InitWeights."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lightning.pytorch import Trainer
from torch import nn
from torch.utils.data import DataLoader

from deepi2p.callbacks import InitWeights, PairRecord, RegistrationRecorder
from deepi2p.solvers import SolverResult
from deepi2p.tasks import RegistrationModule, Schedule
from tests.helpers import errors_from_poses

QUIET = dict(
    accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False
)


class _Shifted(RegistrationModule):
    """A stand-in registration model: each pair's pose is its truth moved ``shift`` m along x,
    solved in every validation and test step; a pair of ``failed`` reports a failed solve."""

    def __init__(self, shift: float = 0.5, failed: tuple[int, ...] = ()) -> None:
        super().__init__(["shifted"], Schedule())
        self.shift, self.failed = shift, failed
        self.weight = nn.Parameter(torch.zeros(()))

    def solve(self, batch, out, batch_idx, labels=None):
        pose = batch["G_gt"].clone()
        pose[:, 0, 3] += self.shift
        solved = torch.tensor([int(i) not in self.failed for i in batch["image_frame"]])
        return {}, {"shifted": SolverResult(pose, torch.zeros(len(pose)), solved)}, {"shifted": 0.25}

    def validation_step(self, batch, batch_idx):
        return self.record_solve("val", batch, None, batch_idx) if self.should_solve("val", batch_idx) else None

    def test_step(self, batch, batch_idx):
        return self.record_solve("test", batch, None, batch_idx)


def _pairs(n: int, batch_size: int = 2) -> DataLoader:
    frames = [{"G_gt": torch.eye(4), "image_frame": i, "cloud_frame": i, "sequence": "00"} for i in range(n)]
    return DataLoader(frames, batch_size=batch_size)


def test_a_recorder_on_a_plain_trainer_gathers_each_solved_pair_once_per_epoch():
    # Trainer.validate / Trainer.test of any registration model: the steps' solves reach the
    # recorder's rows, summaries and per-pair errors, begun afresh each epoch
    recorder = RegistrationRecorder()
    model = _Shifted(shift=0.5, failed=(3,))
    trainer = Trainer(callbacks=[recorder], **QUIET)
    logged = trainer.validate(model, _pairs(5), verbose=False)[0]
    rows = recorder.records["val"].rows()
    assert [(row["solver"], row["image_frame"]) for row in rows] == [("shifted", i) for i in range(5)]
    # the failed solve is scored at the identity, here the truth: 0 m, and still no success
    assert [row["rte"] for row in rows] == pytest.approx([0.5, 0.5, 0.5, 0.0, 0.5])
    assert [row["success"] for row in rows] == [True, True, True, False, True]
    assert [row["solver_success"] for row in rows] == [True, True, True, False, True]
    summary = recorder.records["val"].results["shifted"]
    assert summary["n"] == 5 and summary["success_rate"] == pytest.approx(0.8) == logged["val/shifted/success"]
    assert summary["failure_rate"] == pytest.approx(0.2) and summary["rte_mean"] == pytest.approx(0.4)
    assert recorder.records["val"].seconds == {"shifted": pytest.approx(0.75)}  # three batches of 0.25 s
    assert recorder.records["val"].errors["shifted"]["rte"].shape == (5,) and not recorder.records["test"].pairs
    trainer.validate(_Shifted(shift=3.0), _pairs(2), verbose=False)
    assert [row["rte"] for row in recorder.records["val"].rows()] == pytest.approx([3.0] * 2)
    assert recorder.records["val"].results["shifted"]["success_rate"] == 0.0
    trainer.test(model, _pairs(3), verbose=False)
    assert len(recorder.records["test"].rows()) == 3 and len(recorder.records["val"].rows()) == 2
    # a recorder of the test stage only; a model whose steps return something else: nothing recorded
    only_test = RegistrationRecorder(stages=("test",))
    Trainer(callbacks=[only_test], **QUIET).validate(model, _pairs(2), verbose=False)
    assert set(only_test.records) == {"test"} and not only_test.records["test"].pairs
    from lightning.pytorch.demos.boring_classes import BoringModel

    Trainer(callbacks=[recorder], limit_test_batches=2, **QUIET).test(BoringModel(), verbose=False)
    assert recorder.records["test"].rows() == [] and recorder.records["test"].results == {}
    with pytest.raises(ValueError, match="stages"):
        RegistrationRecorder(stages=("train",))


def test_the_per_pair_rows_and_the_summary_recompute_from_the_pairs_poses():
    # poses drawn here (scipy), solved by a stand-in model: the rows and the
    # summary must be what the published definitions give for them
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)

    def poses(n: int, degrees: float, metres: float) -> torch.Tensor:
        G = np.tile(np.eye(4), (n, 1, 1))
        G[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, np.radians(degrees), (n, 3))).as_matrix()
        G[:, :3, 3] = rng.normal(0, metres, (n, 3))
        return torch.from_numpy(G)

    truth = poses(12, 60.0, 5.0)
    truth[11] = poses(1, 0.5, 0.3)[0]  # a failure whose identity lies within 2 m / 5 deg is still no success
    predicted = truth @ poses(12, 1.5, 0.8)  # some within 2 m / 5 deg, some not
    solved = torch.tensor([True] * 10 + [False] * 2)

    class Solved(RegistrationModule):
        def solve(self, batch, out, batch_idx, labels=None):
            return {}, {"s": SolverResult(predicted.float(), torch.zeros(12), solved)}, {"s": 0.0}

    record = PairRecord()
    record.update(Solved(["s"], Schedule()).record_solve("test", {"G_gt": truth.float()}, None, 0))
    record.compute()
    rows = record.rows()
    own = np.array([errors_from_poses(row) for row in rows])
    assert [row[f"G_gt_{i}{j}"] for row in rows for i in range(4) for j in range(4)] == pytest.approx(
        truth.float().flatten().tolist()
    )
    # a failed solve is scored at the identity: the truth's own offset
    assert own[10:, 0] == pytest.approx(truth[10:, :3, 3].norm(dim=-1).numpy(), rel=1e-6)
    assert np.allclose([[row["rte"], row["rre"], row["rre_geodesic"]] for row in rows], own, rtol=1e-5, atol=1e-4)
    success = (own[:, 0] < 2.0) & (own[:, 1] < 5.0) & solved.numpy()
    assert 0 < success.sum() < 10 and own[11, 0] < 2.0 and own[11, 1] < 5.0
    assert [row["success"] for row in rows] == success.tolist()
    summary = record.results["s"]
    assert summary["success_rate"] == pytest.approx(success.mean()) and summary["failure_rate"] == pytest.approx(2 / 12)
    for column, key in enumerate(("rte", "rre", "rre_geodesic")):
        assert summary[f"{key}_mean"] == pytest.approx(own[:, column].mean(), rel=1e-5)
        assert summary[f"{key}_std"] == pytest.approx(own[:, column].std(), rel=1e-4)
        assert summary[f"{key}_median"] == pytest.approx(np.sort(own[:, column])[5], rel=1e-5)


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
