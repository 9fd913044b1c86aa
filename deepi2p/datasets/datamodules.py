"""LightningDataModules: splits and loaders over the pair datasets.

Each constructor argument is a CLI option of ``deepi2p fit``
(``--data KittiDataModule --data.root DIR --data.pairing same_frame``).
Batches are the sample dicts of :mod:`deepi2p.datasets.sample` with a leading
batch dimension (``image (B, 3, H, W)``, ``points (B, N, 3)``, ...), batched by
the default collate.
"""

from __future__ import annotations

import importlib
import inspect
import itertools
import logging
import os
import warnings
from collections import Counter
from collections.abc import Mapping
from pathlib import Path

import torch
from lightning.pytorch import LightningDataModule
from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler
from torch.utils.data import ConcatDataset, DataLoader, Dataset, WeightedRandomSampler

from ..errors import DatasetError, SettingError
from ..upgrade import as_instance
from .kitti import KittiOdometry, overlapping_sequences, sequence_names, split_sequence
from .kitti_raw import KittiRaw
from .oxford import Oxford, read_traversal_list
from .photometric import PhotometricAugmentation
from .sample import OnError
from .settings import (
    OXFORD_AUGMENTATION,
    OXFORD_PREPROCESSING,
    Augmentation,
    Preprocessing,
    as_dict,
)

log = logging.getLogger(__name__)

# The paper trains on 00-08 and tests on 09-10; 08 (4071 frames, a sixth of
# the training frames) is held back here to validate and choose checkpoints,
# so that nothing is chosen on the test sequences.
KITTI_TRAIN = ["00", "01", "02", "03", "04", "05", "06", "07"]
KITTI_VAL = ["08"]
KITTI_TEST = ["09", "10"]
SPLITS = ("train", "val", "test")


# what KittiDataModule gives its datasets itself (the split, its sequences, its draws)
_SET_BY_THE_MODULE = ("root", "sequences", "split", "draws")
_DATASET_DEFAULTS = {
    name: parameter.default
    for name, parameter in inspect.signature(KittiOdometry).parameters.items()
    if name not in _SET_BY_THE_MODULE
}


class _PairDataModule(LightningDataModule):
    """Loaders shared by the KITTI and Oxford data modules: shuffled training
    batches, ordered validation / test batches."""

    def __init__(self, batch_size: int, num_workers: int, photometric: PhotometricAugmentation | None = None) -> None:
        super().__init__()
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.datasets: dict[str, Dataset] = {}
        self.photometric = None if photometric is None else as_instance(photometric, PhotometricAugmentation)

    def on_after_batch_transfer(self, batch: dict, dataloader_idx: int) -> dict:
        """The photometric augmentation of training images, on the batch's device."""
        if self.photometric is not None and self.trainer is not None and self.trainer.training:
            batch["image"] = self.photometric(batch["image"])
        return batch

    def _save_settings(self) -> None:
        """Lightning's ``save_hyperparameters`` of the caller's arguments, the
        data settings as plain mappings: a checkpoint keeps them without
        pickling a class (``deepi2p register`` reads them back)."""
        self.save_hyperparameters(frame=inspect.currentframe().f_back)
        for name in ("preprocessing", "augmentation"):
            value = self.hparams.get(name)
            if isinstance(value, (Preprocessing, Augmentation)):
                self.hparams[name] = self._hparams_initial[name] = as_dict(value)
        if isinstance(self.hparams.get("photometric"), PhotometricAugmentation):
            self.hparams["photometric"] = self._hparams_initial["photometric"] = self.hparams["photometric"].config()

    # sequence (or traversal) -> place, for those that show the place of another; see `place`
    place_map: dict[str, str] = {}

    def _make(self, split: str) -> Dataset:
        raise NotImplementedError

    def split_names(self, split: str) -> list[str]:
        """The sequences (or traversals) of ``split``, by name (a KITTI name
        may select frames: ``"00:4-7"``); empty for a split of none."""
        raise NotImplementedError

    def place(self, name: str) -> str:
        """The place a split's sequence (or traversal) shows: its folder's
        own, unless :attr:`place_map` declares it the place of another."""
        folder = split_sequence(name)[0]
        return self.place_map.get(folder, folder)

    def places(self, split: str) -> list[str]:
        """The places of ``split`` as ``<root folder>/<place>``: what a
        checkpoint's training split and a scored split are compared by
        (:func:`training_places`)."""
        return sorted({f"{Path(self.root).resolve().name}/{self.place(name)}" for name in self.split_names(split)})

    def split_overlaps(self) -> list[str]:
        """What the train / val / test splits share, one phrase per pair of
        splits that share a frame or a place: empty when all three are apart."""
        names = {split: self.split_names(split) for split in SPLITS}
        found = []
        for a, b in itertools.combinations(SPLITS, 2):
            frames = overlapping_sequences(names[a], names[b])
            places = sorted({self.place(n) for n in names[a]} & {self.place(n) for n in names[b]})
            if frames:
                found.append(f"{a} and {b} share frames of {', '.join(frames)}")
            elif places:
                found.append(f"{a} and {b} share the place of {', '.join(places)}")
        return found

    def check_splits(self, stage: str | None) -> None:
        """Training, validation and test must not share a frame or a place: a
        checkpoint chosen on a place it trained on, or a test of a place it
        trained or was chosen on, reports a number for places it has seen. An
        error when fitting, a warning otherwise (scoring a checkpoint on any
        folder stays allowed)."""
        shared = self.split_overlaps()
        if not shared:
            return
        message = (
            f"{self.root}: the {'; the '.join(shared)}; keep training, validation and test on "
            "places of their own (a data module's `places` declares sequences that show one place)"
        )
        if stage == "fit":
            raise DatasetError(message)
        warnings.warn(message, stacklevel=2)

    def setup(self, stage: str | None = None) -> None:
        self.check_splits(stage)
        splits = {"fit": ["train", "val"], "validate": ["val"], "test": ["test"], "predict": ["test"]}
        for split in splits.get(stage, ["train", "val", "test"]):
            if split not in self.datasets and self.split_names(split):
                self.datasets[split] = self._make(split)

    def split_dataset(self, split: str) -> Dataset:
        """The dataset of ``split``, made on first use."""
        if split not in self.datasets:
            self.datasets[split] = self._make(split)
        return self.datasets[split]

    def _loader(self, split: str, shuffle: bool) -> DataLoader | list:
        if not self.split_names(split):
            if split == "train":
                raise DatasetError(f"{self.root}: no training sequences given")
            return []  # a split of none: Lightning runs no loop over it
        dataset = self.split_dataset(split)
        sampler = None
        trainer = getattr(self, "trainer", None)
        if not shuffle and trainer is not None and trainer.world_size > 1:
            # Every pair once over the processes: Lightning's DistributedSampler
            # would repeat pairs to even out the shards and count them twice.
            sampler = UnrepeatedDistributedSampler(
                dataset, num_replicas=trainer.world_size, rank=trainer.global_rank, shuffle=False
            )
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
    train, 09-10 test; here 00-07 train and 08 validates, see ``KITTI_VAL``).
    Samples are :class:`~deepi2p.datasets.kitti.KittiOdometry`'s (``image (B, 3, 160, 512)``,
    ``points (B, 20480, 3)``, ...).

    Args:
        root: folder holding ``sequences/`` and ``poses/`` (the KITTI layout).
        train_sequences: sequences of the training split (folder names; a number
            is a two-digit name, so YAML's ``[00, 01]``, read as ``[0, 1]``, works;
            ``"00:0-3"`` is frames 0 to 3 of 00: fine-tuning on a few frames).
        val_sequences: sequences of the validation split.
        test_sequences: sequences of the test split.
        batch_size: samples per batch.
        num_workers: loader processes (0: in the main process).
        eval_draws: the validation and test splits list every pair this many
            times, each with its own fixed perturbation (``KittiOdometry``'s
            ``draws``): e.g. 4 for the 8 frames of the shared real sample.
        photometric: exposure, white balance, blur, noise, JPEG and cut-out of
            training images (:class:`PhotometricAugmentation`), ``None``: none.
        places: sequences that show the place of another, by folder name
            (``{"06": "01"}``: 06 is where 01 is); every other sequence is a
            place of its own. No two splits may share a place.
        dataset: every split's :class:`~deepi2p.datasets.kitti.KittiOdometry`
            settings, by name, with its defaults: ``pairing`` (``nearby``, the
            paper's, or ``same_frame``), ``cameras``, ``max_translation``,
            ``max_frame_gap``, ``preprocessing`` (KITTI's: 160 x 512 from rows
            50 on at scale 0.5, 20480 points within 80 m), ``augmentation``
            (yaw +-pi, the translation by pairing), ``cache_dir``, ``seed``,
            ``on_error``, ``depth``, ``accumulation_offsets``, ``context_offsets``.
    """

    # the class its other settings are passed on to (and documented in)
    settings_of = KittiOdometry

    def __init__(
        self,
        root: str,
        train_sequences: list[str | int] = KITTI_TRAIN,
        val_sequences: list[str | int] = KITTI_VAL,
        test_sequences: list[str | int] = KITTI_TEST,
        batch_size: int = 8,
        num_workers: int = 4,
        eval_draws: int = 1,
        photometric: PhotometricAugmentation | None = None,
        places: dict[str, str] | None = None,
        **dataset,
    ) -> None:
        super().__init__(batch_size, num_workers, photometric)
        self._save_settings()
        self.root = root
        self.eval_draws = eval_draws
        self.place_map = (
            dict(zip(sequence_names(list(places)), sequence_names(list(places.values())))) if places else {}
        )
        self.sequences = {
            "train": sequence_names(train_sequences),
            "val": sequence_names(val_sequences),
            "test": sequence_names(test_sequences),
        }
        for name in dataset:
            if name in _SET_BY_THE_MODULE or name not in _DATASET_DEFAULTS:
                raise SettingError(
                    f"{type(self).__name__}: unknown setting {name!r} (KittiOdometry's settings: "
                    f"{', '.join(_DATASET_DEFAULTS)})"
                )
        self.dataset = dataset

    @property
    def options(self) -> dict:
        """The datasets' settings in effect: the given ones over KittiOdometry's defaults."""
        return {**_DATASET_DEFAULTS, **self.dataset}

    def split_names(self, split: str) -> list[str]:
        return self.sequences[split]

    def _make(self, split: str) -> KittiOdometry:
        draws = 1 if split == "train" else self.eval_draws
        return KittiOdometry(self.root, self.sequences[split], split=split, draws=draws, **self.dataset)


class KittiRawDataModule(KittiDataModule):
    """KITTI raw drives read in place (:class:`~deepi2p.datasets.kitti_raw.KittiRaw`):
    each split is a list of drive names, e.g. ``["2011_09_26_drive_0009_sync"]``
    (``"2011_09_26_drive_0009_sync:0-20"``: frames 0 to 20 of it). Samples and
    every other argument are :class:`KittiDataModule`'s; ``configs/kitti_raw.yaml``
    names the drives of each split.

    Args:
        root: the folder of the date folders (``ROOT/2011_09_26/2011_09_26_drive_0009_sync/``).
        train_sequences: drives of the training split.
        val_sequences: drives of the validation split.
        test_sequences: drives of the test split.
        kwargs: every other argument of :class:`KittiDataModule` (``pairing``,
            ``cameras``, ``preprocessing``, ...), by name.
    """

    def __init__(
        self, root: str, train_sequences: list[str], val_sequences: list[str], test_sequences: list[str], **kwargs
    ) -> None:
        super().__init__(root, train_sequences, val_sequences, test_sequences, **kwargs)
        self._save_settings()

    def _make(self, split: str) -> KittiRaw:
        draws = 1 if split == "train" else self.eval_draws
        return KittiRaw(self.root, self.sequences[split], split=split, draws=draws, **self.dataset)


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
            sequences, the last one's first half of frames validates and its
            second half tests: one street, which evaluation allows and
            ``fit`` refuses.
        cameras: camera 2 (left) by default; ``[2, 3]`` also renders and pairs
            the right colour camera (``deepi2p synth --cameras 2 3``).
        realism: generate the world with KITTI's camera and lidar response
            (``deepi2p synth --realism``).
        clutter_density: sidewalk clutter and standing traffic of a generated
            world (``deepi2p synth --clutter-density``).
        layout: the streets of a generated world: ``grid`` (the demo's Manhattan
            grid) or ``winding`` (one street of gentle arcs of every heading,
            driven in either lane: its cloud does not tell which way along the
            street the camera looks; ``deepi2p synth --layout``).
        num_workers: loader processes.
        kwargs: every other argument of :class:`KittiDataModule` (``pairing``,
            ``preprocessing``, ``augmentation``, ...), by name.
    """

    def __init__(
        self,
        root: str = "data/synthetic",
        num_sequences: int = 3,
        frames: int = 100,
        world_seed: int = 0,
        train_sequences: list[str | int] | None = None,
        val_sequences: list[str | int] | None = None,
        test_sequences: list[str | int] | None = None,
        cameras: list[int] = [2],
        realism: bool = False,
        clutter_density: float = 0.0,
        layout: str = "grid",
        num_workers: int = 2,
        **kwargs,
    ) -> None:
        from ..synth.render import LAYOUTS

        if layout not in LAYOUTS:
            raise SettingError(f"layout must be one of {', '.join(LAYOUTS)}, not {layout!r}", self)
        if num_sequences < 1:
            raise SettingError(f"num_sequences must be at least 1, not {num_sequences}", self)
        names = [f"{i:02d}" for i in range(num_sequences)]
        if num_sequences >= 3:
            train, val, test = names[:-2], names[-2:-1], names[-1:]
        else:
            # the last sequence's first half validates and its second half tests
            half, last = frames // 2, names[-1]
            train, val, test = names[:-1] or names, [f"{last}:0-{max(half - 1, 0)}"], [f"{last}:{half}-{frames - 1}"]
        super().__init__(
            root,
            train_sequences=train_sequences if train_sequences is not None else train,
            val_sequences=val_sequences if val_sequences is not None else val,
            test_sequences=test_sequences if test_sequences is not None else test,
            cameras=cameras,
            num_workers=num_workers,
            **kwargs,
        )
        self._save_settings()
        self.num_sequences = num_sequences
        self.frames = frames
        self.world_seed = world_seed
        self.realism = realism
        self.clutter_density = clutter_density
        self.layout = layout

    def prepare_data(self) -> None:
        from ..synth import Density, SynthConfig, generate
        from ..synth.writer import has_depth, rendered_cameras, sensor_settings

        root = Path(self.root)
        depth, cameras = self.options["depth"], tuple(sorted(set(self.options["cameras"]) | {2}))
        regenerate = (
            f"`deepi2p synth --out {root} --overwrite{' --depth' if depth else ''} --cameras "
            f"{' '.join(map(str, cameras))} --sequences {self.num_sequences} --frames {self.frames} "
            f"--seed {self.world_seed} --layout {self.layout}` (the scans and camera 2's images come out the same)"
        )
        if (root / "sequences").is_dir():
            found = sensor_settings(root)
            wanted = (self.realism, self.clutter_density, self.layout)
            if found is not None and found != wanted:
                raise DatasetError(
                    f"{root}: this synthetic world was generated with realism={found[0]}, clutter_density={found[1]}, "
                    f"layout={found[2]}, not the configured realism={wanted[0]}, clutter_density={wanted[1]}, "
                    f"layout={wanted[2]}; point root at another folder (it is generated there), or delete this one"
                )
            if depth and not has_depth(root):
                raise DatasetError(
                    f"{root}: this synthetic world has no depth maps, which depth=true needs; "
                    f"regenerate it with {regenerate}, or delete it"
                )
            missing = sorted(set(cameras) - set(rendered_cameras(root)))
            if missing:
                raise DatasetError(
                    f"{root}: this synthetic world has no images of camera {missing[0]}, which cameras "
                    f"{list(self.options['cameras'])} needs; regenerate it with {regenerate}, or delete it"
                )
            return

        log.info(
            "generating the synthetic world (%d sequences of %d frames) in %s", self.num_sequences, self.frames, root
        )
        # Generate beside the target and rename, so no reader sees half a world;
        # an interrupted generation resumes from its complete frames.
        partial = root.with_name(f".{root.name}.partial")
        generate(
            partial,
            sequences=self.num_sequences,
            frames=self.frames,
            seed=self.world_seed,
            resume=partial.exists(),
            workers=min(4, os.cpu_count() or 1),
            depth=depth,
            cameras=cameras,
            config=SynthConfig(realism=self.realism, density=Density(clutter=self.clutter_density), layout=self.layout),
        )
        root.parent.mkdir(parents=True, exist_ok=True)
        os.replace(partial, root)

    def _make(self, split: str) -> KittiOdometry:
        self.prepare_data()
        return super()._make(split)


class OxfordDataModule(_PairDataModule):
    """Oxford RobotCar prepared by ``deepi2p prepare-oxford`` (paper, Sec. 6):
    ``train.txt`` traversals train, ``val.txt`` ones validate, ``test.txt`` ones test. Samples
    are :class:`~deepi2p.datasets.oxford.Oxford`'s (``image (B, 3, 384, 640)``, ...).

    Args:
        root: the prepared folder.
        train_traversals: overrides ``train.txt``.
        val_traversals: overrides ``val.txt``.
        test_traversals: overrides ``test.txt``.
        max_translation: largest camera distance of a pair (m).
        preprocessing: crop and scale, range, voxel grid, points, nodes (:class:`Preprocessing`;
            Oxford's by default: 384 x 640 from the frame less its bottom 160 rows at scale 0.5,
            20480 points within 50 m on a 0.2 m voxel grid).
        augmentation: ``G_r``'s ranges and the training noise (:class:`Augmentation`; yaw +-pi, +-10 m).
        seed: seed of the fixed validation / test draws.
        on_error: ``raise`` on a bad file, or ``skip`` it with a warning.
        batch_size: samples per batch.
        num_workers: loader processes.
        photometric: photometric augmentation of training images
            (:class:`PhotometricAugmentation`), ``None``: none.
    """

    def __init__(
        self,
        root: str,
        train_traversals: list[str] | None = None,
        val_traversals: list[str] | None = None,
        test_traversals: list[str] | None = None,
        max_translation: float = 10.0,
        preprocessing: Preprocessing = OXFORD_PREPROCESSING,
        augmentation: Augmentation = OXFORD_AUGMENTATION,
        seed: int = 0,
        on_error: OnError = "raise",
        batch_size: int = 8,
        num_workers: int = 4,
        photometric: PhotometricAugmentation | None = None,
    ) -> None:
        super().__init__(batch_size, num_workers, photometric)
        self._save_settings()
        self.root = root
        self.traversals = {"train": train_traversals, "val": val_traversals, "test": test_traversals}
        self.options = dict(
            max_translation=max_translation,
            preprocessing=as_instance(preprocessing, Preprocessing),
            augmentation=as_instance(augmentation, Augmentation),
            seed=seed,
            on_error=on_error,
        )

    def split_names(self, split: str) -> list[str]:
        given = self.traversals[split]
        path = Path(self.root) / f"{split}.txt"
        return given if given is not None else read_traversal_list(path) if path.is_file() else []

    def _make(self, split: str) -> Oxford:
        return Oxford(self.root, split=split, traversals=self.traversals[split], **self.options)


class MixedDataModule(_PairDataModule):
    """Training batches drawn from several data modules at once: the
    synthetic world and real frames in one training (``configs/mixed_real.yaml``).
    Each part keeps its own root, splits, preprocessing and perturbation
    (their sizes must agree: one batch holds them all); the training draws
    go to the parts by ``shares`` and, within a part, to every training frame
    alike (``weigh: frame``) or to every place alike (``weigh: place``: a
    place of 51 frames is drawn as often as a place of one), with
    replacement: a frame drawn twice gets two perturbations. Validation and
    test are every part's validation / test split, one part after another.

    Args:
        parts: the data modules (:class:`KittiDataModule`, :class:`KittiRawDataModule`,
            :class:`SyntheticDataModule`, ...), or their ``{"class_path", "init_args"}``
            mappings. Their own ``batch_size``, ``num_workers`` and ``photometric`` are not used.
        shares: the share of the training draws of each part (normalised);
            ``None``: in proportion to their training frames.
        weigh: ``frame`` or ``place``, how a part's draws spread over its training frames.
        epoch_size: training samples drawn per epoch; ``None``: as many as the
            parts have training frames.
        batch_size: samples per batch.
        num_workers: loader processes.
        photometric: the photometric augmentation of every training image.
    """

    def __init__(
        self,
        parts: list[LightningDataModule],
        shares: list[float] | None = None,
        weigh: str = "frame",
        epoch_size: int | None = None,
        batch_size: int = 8,
        num_workers: int = 1,
        photometric: PhotometricAugmentation | None = None,
    ) -> None:
        super().__init__(batch_size, num_workers, photometric)
        self.parts = [as_instance(part, _PairDataModule) for part in parts]
        if not self.parts:
            raise SettingError("parts: give at least one data module", self)
        if shares is not None and (len(shares) != len(self.parts) or min(shares) < 0 or sum(shares) <= 0):
            raise SettingError(
                f"shares: one non-negative share per part ({len(self.parts)}), not all 0; got {shares}", self
            )
        if weigh not in ("frame", "place"):
            raise SettingError(f"weigh must be 'frame' or 'place', not {weigh!r}", self)
        if epoch_size is not None and epoch_size < 1:
            raise SettingError(f"epoch_size must be at least 1, not {epoch_size}", self)
        self.save_hyperparameters()
        # plain mappings: a checkpoint keeps them without pickling a data module. Parts
        # that a config gave are kept as it gave them: LightningCLI gives every data
        # module it builds the hyperparameters of the config's whole `data`, so a part
        # built there holds this module's settings, not its own.
        if not all(isinstance(part, Mapping) for part in self.hparams["parts"]):
            self.hparams["parts"] = self._hparams_initial["parts"] = [_settings(part) for part in self.parts]
        if self.photometric is not None:
            self.hparams["photometric"] = self._hparams_initial["photometric"] = self.photometric.config()
        self.shares, self.weigh, self.epoch_size = shares, weigh, epoch_size
        self.root = ", ".join(str(getattr(part, "root", "")) for part in self.parts)

    @property
    def options(self) -> dict:
        """The first part's dataset settings (what its pairs' perturbation is)."""
        return getattr(self.parts[0], "options", {})

    def prepare_data(self) -> None:
        for part in self.parts:
            part.prepare_data()

    def setup(self, stage: str | None = None) -> None:
        self.check_splits(stage)
        for part in self.parts:
            part.setup(stage)

    def split_names(self, split: str) -> list[str]:
        return [name for part in self.parts for name in part.split_names(split)]

    def places(self, split: str) -> list[str]:
        return sorted({place for part in self.parts for place in part.places(split)})

    def split_overlaps(self) -> list[str]:
        found = []
        for a, b in itertools.combinations(SPLITS, 2):
            shared = sorted(set(self.places(a)) & set(self.places(b)))
            if shared:
                found.append(f"{a} and {b} share the place of {', '.join(shared)}")
        return found

    def _weights(self, parts: list[tuple[int, Dataset]]) -> torch.Tensor:
        """One draw weight per training sample of the parts ``(index, dataset)``, concatenated."""
        shares = [len(dataset) if self.shares is None else self.shares[i] for i, dataset in parts]
        weights = []
        for (i, dataset), share in zip(parts, shares):
            if self.weigh == "place":
                places = [self.parts[i].place(dataset.sequences[item[0]].name) for item in dataset.items]
                counts = Counter(places)
                frame = torch.tensor([1.0 / (counts[place] * len(counts)) for place in places])
            else:
                frame = torch.full((len(dataset),), 1.0 / len(dataset))
            weights.append(share / sum(shares) * frame)
        return torch.cat(weights)

    def _loader(self, split: str, shuffle: bool) -> DataLoader | list:
        parts = [(i, part.split_dataset(split)) for i, part in enumerate(self.parts) if part.split_names(split)]
        if not parts:
            if split == "train":
                raise DatasetError(f"{self.root}: no part has training sequences")
            return []
        dataset = ConcatDataset([dataset for _, dataset in parts])
        sampler = None
        if shuffle:
            sampler = WeightedRandomSampler(self._weights(parts), self.epoch_size or len(dataset), replacement=True)
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            drop_last=shuffle and len(dataset) > self.batch_size,
            persistent_workers=self.num_workers > 0,
        )


def _settings(module: LightningDataModule) -> dict:
    """A data module as the ``{"class_path", "init_args"}`` mapping that rebuilds it (its saved settings)."""
    init_args = {key: value for key, value in module.hparams.items() if not key.startswith("_")}
    return {"class_path": f"{type(module).__module__}.{type(module).__qualname__}", "init_args": init_args}


def training_places(checkpoint: dict) -> list[str] | None:
    """The places a ``deepi2p fit`` checkpoint's last training split covered
    (:meth:`_PairDataModule.places` of the data module its settings rebuild),
    or None when the checkpoint records no data module that today's classes
    rebuild. Weights it started from (``InitWeights``) trained elsewhere too,
    which this does not follow."""
    settings = checkpoint.get("datamodule_hyper_parameters") or {}
    module_name, _, class_name = str(settings.get("_class_path", "")).rpartition(".")
    try:
        data_class = getattr(importlib.import_module(module_name), class_name)
        module = data_class(**{key: value for key, value in settings.items() if not key.startswith("_")})
    except (ImportError, AttributeError, TypeError, ValueError):
        return None  # not recorded, or settings no class of today takes: the places are unknown, not none
    return module.places("train")
