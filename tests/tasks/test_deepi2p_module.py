"""The DeepI2P LightningModule: outputs, swapped parts, training, validation and its solves, prediction, schedule."""

from __future__ import annotations

import pytest
import torch
from jsonargparse import ArgumentParser
from lightning.pytorch import Trainer, seed_everything

from deepi2p.callbacks import RegistrationRecorder
from deepi2p.models import AttentionFusion, Decoder, NoFusion, ResNetEncoder, SONetEncoder, frustum_loss, grid_loss
from deepi2p.solvers import PoseSolver, SolverResult
from deepi2p.tasks import DeepI2P, DirectRegression, Schedule, Solving
from tests.models.helpers import IMAGE_SIZE, _loader, make_batch, tiny_model, tiny_parts

torch.set_num_threads(2)


def test_model_outputs_and_width_checks():
    model = tiny_model().eval()
    out = model(make_batch(N=300))
    assert out["frustum_logits"].shape == (2, 2, 300)
    assert out["grid_logits"].shape == (2, (32 // 32) * (64 // 32), 300)
    parts = tiny_parts()
    parts["decoder"] = Decoder((16, 32, 128), (32, 64, 64))
    with pytest.raises(ValueError, match="Decoder: .point_channels, image_channels. are"):
        DeepI2P(**parts, image_size=IMAGE_SIZE)
    with pytest.raises(ValueError, match="AttentionFusion: .image_size, node_channels, global_channels. are"):
        DeepI2P(**tiny_parts(), image_size=(64, 64))
    # left out, the widths and the image size are the encoders' and the model's
    parts = tiny_parts() | {"fusion": AttentionFusion(hidden=8), "decoder": Decoder(channels=(64, 32, 32))}
    model = DeepI2P(**parts, image_size=IMAGE_SIZE)
    assert model.fusion.node_channels == model.point_encoder.out_channels[:2] and model.fusion.image_size == IMAGE_SIZE
    assert model.decoder.image_channels == model.image_encoder.out_channels
    assert model(make_batch(N=300))["frustum_logits"].shape == (2, 2, 300)


def test_a_cloud_only_model_gives_the_same_labels_whatever_the_image(capsys):
    torch.manual_seed(0)
    batch, other = make_batch(), make_batch(seed=1)
    moved = batch | {"image": other["image"]}
    blind = tiny_model().eval()
    blind.image_encoder.blank_input = True
    with torch.no_grad():
        torch.testing.assert_close(blind(moved)["frustum_logits"], blind(batch)["frustum_logits"])
        torch.testing.assert_close(blind(moved)["grid_logits"], blind(batch)["grid_logits"])
        # the same weights reading the images tell the two apart
        seeing = tiny_model().eval()
        seeing.load_state_dict(blind.state_dict())
        assert not torch.allclose(seeing(moved)["frustum_logits"], seeing(batch)["frustum_logits"])
        blank = batch | {"image": torch.zeros_like(batch["image"])}
        torch.testing.assert_close(seeing(blank)["frustum_logits"], blind(batch)["frustum_logits"])
    # configs/cloud_only.yaml sets it on the recipe's own encoder
    from tests.test_configs import print_config

    config = print_config(capsys, "synthetic_paper.yaml", "synthetic_winding.yaml", "cloud_only.yaml")
    encoder = config["model"]["init_args"]["image_encoder"]
    assert encoder["class_path"] == "deepi2p.models.ResNetEncoder"
    assert encoder["init_args"]["blank_input"] is True and encoder["init_args"]["arch"] == "resnet10"


def test_swapping_components_from_yaml():
    parser = ArgumentParser(exit_on_error=False)
    parser.add_class_arguments(DeepI2P, "model")
    config = parser.parse_string(
        """
model:
  image_size: [64, 128]
  point_encoder:
    class_path: SONetEncoder
    init_args: {num_nodes: [32, 16], k: 8, channels: [16, 32, 64]}
  image_encoder:
    class_path: ResNetEncoder
    init_args: {arch: resnet18, channels: [32, 64, 64]}
  fusion: NoFusion
  decoder:
    class_path: Decoder
    init_args: {point_channels: [16, 32, 64], image_channels: [32, 64, 64], channels: [64, 32, 32]}
"""
    )
    model = parser.instantiate(config).model
    assert isinstance(model.fusion, NoFusion)
    assert model.image_encoder.out_channels == (32, 64, 64)
    with pytest.raises(Exception, match="NoSuchFusion"):
        parser.parse_string("model:\n  fusion: NoSuchFusion\n")


def test_tiny_model_overfits_one_batch():
    seed_everything(0)
    batch = make_batch(B=2, N=1024)
    inside = batch["frustum_label"].float().mean()
    assert 0.1 < inside < 0.5
    model = tiny_model()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(30):
        out = model(batch)
        loss = model.loss.frustum_scale * frustum_loss(out["frustum_logits"], batch["frustum_label"]) + grid_loss(
            out["grid_logits"], batch["grid_label"]
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        prediction = model(batch)["frustum_logits"].argmax(1).bool()
    accuracy = (prediction == batch["frustum_label"]).float().mean()
    assert accuracy > 0.95, f"accuracy {accuracy:.3f}, base rate {1 - inside:.3f}"


class OracleSolver(PoseSolver):
    """Returns the true pose when given exactly the ground-truth labels."""

    def __init__(self, batch):
        self.batch = batch

    def __call__(self, points, labels, K, image_size):
        given = labels > 0.5 if labels.is_floating_point() else labels.bool()
        exact = (given == self.batch["frustum_label"]).all(1)
        eye = torch.eye(4).expand_as(self.batch["G_gt"])
        pose = torch.where(exact[:, None, None], self.batch["G_gt"], eye)
        return SolverResult(pose, torch.zeros(len(pose)), exact)


def ground_truth_forward(batch):
    """A network whose 'predictions' are the batch's ground-truth labels."""
    inside = batch["frustum_label"].float()
    return {
        "frustum_logits": torch.stack([1 - inside, inside], 1) * 8 - 4,
        "grid_logits": torch.zeros(len(inside), 2, inside.shape[1]),
    }


def test_validation_logs_classification_and_solver_metrics():
    batch = make_batch(B=2, N=256)
    solver = OracleSolver(batch)
    model = tiny_model(solvers=[solver])
    model.forward = ground_truth_forward
    recorder = RegistrationRecorder()
    trainer = Trainer(
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        accelerator="cpu",
        callbacks=[recorder],
    )
    metrics = trainer.validate(model, _loader(batch, 2), verbose=False)[0]
    for key in (
        "val/loss",
        "val/frustum_acc",
        "val/frustum_precision",
        "val/frustum_recall",
        "val/frustum_iou",
        "val/grid_acc",
    ):
        assert key in metrics
    assert metrics["val/OracleSolver/rte"] == pytest.approx(0.0, abs=1e-4)
    assert metrics["val/OracleSolver/success"] == 1.0
    # the pairs of the solved batches reach a recorder, anew each validation
    assert recorder.records["val"].errors["OracleSolver"]["rte"].shape == (4,)
    model = tiny_model(solvers=[solver], solving=Solving(max_batches=1))
    model.forward = ground_truth_forward
    trainer.validate(model, _loader(batch, 2), verbose=False)
    assert recorder.records["val"].errors["OracleSolver"]["rte"].shape == (2,)
    assert len(recorder.records["val"].rows()) == 2


def test_oracle_label_sources_reach_the_solvers():
    from deepi2p.solvers import OracleLabels

    batch = make_batch(B=2, N=256)
    model = tiny_model(solvers=[OracleSolver(batch)])
    out = {}  # the network's output is not read with a label source
    labels, results, _ = model.solve(batch, out, 0, labels=OracleLabels())
    assert results["OracleSolver"].success.all() and torch.equal(labels["frustum"], batch["frustum_label"].bool())
    # flipped oracle labels reach the solver: it no longer sees the exact labels
    _, results, _ = model.solve(batch, out, 0, labels=OracleLabels(flip_rate=0.2))
    assert not results["OracleSolver"].success.any()
    with pytest.raises(ValueError, match="flip_rate"):
        OracleLabels(flip_rate=1.5)


def test_predict_step():
    batch = make_batch(N=200)
    out = tiny_model().eval().predict_step(batch, 0)
    assert out["frustum_prob"].shape == (2, 200) and ((out["frustum_prob"] >= 0) & (out["frustum_prob"] <= 1)).all()
    assert ((out["grid_pred"] == -1) == (out["frustum_prob"] <= 0.5)).all()
    assert out["grid_pred"].max() < 2


def test_learning_rate_schedule():
    model = tiny_model(schedule=Schedule(lr=1e-3, step_epochs=2, min_lr=2e-4))
    config = model.configure_optimizers()
    scheduler = config["lr_scheduler"]["scheduler"]
    rates = []
    for _ in range(8):
        rates.append(scheduler.get_last_lr()[0])
        scheduler.optimizer.step()
        scheduler.step()
    assert rates == pytest.approx([1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4, 2e-4, 2e-4])


def test_every_registration_model_solves_the_batches_the_base_rule_names():
    from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver
    from deepi2p.tasks import DirectRegression, MatchNet2D3D

    model = tiny_model(solvers=[InverseProjectionSolver(), GridPnPSolver()], solving=Solving(2, 1))
    # epoch 0 of every 2nd: no validation solve; every test batch is solved
    assert not model.should_solve("val", 0) and model.should_solve("test", 5)
    model.solving = Solving(1, 1)
    assert model.should_solve("val", 0) and not model.should_solve("val", 1)
    assert not tiny_model(solvers=[]).should_solve("test", 0)  # nothing to solve with
    matchnet = MatchNet2D3D(solving={"max_batches": 2})  # as a config gives it
    assert matchnet.should_solve("val", 1) and not matchnet.should_solve("val", 2)
    parts = tiny_parts()
    assert DirectRegression(parts["point_encoder"], parts["image_encoder"]).should_solve("val", 100)
    with pytest.raises(ValueError, match="unique"):
        tiny_model(solvers=[GridPnPSolver(), GridPnPSolver()])


@pytest.mark.slow
def test_fit_learns_the_frustum_through_the_modules_own_step_and_optimiser(tiny_world, tmp_path, one_thread):
    # Trainer.fit of the real DeepI2P (the demo's parts, narrower): its
    # training_step, loss weights and configure_optimizers lower the loss
    # on the training frames and lift frustum accuracy well above labelling
    # every point outside. A step that returns loss * 0 fails here. One
    # thread, a rate of 2e-3 and margins that hold on AVX-512 and AVX2 CPUs
    # (60 steps at 3e-3 with two threads on an AVX2 CPU end on a loss spike,
    # the validation loss above its start).
    from deepi2p.datasets import Augmentation, Preprocessing, SyntheticDataModule

    seed_everything(0)
    settings = dict(
        pairing="same_frame",
        batch_size=3,
        num_workers=0,
        preprocessing=Preprocessing(
            num_points=1024, num_nodes1=32, num_nodes2=16, image_size=(64, 256), image_scale=0.25
        ),
        augmentation=Augmentation(rotation_range=(0.0, 0.3, 0.0), translation_range=(1.0, 0.0, 1.0)),
    )
    # trained on sequence 00 and scored on it: fit takes its own splits (no two share a place)
    train = SyntheticDataModule(str(tiny_world), num_sequences=3, **settings)
    data = SyntheticDataModule(str(tiny_world), num_sequences=3, val_sequences=["00"], **settings)
    model = DeepI2P(
        SONetEncoder(num_nodes=(32, 16), channels=(16, 32, 64)),
        ResNetEncoder("resnet10", channels=(32, 64, 64)),
        AttentionFusion((64, 256), node_channels=(16, 32), global_channels=64, hidden=32),
        Decoder(point_channels=(16, 32, 64), image_channels=(32, 64, 64), channels=(64, 32, 32)),
        image_size=(64, 256),
        schedule=Schedule(lr=2e-3),
    )
    quiet = dict(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    before = Trainer(**quiet).validate(model, datamodule=data, verbose=False)[0]
    Trainer(max_steps=60, limit_val_batches=0, **quiet).fit(model, datamodule=train)
    after = Trainer(**quiet).validate(model, datamodule=data, verbose=False)[0]
    data.setup("validate")
    inside = torch.cat([b["frustum_label"].float() for b in data.val_dataloader()]).mean().item()
    # measured: 0.51-0.53 x the start, accuracy 94.4-95.9%, IoU 0.57-0.64
    assert after["val/loss"] < 0.7 * before["val/loss"], (before, after)
    assert after["val/frustum_acc"] > (1 - inside) + 0.25 * inside, (
        after,
        inside,
    )  # a quarter of the inside points won back
    assert after["val/frustum_iou"] > 0.3


def test_a_model_scored_with_other_solvers_logs_theirs():
    from deepi2p.solvers import GridPnPSolver, InverseProjectionSolver

    # bench_paper_protocol scores one checkpoint with Table 1's solvers; register with the one it is given
    model = tiny_model(solvers=[InverseProjectionSolver(num_inits=2)])
    model.replace_solvers([GridPnPSolver(), InverseProjectionSolver(dof="3d", num_inits=2)])
    quiet = dict(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    logged = Trainer(**quiet).test(model, _loader(make_batch(N=256)), verbose=False)[0]
    assert {key for key in logged if key.endswith("/success")} == {
        "test/success",
        "test/GridPnPSolver/success",
        "test/InverseProjection3D/success",
    }
    with pytest.raises(ValueError, match="unique"):
        model.replace_solvers([GridPnPSolver(), GridPnPSolver()])
    parts = tiny_parts("none")
    with pytest.raises(TypeError, match="takes no solvers"):
        DirectRegression(parts["point_encoder"], parts["image_encoder"]).replace_solvers([])
