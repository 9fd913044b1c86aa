"""Datasets (files -> sample dicts) and DataModules (splits, loaders).

The sample dict's keys and shapes are documented once, in :mod:`deepi2p.datasets.sample`;
the data settings (:class:`Preprocessing`, :class:`Augmentation`) once, in
:mod:`deepi2p.datasets.settings`: every dataset reads its files and hands them
to these.
"""

from ..errors import DatasetError
from .datamodules import (
    KittiDataModule,
    KittiRawDataModule,
    MixedDataModule,
    OxfordDataModule,
    SyntheticDataModule,
)
from .kitti import KittiOdometry
from .kitti_io import (
    camera_from_calib,
    read_calib,
    read_poses,
    read_velodyne,
)
from .kitti_raw import KittiRaw
from .oxford import Oxford
from .photometric import PhotometricAugmentation
from .sample import SAMPLE_KEYS
from .settings import Augmentation, Preprocessing

__all__ = [
    "SAMPLE_KEYS",
    "Augmentation",
    "PhotometricAugmentation",
    "DatasetError",
    "KittiDataModule",
    "KittiOdometry",
    "KittiRaw",
    "KittiRawDataModule",
    "MixedDataModule",
    "Oxford",
    "OxfordDataModule",
    "Preprocessing",
    "SyntheticDataModule",
    "camera_from_calib",
    "read_calib",
    "read_poses",
    "read_velodyne",
]
