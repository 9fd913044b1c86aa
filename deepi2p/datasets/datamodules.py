"""LightningDataModules: splits and loaders over the pair datasets.

Each constructor argument is a CLI option of ``deepi2p fit``
(``--data KittiDataModule --data.root DIR --data.pairing same_frame``).
Batches are the sample dicts of :mod:`deepi2p.datasets.sample` with a leading
batch dimension (``image (B, 3, H, W)``, ``points (B, N, 3)``, ...), batched by
the default collate.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

from lightning.pytorch import LightningDataModule
from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler
from torch.utils.data import DataLoader, Dataset

from .kitti import KittiOdometry, Pairing, sequence_names
from .oxford import Oxford
from .sample import OnError

log = logging.getLogger(__name__)

KITTI_TRAIN = ["00", "01", "02", "03", "04", "05", "06", "07", "08"]
KITTI_TEST = ["09", "10"]


class _PairDataModule(LightningDataModule):
    """Loaders shared by the KITTI and Oxford data modules: shuffled training
    batches, ordered validation / test batches."""

    def __init__(self, batch_size: int, num_workers: int) -> None:
        super().__init__()
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.datasets: dict[str, Dataset] = {}

    def _make(self, split: str) -> Dataset:
        raise NotImplementedError

    def setup(self, stage: str | None = None) -> None:
        splits = {"fit": ["train", "val"], "validate": ["val"], "test": ["test"], "predict": ["test"]}
        for split in splits.get(stage, ["train", "val", "test"]):
            if split not in self.datasets:
                self.datasets[split] = self._make(split)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        if split not in self.datasets:
            self.datasets[split] = self._make(split)
        dataset = self.datasets[split]
        sampler = None
        trainer = getattr(self, "trainer", None)
        if not shuffle and trainer is not None and trainer.world_size > 1:
            # Every pair once over the processes: Lightning's DistributedSampler
            # would repeat pairs to even out the shards and count them twice.
            sampler = UnrepeatedDistributedSampler(dataset, num_replicas=trainer.world_size, rank=trainer.global_rank, shuffle=False)
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            shuffle=shuffle,
            sampler=sampler,
            num_workers=self.num_workers,
            # A last batch of one would break batch norm in training.
            drop_last=shuffle and len(dataset) > self.batch_size,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)


class KittiDataModule(_PairDataModule):
    """KITTI Odometry for training and evaluation (paper, Sec. 6: sequences 00-08
    train, 09-10 test). Samples are :class:`~deepi2p.datasets.kitti.KittiOdometry`'s
    (``image (B, 3, 160, 512)``, ``points (B, 20480, 3)``, ...).

    Args:
        root: folder holding ``sequences/`` and ``poses/`` (the KITTI layout).
        pairing: ``nearby`` (the paper's, needs poses) or ``same_frame`` (CorrI2P's).
        train_sequences: sequences of the training split (folder names; a number
            is a two-digit name, so YAML's ``[00, 01]``, read as ``[0, 1]``, works).
        val_sequences: sequences of the validation split.
        test_sequences: sequences of the test split.
        cameras: colour cameras paired with the clouds (2 and / or 3).
        num_points: points per sample.
        max_translation: largest camera distance of a ``nearby`` pair (m).
        accumulation_offsets: neighbouring scans merged into each cloud, e.g. ``[-18, -12, -6, 6, 12, 18]``.
        voxel_size: voxel grid (m) for clouds of more than twice ``num_points``, 0 disables.
        max_range: range filter in the camera's ground plane (m).
        rotation_range: half-ranges of the augmentation's angles about camera x, y, z (rad).
        translation_range: half-ranges of its translation (m); ``None``: by pairing.
        num_nodes1: ``M1`` precomputed nodes, 0 disables.
        num_nodes2: ``M2`` precomputed nodes, 0 disables.
        cache_dir: folder for decoded images and clouds, ``None`` disables.
        seed: seed of the fixed validation / test draws.
        on_error: ``raise`` on a bad file, or ``skip`` it with a warning.
        batch_size: samples per batch.
        num_workers: loader processes (0: in the main process).
        image_size: ``(H, W)`` of the final crop (multiples of 32).
        crop_top: image rows dropped from the top before scaling.
        image_scale: resize factor after the row crop (0.5 in the paper).
        point_jitter: training noise std on points (m).
    """

    def __init__(
        self,
        root: str,
        pairing: Pairing = "nearby",
        train_sequences: list[str | int] = KITTI_TRAIN,
        val_sequences: list[str | int] = KITTI_TEST,
        test_sequences: list[str | int] = KITTI_TEST,
        cameras: list[int] = [2, 3],
        num_points: int = 20480,
        max_translation: float = 10.0,
        accumulation_offsets: list[int] = [],
        voxel_size: float = 0.0,
        max_range: float = 80.0,
        rotation_range: tuple[float, float, float] = (0.0, math.pi, 0.0),
        translation_range: tuple[float, float, float] | None = None,
        num_nodes1: int = 128,
        num_nodes2: int = 64,
        cache_dir: str | None = None,
        seed: int = 0,
        on_error: OnError = "raise",
        batch_size: int = 8,
        num_workers: int = 4,
        image_size: tuple[int, int] = (160, 512),
        crop_top: int = 50,
        image_scale: float = 0.5,
        point_jitter: float = 0.01,
    ) -> None:
        super().__init__(batch_size, num_workers)
        self.save_hyperparameters()
        self.root = root
        self.sequences = {
            "train": sequence_names(train_sequences), "val": sequence_names(val_sequences), "test": sequence_names(test_sequences),
        }  # fmt: skip
        self.options = dict(
            pairing=pairing,
            cameras=list(cameras),
            num_points=num_points,
            max_translation=max_translation,
            accumulation_offsets=list(accumulation_offsets),
            voxel_size=voxel_size,
            max_range=max_range,
            rotation_range=tuple(rotation_range),
            translation_range=None if translation_range is None else tuple(translation_range),
            num_nodes1=num_nodes1,
            num_nodes2=num_nodes2,
            cache_dir=cache_dir,
            seed=seed,
            on_error=on_error,
            image_size=tuple(image_size),
            crop_top=crop_top,
            image_scale=image_scale,
            point_jitter=point_jitter,
        )

    def _make(self, split: str) -> KittiOdometry:
        return KittiOdometry(self.root, self.sequences[split], split=split, **self.options)


class SyntheticDataModule(KittiDataModule):
    """The synthetic street world (``deepi2p synth``) read as KITTI: the demo's
    default data. The world is generated into ``root`` on first use when absent
    (one sequence per name ``00``, ``01``, ...), then read by
    :class:`KittiOdometry` like any real drive.

    Args:
        root: folder of the world, generated there when it has no ``sequences/``.
        num_sequences: sequences generated (``00`` .. ``num_sequences - 1``).
        frames: frames per generated sequence.
        world_seed: seed of the generated world.
        train_sequences: defaults to every generated sequence but the last two.
        val_sequences: defaults to the second-to-last generated sequence: the
            one that chooses configs, options and checkpoints.
        test_sequences: defaults to the last generated sequence, used for
            nothing but the reported numbers. Each sequence is its own street
            grid, so the three splits share no street. With fewer than three
            sequences, validation and test share the last one (a warning says so).
        cameras: camera 2 only by default: the world renders the left colour camera.
        num_workers: loader processes.
        kwargs: every other argument of :class:`KittiDataModule` (``pairing``,
            ``num_points``, ``image_size``, ...), by name.
    """

    def __init__(
        self,
        root: str = "data/synthetic",
        num_sequences: int = 2,
        frames: int = 100,
        world_seed: int = 0,
        train_sequences: list[str | int] | None = None,
        val_sequences: list[str | int] | None = None,
        test_sequences: list[str | int] | None = None,
        cameras: list[int] = [2],
        num_workers: int = 2,
        **kwargs,
    ) -> None:
        if num_sequences < 1:
            raise ValueError(f"num_sequences must be at least 1, not {num_sequences}")
        names = [f"{i:02d}" for i in range(num_sequences)]
        if num_sequences >= 3:
            train, val, test = names[:-2], names[-2:-1], names[-1:]
        else:
            train, val, test = names[:-1] or names, names[-1:], names[-1:]
        super().__init__(
            root,
            train_sequences=train_sequences if train_sequences is not None else train,
            val_sequences=val_sequences if val_sequences is not None else val,
            test_sequences=test_sequences if test_sequences is not None else test,
            cameras=cameras,
            num_workers=num_workers,
            **kwargs,
        )
        self.save_hyperparameters()
        if set(self.sequences["val"]) & set(self.sequences["test"]):
            log.warning("validation and test share sequences %s: a choice made on validation is then "
                        "made on the test split too", sorted(set(self.sequences["val"]) & set(self.sequences["test"])))
        self.num_sequences = num_sequences
        self.frames = frames
        self.world_seed = world_seed

    def prepare_data(self) -> None:
        root = Path(self.root)
        if (root / "sequences").is_dir():
            return
        from ..synth import generate

        log.info("generating the synthetic world (%d sequences of %d frames) in %s", self.num_sequences, self.frames, root)
        # Generate beside the target and rename, so no reader sees half a world;
        # an interrupted generation resumes from its complete frames.
        partial = root.with_name(f".{root.name}.partial")
        generate(
            partial, sequences=self.num_sequences, frames=self.frames, seed=self.world_seed,
            resume=partial.exists(), workers=min(4, os.cpu_count() or 1),
        )  # fmt: skip
        root.parent.mkdir(parents=True, exist_ok=True)
        os.replace(partial, root)

    def _make(self, split: str) -> KittiOdometry:
        self.prepare_data()
        return super()._make(split)


class OxfordDataModule(_PairDataModule):
    """Oxford RobotCar prepared by ``deepi2p prepare-oxford`` (paper, Sec. 6):
    ``train.txt`` traversals train, ``val.txt`` ones validate and test. Samples
    are :class:`~deepi2p.datasets.oxford.Oxford`'s (``image (B, 3, 384, 640)``, ...).

    Args:
        root: the prepared folder.
        train_traversals: overrides ``train.txt``.
        val_traversals: overrides ``val.txt`` for validation and test.
        num_points: points per sample.
        max_translation: largest camera distance of a pair (m).
        voxel_size: voxel grid (m) for clouds of more than twice ``num_points``.
        max_range: range filter in the camera's ground plane (m).
        rotation_range: half-ranges of the augmentation's angles about camera x, y, z (rad).
        translation_range: half-ranges of its translation along camera x, y, z (m).
        num_nodes1: ``M1`` precomputed nodes, 0 disables.
        num_nodes2: ``M2`` precomputed nodes, 0 disables.
        seed: seed of the fixed validation / test draws.
        on_error: ``raise`` on a bad file, or ``skip`` it with a warning.
        batch_size: samples per batch.
        num_workers: loader processes.
    """

    def __init__(
        self,
        root: str,
        train_traversals: list[str] | None = None,
        val_traversals: list[str] | None = None,
        num_points: int = 20480,
        max_translation: float = 10.0,
        voxel_size: float = 0.2,
        max_range: float = 50.0,
        rotation_range: tuple[float, float, float] = (0.0, math.pi, 0.0),
        translation_range: tuple[float, float, float] = (10.0, 0.0, 10.0),
        num_nodes1: int = 128,
        num_nodes2: int = 64,
        seed: int = 0,
        on_error: OnError = "raise",
        batch_size: int = 8,
        num_workers: int = 4,
    ) -> None:
        super().__init__(batch_size, num_workers)
        self.save_hyperparameters()
        self.root = root
        self.traversals = {"train": train_traversals, "val": val_traversals, "test": val_traversals}
        self.options = dict(
            num_points=num_points,
            max_translation=max_translation,
            voxel_size=voxel_size,
            max_range=max_range,
            rotation_range=tuple(rotation_range),
            translation_range=tuple(translation_range),
            num_nodes1=num_nodes1,
            num_nodes2=num_nodes2,
            seed=seed,
            on_error=on_error,
        )

    def _make(self, split: str) -> Oxford:
        return Oxford(self.root, split=split, traversals=self.traversals[split], **self.options)
