"""Files read and written whole: the images and depth maps the dataset
readers read, the one atomic writer every floor writes its files with (a
reader, or a run resumed after a crash, never sees half of one), and where
the shipped weights are installed."""

from __future__ import annotations

import io
import os
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from .errors import DatasetError, UserError

# The weights installed with the package (the synthetic world, then the shared real KITTI frames):
# what `deepi2p evaluate` and `deepi2p register` use when given no checkpoint,
# and InitWeights' checkpoint "shipped". Package data, so a wheel has them too.
SHIPPED_WEIGHTS = Path(resources.files(__package__) / "weights" / "deepi2p_synthetic_kitti.ckpt")


def shipped_weights() -> str:
    """The path of the shipped weights, or a :class:`UserError` when this install has none."""
    if not SHIPPED_WEIGHTS.is_file():
        raise UserError(f"{SHIPPED_WEIGHTS}: the shipped weights are not in this install; give a checkpoint")
    return str(SHIPPED_WEIGHTS)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` (its folder made if needed) through a
    temporary file in the same folder, flushed to disk, and ``os.replace``:
    ``path`` is either absent, its old content, or all of ``data``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(temporary, "wb") as file:
        file.write(data)
        file.flush()
        os.fsync(file.fileno())
    os.replace(temporary, path)


def read_image(path: Path) -> np.ndarray:
    """An image file as ``(H, W, 3)`` uint8 RGB."""
    if not path.is_file():
        raise DatasetError(f"{path}: image not found")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: unreadable image (truncated or not an image)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(path: Path, scale: float = 256.0) -> np.ndarray:
    """A depth PNG as KITTI stores depth (uint16, metres x ``scale``, 0 where
    unknown) as ``(H, W)`` float32 metres, 0 where unknown."""
    if not path.is_file():
        raise DatasetError(
            f"{path}: depth map not found (a synthetic world writes depth_2/ with `deepi2p synth --depth`)"
        )
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise DatasetError(f"{path}: unreadable depth map (truncated or not an image)")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise DatasetError(
            f"{path}: a depth map is a one-channel uint16 PNG (metres x {scale:g}), not {depth.dtype} {depth.shape}"
        )
    return depth.astype(np.float32) / np.float32(scale)


def save_atomic(path: Path, array: np.ndarray) -> None:
    """``np.save`` of ``array`` to ``path`` with :func:`write_atomic`."""
    buffer = io.BytesIO()
    np.save(buffer, array)
    write_atomic(path, buffer.getvalue())
