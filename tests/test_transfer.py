"""Synthetic-to-real transfer: the KITTI-like sensors and clutter of the
generator, photometric augmentation, frame ranges and fine-tuning from
another run's weights, the domain statistics."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lightning.pytorch import LightningModule, Trainer, seed_everything
from torch import nn

from deepi2p.callbacks import InitWeights
from deepi2p.components import as_instance
from deepi2p.datasets import KittiOdometry, PhotometricAugmentation, SyntheticDataModule
from deepi2p.datasets.kitti import split_sequence
from deepi2p.datasets.kitti_io import DatasetError
from deepi2p.datasets.settings import Augmentation, Preprocessing
from deepi2p.synth import Density, SynthConfig, build_world, render_frame
from deepi2p.synth.camera import lidar_reflectance
from deepi2p.synth.scene import Material

SMALL = dict(width=320, height=96, beams=32, columns=512)


@pytest.fixture(scope="module")
def frames():
    """Frame 3 of one world with ideal sensors and with KITTI's, and clutter."""
    ideal = build_world(5, 0, 6, SynthConfig(**SMALL))
    real = build_world(5, 0, 6, SynthConfig(**SMALL, realism=True, density=Density(clutter=0.8)))
    return ideal, render_frame(ideal, 3), real, render_frame(real, 3)


def test_kitti_sensors_blow_out_the_sky_and_quantise_reflectance(frames):
    _, ideal, _, real = frames
    sky = ideal.pixel_ids == 0
    assert sky.mean() > 0.02
    # KITTI's sky clips to white; the ideal camera's never does.
    assert (real.image[sky].min(1) >= 250).mean() > 0.5
    assert (ideal.image[sky].min(1) >= 250).mean() == 0.0
    # The HDL-64E reads 0 below its floor and counts in hundredths.
    r = real.scan[:, 3]
    assert 0.05 < (r == 0).mean() < 0.5
    np.testing.assert_allclose(r * 100, np.round(r * 100), atol=1e-3)
    assert (ideal.scan[:, 3] == 0).mean() < 0.05
    # The solids keep their geometry: same ranges up to the new objects.
    assert (
        abs(np.median(np.linalg.norm(real.scan[:, :3], axis=1)) - np.median(np.linalg.norm(ideal.scan[:, :3], axis=1)))
        < 3.0
    )


def test_lidar_reflectance_is_monotone_with_a_floor():
    r = lidar_reflectance(np.linspace(0, 1, 101, dtype=np.float32))
    assert r[0] == 0 and r[5] == 0 and r[-1] == 1.0
    assert (np.diff(r) >= 0).all()


def test_clutter_stands_beside_the_drive_never_on_it(frames):
    ideal_world, _, world, real = frames
    scene = world.scene
    materials = scene.material
    assert (materials == Material.PERSON).any()
    assert len(scene.box_lo) > len(ideal_world.scene.box_lo)
    # No box the drive passes through: the vehicle's footprint (+-1 m, +-2.5 m
    # around the lidar) at every frame is clear of every solid box.
    path = world.T_world_velo[:, :3, 3]
    lo, hi = scene.box_lo, scene.box_hi
    for x, y, _ in path:
        inside = (
            (lo[:, 0] < x + 1.0) & (hi[:, 0] > x - 1.0) & (lo[:, 1] < y + 1.0) & (hi[:, 1] > y - 1.0) & (hi[:, 2] > 0.2)
        )
        assert not inside.any()
    # The lidar sees the clutter: some of the scan's points lie on pedestrians.
    assert (materials[real.point_ids] == Material.PERSON).any()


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


def test_a_sequence_name_selects_a_frame_range(tiny_world):
    assert split_sequence("00") == ("00", None)
    assert split_sequence("07:2-4") == ("07", (2, 4))
    for bad in ("00:4-2", "00:x-3", ":1-2", "00:3"):
        with pytest.raises(ValueError, match="NAME:FIRST-LAST"):
            split_sequence(bad)
    settings = dict(
        pairing="same_frame",
        cameras=[2],
        preprocessing=Preprocessing(
            num_points=256, image_size=(32, 64), image_scale=0.25, crop_top=0, num_nodes1=16, num_nodes2=8
        ),
        augmentation=Augmentation(translation_range=(1.0, 0.0, 1.0)),
    )
    part = KittiOdometry(tiny_world, ["00:1-3"], split="test", **settings)
    assert len(part) == 3 and [int(f) for f in part.sequences[0].frames] == [1, 2, 3]
    assert len(KittiOdometry(tiny_world, ["00"], split="test", **settings)) == 6
    with pytest.raises(DatasetError, match="no frames 40..50"):
        KittiOdometry(tiny_world, ["00:40-50"], split="test", **settings)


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


def test_domain_statistics_find_the_rings_of_a_scan(kitti_sample, tiny_world, tmp_path):
    spec = importlib.util.spec_from_file_location(
        "domain_stats", Path(__file__).parents[1] / "benchmarks" / "domain_stats.py"
    )
    stats = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stats)
    from deepi2p.datasets.kitti_io import read_velodyne

    real = read_velodyne(kitti_sample / "sequences" / "00" / "velodyne" / "000000.bin")
    # The HDL-64E has 64 lasers; the azimuth-jump count finds them (one more where a ring starts mid-sweep).
    assert 64 <= stats.rings(real).max() + 1 <= 66
    world = build_world(1, 0, 2, SynthConfig(beams=16, columns=256))
    assert 16 <= stats.rings(render_frame(world, 0).scan).max() + 1 <= 17
    s = stats.statistics(stats.frames(tiny_world, 2))
    assert len(s["points"]) == 2 and s["luma"].size > 0
    stats.figure({"a": s}, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000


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
