"""PhotometricAugmentation: training images changed, validation images not, the settings kept as plain values."""

from __future__ import annotations

import pytest
import torch
from lightning.pytorch import LightningModule, Trainer, seed_everything
from torch import nn

from deepi2p.datasets import PhotometricAugmentation, SyntheticDataModule
from deepi2p.upgrade import as_instance


def test_photometric_augmentation_changes_training_images_only(tiny_world):
    torch.manual_seed(0)
    augment = PhotometricAugmentation()
    image = torch.rand(4, 3, 32, 64) * 0.6 + 0.2
    out = augment(image)
    assert out.shape == image.shape and out.min() >= 0 and out.max() <= 1
    assert (out - image).abs().mean() > 0.01
    # Nothing drawn: the identity.
    none = PhotometricAugmentation(exposure=1.0, white_balance=0, vignetting=0, blur=0, noise=0, jpeg=0, cutout=0)
    torch.testing.assert_close(none(image), image)
    # The data module applies it in training, nowhere else, and keeps it as plain settings.
    dm = SyntheticDataModule(
        root=str(tiny_world), num_sequences=3, frames=6, num_workers=0, photometric=PhotometricAugmentation(noise=0.1)
    )
    assert dm.hparams["photometric"] == augment.config() | {"init_args": augment.settings | {"noise": 0.1}}
    assert as_instance(dm.hparams["photometric"], PhotometricAugmentation).settings == dm.photometric.settings

    # Lightning calls the hook with the trainer attached: training batches come
    # out changed, validation batches as they were.
    def first_images(photometric):
        seen = {}

        class Probe(LightningModule):
            def __init__(self) -> None:
                super().__init__()
                self.weight = nn.Parameter(torch.zeros(1))

            def training_step(self, batch, batch_idx):
                seen["train"] = batch["image"]
                return (self.weight - 1.0).pow(2).sum()

            def validation_step(self, batch, batch_idx):
                seen["val"] = batch["image"]

            def configure_optimizers(self):
                return torch.optim.SGD(self.parameters(), lr=0.1)

        seed_everything(0)
        data = SyntheticDataModule(
            root=str(tiny_world), num_sequences=3, frames=6, num_workers=0, batch_size=2, photometric=photometric
        )
        trainer = Trainer(
            max_steps=1,
            limit_val_batches=1,
            num_sanity_val_steps=0,
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            accelerator="cpu",
        )
        probe = Probe()
        trainer.fit(probe, datamodule=data)
        trainer.validate(probe, datamodule=data, verbose=False)
        return seen

    plain, again, augmented = first_images(None), first_images(None), first_images(PhotometricAugmentation(noise=0.1))
    torch.testing.assert_close(plain["train"], again["train"])  # so a difference below is the augmentation's
    torch.testing.assert_close(augmented["val"], plain["val"])
    assert (augmented["train"] - plain["train"]).abs().mean() > 0.02
    assert augmented["train"].min() >= 0 and augmented["train"].max() <= 1
    with pytest.raises(ValueError, match="cutout"):
        PhotometricAugmentation(cutout=1.5)
