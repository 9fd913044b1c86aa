"""DeepI2P checkpoints: a round trip, and a model built by the CLI rebuilt from its checkpoint alone."""

from __future__ import annotations

import torch
from lightning.pytorch import Trainer

from deepi2p.models import ClassifierLoss, NoFusion, PairContext
from deepi2p.tasks import DeepI2P, Schedule
from tests.models.helpers import IMAGE_SIZE, _loader, make_batch, tiny_model, tiny_parts

torch.set_num_threads(2)


def test_checkpoint_round_trip(tmp_path):
    batch = make_batch(N=256)
    model = tiny_model(fusion="none", loss=ClassifierLoss(frustum="ce"), schedule=Schedule(lr=5e-4), grid_context=8)
    trainer = Trainer(
        max_steps=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
    )
    trainer.fit(model, _loader(batch))
    path = tmp_path / "model.ckpt"
    trainer.save_checkpoint(path)
    # built in Python, the checkpoint holds no module (weights_only): the parts are given again
    parts = tiny_parts("none")
    loaded = DeepI2P.load_from_checkpoint(path, weights_only=True, **parts)
    assert isinstance(loaded.fusion, NoFusion) and loaded.schedule.lr == 5e-4 and loaded.loss.frustum == "ce"
    assert isinstance(loaded.grid_head.context, PairContext) and not isinstance(
        loaded.frustum_head.context, PairContext
    )
    model.eval(), loaded.eval()
    with torch.no_grad():
        a, b = model(batch), loaded(batch)
    assert torch.equal(a["frustum_logits"], b["frustum_logits"]) and torch.equal(a["grid_logits"], b["grid_logits"])


def test_a_cli_built_model_is_rebuilt_from_its_checkpoint_alone(tmp_path):
    # LightningCLI (`deepi2p fit`) saves its config as the hyperparameters: the
    # checkpoint alone rebuilds parts, solvers and options, and an image
    # encoder that started from pretrained weights does not read them again
    import torchvision
    from lightning.pytorch.cli import LightningCLI

    weights = tmp_path / "resnet18.pth"
    torch.save(torchvision.models.resnet18().state_dict(), weights)
    model_args = {
        "point_encoder": {
            "class_path": "deepi2p.models.SONetEncoder",
            "init_args": {"num_nodes": [32, 16], "k": 8, "channels": [16, 32, 64]},
        },
        "image_encoder": {
            "class_path": "deepi2p.models.ResNetEncoder",
            "init_args": {"arch": "resnet18", "weights_path": str(weights), "channels": [32, 64, 64]},
        },
        "fusion": {"class_path": "deepi2p.models.NoFusion"},
        "decoder": {
            "class_path": "deepi2p.models.Decoder",
            "init_args": {
                "point_channels": [16, 32, 64],
                "image_channels": [32, 64, 64],
                "channels": [64, 32, 32],
                "k_interp": 3,
            },
        },
        "image_size": list(IMAGE_SIZE),
        "solvers": [{"class_path": "deepi2p.solvers.GridPnPSolver", "init_args": {"iterations": 50}}],
        "grid_context": 8,
    }
    cli = LightningCLI(
        DeepI2P,
        run=False,
        save_config_callback=None,
        args={
            "model": model_args,
            "trainer": {
                "max_steps": 1,
                "logger": False,
                "enable_checkpointing": False,
                "enable_progress_bar": False,
                "accelerator": "cpu",
            },
        },
    )
    batch = make_batch(N=256)
    cli.trainer.fit(cli.model, _loader(batch))
    path = tmp_path / "model.ckpt"
    cli.trainer.save_checkpoint(path)
    weights.unlink()
    loaded = DeepI2P.load_from_checkpoint(path, weights_only=True)
    assert isinstance(loaded.fusion, NoFusion) and isinstance(loaded.grid_head.context, PairContext)
    assert [(s.name, s.iterations) for s in loaded.solvers] == [("GridPnPSolver", 50)]
    cli.model.eval(), loaded.eval()
    with torch.no_grad():
        assert torch.equal(cli.model(batch)["grid_logits"], loaded(batch)["grid_logits"])
