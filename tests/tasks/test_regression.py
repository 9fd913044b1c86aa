"""The Direct Regression baseline learns a fixed batch and logs its registration errors."""

from __future__ import annotations

import torch
from lightning.pytorch import Trainer, seed_everything

from deepi2p.callbacks import RegistrationRecorder
from deepi2p.models import ResNetEncoder, SONetEncoder
from deepi2p.tasks import DirectRegression
from tests.models.helpers import _loader, make_batch

torch.set_num_threads(2)


def test_direct_regression_learns_a_fixed_batch(tmp_path):
    seed_everything(0)
    batch = make_batch(B=4, N=256)
    model = DirectRegression(
        SONetEncoder(num_nodes=(16, 8), k=4, channels=(16, 32, 64)),
        ResNetEncoder("resnet18", channels=(32, 64, 64)),
        hidden=(64,),
    )
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        loss = model.loss(model(batch), batch["G_gt"])["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    trainer = Trainer(
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
        callbacks=[recorder := RegistrationRecorder()],
    )
    metrics = trainer.validate(model, _loader(batch), verbose=False)[0]
    assert {"val/regression/rte", "val/regression/rre", "val/regression/rre_geodesic", "val/regression/success"} <= set(
        metrics
    )
    assert recorder.records["val"].errors["regression"]["rte"].shape == (4,)
