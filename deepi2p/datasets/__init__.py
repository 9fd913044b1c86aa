"""Datasets (files -> sample dicts) and DataModules (splits, loaders).

The sample dict's keys and shapes are documented once, in :mod:`deepi2p.datasets.sample`.
"""

from .datamodules import KittiDataModule, OxfordDataModule, SyntheticDataModule
from .kitti import KittiOdometry
from .kitti_io import DatasetError, camera_from_calib, read_calib, read_poses, read_velodyne
from .oxford import Oxford
from .sample import SAMPLE_KEYS

__all__ = [
    "SAMPLE_KEYS",
    "DatasetError",
    "KittiDataModule",
    "KittiOdometry",
    "Oxford",
    "OxfordDataModule",
    "SyntheticDataModule",
    "camera_from_calib",
    "read_calib",
    "read_poses",
    "read_velodyne",
]
