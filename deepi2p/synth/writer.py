"""Writing a synthetic world in the KITTI Odometry layout (docs/conventions.md).

Every file is written to a hidden temporary name in its own folder and moved
into place with ``os.replace``, so an interrupted run leaves only complete
files (and hidden ``.*.tmp`` leftovers that readers ignore and ``resume``
deletes). A frame is complete when its scan and images (and preview and
depth maps, when asked for) exist; ``resume`` renders only the others.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..files import write_atomic
from .render import Frame, SequenceWorld, SynthConfig, build_world, check_number, render_frame
from .scene import Density

MANIFEST = "synth.json"
# What generate writes directly under the output folder; --overwrite removes exactly these.
OWN_ENTRIES = ("sequences", "poses", "preview", MANIFEST)
_CHUNK = 8  # frames per task handed to a worker process
PREVIEW_DEPTH = 50.0  # metres that span the preview's colour map
CAMERAS = (2, 3)  # the colour cameras a world can render: left (always) and right
DEPTH_SCALE = 256.0  # KITTI's depth PNGs: uint16 metres x 256, 0 where nothing is hit (sky)


def _matrix_line(name: str, matrix: np.ndarray) -> str:
    return f"{name}: " + " ".join(f"{v:.12e}" for v in np.asarray(matrix).ravel()) + "\n"


def calib_text(world: SequenceWorld) -> str:
    """``calib.txt``: P0..P3 and Tr (velodyne -> rectified camera 0), 12 numbers each."""
    lines = [_matrix_line(f"P{k}", P) for k, P in enumerate(world.calibration.P)]
    return "".join(lines) + _matrix_line("Tr", world.calibration.Tr)


def poses_text(world: SequenceWorld) -> str:
    """``poses/XX.txt``: per frame the 3x4 pose of camera 0 -> world, where the
    world is camera 0 of the first frame (as in KITTI)."""
    Tr = np.vstack([world.calibration.Tr, [0.0, 0.0, 0.0, 1.0]])
    T_world_cam0 = world.T_world_velo @ np.linalg.inv(Tr)
    poses = np.linalg.inv(T_world_cam0[0]) @ T_world_cam0
    return "".join(" ".join(f"{v:.12e}" for v in pose[:3].ravel()) + "\n" for pose in poses)


def preview_overlay(frame: Frame, world: SequenceWorld) -> np.ndarray:
    """The frame's image ``(H, W, 3)`` uint8 RGB, dimmed, with its scan points
    projected by ``P2 @ Tr`` drawn as 2x2 dots coloured by depth (red near, blue
    at :data:`PREVIEW_DEPTH` and beyond), nearer points on top."""
    P2 = world.calibration.P[2] @ np.vstack([world.calibration.Tr, [0.0, 0.0, 0.0, 1.0]])
    uvw = np.column_stack([frame.scan[:, :3], np.ones(len(frame.scan))]) @ P2.T
    z = uvw[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = np.round(uvw[:, 0] / z), np.round(uvw[:, 1] / z)
    height, width = frame.image.shape[:2]
    inside = (z > 0.1) & (u >= 0) & (u < width - 1) & (v >= 0) & (v < height - 1)
    order = np.argsort(-z[inside])
    u, v, z = u[inside][order].astype(int), v[inside][order].astype(int), z[inside][order]
    level = np.clip(255 * (1 - z / PREVIEW_DEPTH), 0, 255).astype(np.uint8)
    colours = cv2.applyColorMap(level[:, None], cv2.COLORMAP_JET)[:, 0, ::-1]
    overlay = (frame.image * 0.6).astype(np.uint8)
    for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):
        overlay[v + dv, u + du] = colours
    return overlay


@functools.lru_cache(maxsize=4)
def _world(seed: int, sequence: int, frames: int, config: SynthConfig) -> SequenceWorld:
    return build_world(seed, sequence, frames, config)


def _frame_paths(
    out: Path, sequence: int, index: int, cameras: tuple[int, ...], depth: bool, preview: bool
) -> dict[str, Path]:
    """The files frame ``index`` is written to, by name (``velodyne``, ``image_2``, ``depth_3``, ``preview``...)."""
    folder = out / "sequences" / f"{sequence:02d}"
    paths = {"velodyne": folder / "velodyne" / f"{index:06d}.bin"}
    for camera in cameras:
        paths[f"image_{camera}"] = folder / f"image_{camera}" / f"{index:06d}.png"
        if depth:
            paths[f"depth_{camera}"] = folder / f"depth_{camera}" / f"{index:06d}.png"
    if preview:
        paths["preview"] = out / "preview" / f"{sequence:02d}_{index:06d}.png"
    return paths


def depth_png(pixel_depth: np.ndarray, world: SequenceWorld) -> bytes:
    """A camera's depth map as KITTI stores depth: a uint16 PNG of the depth
    along the optical axis (camera z, not the distance along the ray) in
    metres x :data:`DEPTH_SCALE`, 0 where the pixel sees the sky."""
    z = pixel_depth * world.camera_rays[2]
    z = np.where(np.isfinite(z), np.clip(z * DEPTH_SCALE + 0.5, 0, 65535), 0).astype(np.uint16)
    ok, data = cv2.imencode(".png", z)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def _png(image_rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image_rgb[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def _write_frames(
    out: Path,
    seed: int,
    sequence: int,
    frames: int,
    config: SynthConfig,
    indices: list[int],
    previews: frozenset[int],
    depth: bool = False,
    cameras: tuple[int, ...] = (2,),
) -> int:
    """Render and write frames ``indices`` of one sequence; returns how many (a worker's task)."""
    world = _world(seed, sequence, frames, config)
    for index in indices:
        frame = render_frame(world, index, right=3 in cameras)
        views = {2: frame, 3: frame.right}
        for name, path in _frame_paths(out, sequence, index, cameras, depth, index in previews).items():
            if name == "velodyne":
                data = frame.scan.tobytes()
            elif name == "preview":
                data = _png(preview_overlay(frame, world))
            else:
                view = views[int(name[-1])]
                data = _png(view.image) if name.startswith("image") else depth_png(view.pixel_depth, world)
            write_atomic(path, data)
    return len(indices)


def _manifest(
    seed: int, sequences: int, frames: int, config: SynthConfig, depth: bool = False, cameras: tuple[int, ...] = (2,)
) -> dict:
    manifest = {
        "generator": "deepi2p.synth",
        "format": 1,
        "seed": seed,
        "sequences": sequences,
        "frames": frames,
        "config": dataclasses.asdict(config),
    }
    # Only when not the default: a grid world of camera 2 without depth maps keeps the manifest it always had.
    if config.layout == "grid":
        del manifest["config"]["layout"]
    if depth:
        manifest["depth"] = True
    if tuple(cameras) != (2,):
        manifest["cameras"] = list(cameras)
    return manifest


def read_manifest(root: str | Path) -> dict | None:
    """The ``synth.json`` of the world in ``root``; ``None`` when it is missing or unreadable."""
    try:
        manifest = json.loads((Path(root) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return manifest if isinstance(manifest, dict) else None


def has_depth(root: str | Path) -> bool:
    """Whether the world in ``root`` was written with depth maps (``--depth``)."""
    return bool((read_manifest(root) or {}).get("depth"))


def rendered_cameras(root: str | Path) -> list[int]:
    """The colour cameras the world in ``root`` was rendered for (``--cameras``; 2 alone by default)."""
    return list((read_manifest(root) or {}).get("cameras", [2]))


def sensor_settings(root: str | Path) -> tuple[bool, float, str] | None:
    """``(realism, clutter density, layout)`` of the world in ``root`` (``None``:
    no readable manifest, or no config in it); a config without those options
    reads as no realism, no clutter and the street grid."""
    config = (read_manifest(root) or {}).get("config")
    if not isinstance(config, dict):
        return None
    return (
        bool(config.get("realism", False)),
        float(config.get("density", {}).get("clutter", 0.0)),
        str(config.get("layout", "grid")),
    )


def _prepare(out: Path, manifest: dict, overwrite: bool, resume: bool) -> None:
    """Check the output folder against overwrite / resume and make it ready; touches nothing outside ``out``."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a folder")
    if not (out.is_dir() and any(out.iterdir())):
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / MANIFEST, json.dumps(manifest, indent=2).encode())
        return
    if resume:
        previous = read_manifest(out)
        if previous is None:
            raise FileExistsError(f"--resume: {out} has no readable {MANIFEST}, so it is not a run of deepi2p synth")
        changed = sorted(k for k in manifest.keys() | previous.keys() if previous.get(k) != manifest.get(k))
        if changed:
            raise ValueError(
                f"--resume: {out} was generated with different settings ({', '.join(changed)}); "
                "rerun with the same options, or pass --overwrite instead"
            )
        # Leftovers of interrupted writes, only in the folders this module writes to.
        folders = [
            out,
            out / "poses",
            out / "preview",
            *out.glob("sequences/*/"),
            *out.glob("sequences/*/velodyne"),
            *(
                path
                for camera in CAMERAS
                for kind in ("image", "depth")
                for path in out.glob(f"sequences/*/{kind}_{camera}")
            ),
        ]
        for stale in (path for folder in folders for path in folder.glob(".*.tmp")):
            if stale.is_file() and not stale.is_symlink():
                stale.unlink()
        return
    if not overwrite:
        raise FileExistsError(
            f"--out {out} is not empty: pass --overwrite to replace a previous world "
            "or --resume to continue an interrupted run"
        )
    for name in OWN_ENTRIES:
        entry = out / name
        if entry.is_symlink() or entry.is_file():
            entry.unlink()  # a link is removed, never followed
        elif entry.is_dir():
            shutil.rmtree(entry)
    write_atomic(out / MANIFEST, json.dumps(manifest, indent=2).encode())


def generate(
    out: str | Path,
    sequences: int = 2,
    frames: int = 200,
    seed: int = 0,
    config: SynthConfig = SynthConfig(),
    *,
    overwrite: bool = False,
    resume: bool = False,
    preview: int = 0,
    workers: int = 1,
    progress: bool = True,
    depth: bool = False,
    cameras: tuple[int, ...] = (2,),
) -> Path:
    """Write ``sequences`` sequences of ``frames`` frames of the world of ``seed``
    to ``out`` in the KITTI Odometry layout; returns ``out``.

    ``out`` must be absent or empty unless ``overwrite`` (which first removes
    the entries a previous run wrote: ``sequences/``, ``poses/``, ``preview/``,
    ``synth.json``, and nothing else) or ``resume`` (which continues a run of
    the same settings, keeping its complete frames). ``preview`` frames per
    sequence, evenly spaced, also get a scan-on-image overlay in
    ``out/preview/XX_NNNNNN.png``. ``cameras`` ``(2, 3)`` also renders the
    right colour camera to ``image_3/`` (KITTI's baseline, ``P3`` of
    ``calib.txt``); camera 2's images and the scans are the same bytes either
    way. ``depth`` also writes each camera's depth maps to
    ``sequences/XX/depth_<camera>/NNNNNN.png`` (:func:`depth_png`), what a
    depth network trains on. ``workers`` processes render in parallel;
    the bytes written do not depend on it. Bad arguments raise ``ValueError``
    naming the CLI option; a refused output folder raises ``FileExistsError``.
    """
    check_number("--sequences", sequences, 1, 100, int)
    check_number("--frames", frames, 1, 999_999, int)
    check_number("--seed", seed, 0, 2**32 - 1, int)
    check_number("--preview", preview, 0, frames, int)
    check_number("--workers", workers, 1, 256, int)
    if not isinstance(config, SynthConfig) or not isinstance(config.density, Density):
        raise ValueError(f"config must be a SynthConfig with a Density, got {config!r}")
    config.validate()
    cameras = tuple(sorted(set(cameras)))
    if cameras not in ((2,), (2, 3)):
        raise ValueError(f"--cameras must be 2 or 2 3 (the left colour camera, and the right one), got {list(cameras)}")
    if overwrite and resume:
        raise ValueError("--overwrite and --resume exclude each other")
    out = Path(out)
    _prepare(out, _manifest(seed, sequences, frames, config, depth, cameras), overwrite, resume)

    previews = frozenset(np.unique(np.linspace(0, frames - 1, preview).round().astype(int)).tolist())
    tasks, done = [], 0
    for sequence in range(sequences):
        folder = out / "sequences" / f"{sequence:02d}"
        for path in _frame_paths(out, sequence, 0, cameras, depth, preview=False).values():
            path.parent.mkdir(parents=True, exist_ok=True)
        (out / "poses").mkdir(exist_ok=True)
        if previews:
            (out / "preview").mkdir(exist_ok=True)
        world = _world(seed, sequence, frames, config)
        write_atomic(folder / "calib.txt", calib_text(world).encode())
        write_atomic(out / "poses" / f"{sequence:02d}.txt", poses_text(world).encode())
        todo = []
        for i in range(frames):
            if not all(
                path.is_file() for path in _frame_paths(out, sequence, i, cameras, depth, i in previews).values()
            ):
                todo.append(i)
        done += frames - len(todo)
        tasks += [(sequence, todo[k : k + _CHUNK]) for k in range(0, len(todo), _CHUNK)]

    with tqdm(total=sequences * frames, initial=done, desc="deepi2p synth", unit="frame", disable=not progress) as bar:
        if workers == 1 or len(tasks) <= 1:
            for sequence, indices in tasks:
                bar.update(_write_frames(out, seed, sequence, frames, config, indices, previews, depth, cameras))
        else:
            # spawn, not fork: the parent may hold threads (torch, tqdm) that a fork would copy mid-lock.
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
                jobs = [
                    pool.submit(_write_frames, out, seed, sequence, frames, config, indices, previews, depth, cameras)
                    for sequence, indices in tasks
                ]
                try:
                    for job in as_completed(jobs):
                        bar.update(job.result())
                except BaseException:
                    for job in jobs:  # a failed or interrupted run stops at the chunks already started
                        job.cancel()
                    raise
    return out
