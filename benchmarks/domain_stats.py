"""Image and scan statistics of a synthetic world beside real KITTI frames.

Reads the frames of one or more KITTI-layout roots (``sequences/NN/image_2``
and ``velodyne``; a synthetic world of ``deepi2p synth`` or the shared real
sample) and compares what the network sees: the image's luma and colour, its
local contrast (gradient magnitude: blur and noise), the lidar's reflectance,
points per laser ring, ranges and heights, and how far camera 2 looks above
or below the ground (a plane fitted to the scan's ground points in its frame:
when it always looks up, the ground's tilt tells a network which way the
camera faces). Prints a table and writes a figure.
Not a test: run it by hand and copy the table into benchmarks/RESULTS.md.

    .venv/bin/python benchmarks/domain_stats.py --root real=../shared/data/kitti_real_sample \\
        --root synthetic=data/synthetic --out docs/figures/domain_stats.png

Rings: KITTI's scans (and the generator's) list each laser's points in firing
order, so a jump of more than pi in azimuth between consecutive points starts
the next ring.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from deepi2p.datasets.kitti_io import camera_from_calib, read_calib, read_velodyne


def frames(root: Path, limit: int) -> list[tuple[Path, Path]]:
    """Up to ``limit`` (image, scan) paths spread evenly over the root's sequences."""
    pairs = []
    for sequence in sorted((root / "sequences").iterdir()):
        for scan in sorted((sequence / "velodyne").glob("*.bin")):
            image = sequence / "image_2" / f"{scan.stem}.png"
            if image.exists():
                pairs.append((image, scan))
    if not pairs:
        raise SystemExit(f"{root}: no sequences/NN/velodyne/*.bin with an image_2 PNG beside it")
    pick = np.unique(np.linspace(0, len(pairs) - 1, min(limit, len(pairs))).round().astype(int))
    return [pairs[i] for i in pick]


def rings(scan: np.ndarray) -> np.ndarray:
    """Ring index ``(N,)`` of each point, from the azimuth jumps of a scan in firing order."""
    azimuth = np.arctan2(scan[:, 1], scan[:, 0])
    return np.concatenate([[0], np.cumsum(np.abs(np.diff(azimuth)) > np.pi)])


def camera_pitch(scan: np.ndarray, velo_to_cam: np.ndarray, seed: int = 0) -> float:
    """Degrees camera 2's optical axis points above the ground: the plane of
    the scan's points 1-2.5 m below the camera and 4-25 m from it (RANSAC,
    8 cm, then least squares ``y = a x + b z + c`` on its inliers, y down)."""
    camera = scan[:, :3] @ velo_to_cam[:3, :3].T + velo_to_cam[:3, 3]
    distance = np.hypot(camera[:, 0], camera[:, 2])
    ground = camera[(distance > 4) & (distance < 25) & (camera[:, 1] > 1.0) & (camera[:, 1] < 2.5)]
    rng, best = np.random.default_rng(seed), None
    for _ in range(200):
        a, b, c = ground[rng.choice(len(ground), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        inliers = np.abs((ground - a) @ normal) < 0.08 * (np.linalg.norm(normal) + 1e-12)
        best = inliers if best is None or inliers.sum() > best.sum() else best
    g = ground[best]
    slope = np.linalg.lstsq(np.column_stack([g[:, 0], g[:, 2], np.ones(len(g))]), g[:, 1], rcond=None)[0][1]
    # the ground ahead further below the camera (y grows with z): the camera looks up
    return float(np.degrees(np.arctan(slope)))


def statistics(pairs: list[tuple[Path, Path]]) -> dict[str, np.ndarray]:
    """Pooled samples of each statistic over ``pairs``."""
    out: dict[str, list] = {
        k: []
        for k in (
            "luma",
            "rgb_mean",
            "gradient",
            "reflectance",
            "ring_counts",
            "rings",
            "range",
            "height",
            "points",
            "zero_reflectance",
            "saturated",
            "pitch",
        )
    }
    for image_path, scan_path in pairs:
        image = cv2.cvtColor(cv2.imread(str(image_path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        # Both at KITTI's image size, so that gradients compare per pixel of the same field of view.
        image = cv2.resize(image, (1241, 376), interpolation=cv2.INTER_AREA)
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        out["luma"].append(gray.ravel()[::7])
        out["rgb_mean"].append(image.reshape(-1, 3).mean(0))
        out["saturated"].append(float((gray >= 250).mean()))
        gx, gy = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
        out["gradient"].append(np.hypot(gx, gy).ravel()[::7] / 8.0)
        scan = read_velodyne(scan_path)
        ring = rings(scan)
        out["reflectance"].append(scan[:, 3])
        out["zero_reflectance"].append(float((scan[:, 3] <= 0.0).mean()))
        counts = np.bincount(ring)
        out["ring_counts"].append(np.sort(counts)[::-1])
        out["rings"].append(len(counts))
        out["range"].append(np.linalg.norm(scan[:, :3], axis=1))
        out["height"].append(scan[:, 2])
        out["points"].append(len(scan))
        calib = scan_path.parents[1] / "calib.txt"
        out["pitch"].append(camera_pitch(scan, camera_from_calib(read_calib(calib), 2, calib)[1]))
    stacked = {
        k: np.concatenate(v) if k in ("luma", "gradient", "reflectance", "range", "height") else v
        for k, v in out.items()
    }
    width = max(len(c) for c in stacked["ring_counts"])
    stacked["ring_counts"] = np.nanmean(
        [np.pad(c.astype(float), (0, width - len(c)), constant_values=np.nan) for c in stacked["ring_counts"]], 0
    )
    return stacked


def summary(name: str, s: dict[str, np.ndarray]) -> str:
    q = lambda x, p: float(np.percentile(x, p))  # noqa: E731
    rgb = np.mean(s["rgb_mean"], 0)
    return (
        f"| {name} | {np.mean(s['points']):.0f} | {np.mean(s['rings']):.1f} | {q(s['range'], 50):.1f} / "
        f"{q(s['range'], 90):.1f} | {q(s['height'], 50):.2f} | {q(s['reflectance'], 50):.2f} / "
        f"{q(s['reflectance'], 90):.2f} | {100 * np.mean(s['zero_reflectance']):.1f}% | "
        f"{q(s['luma'], 50):.0f} / {q(s['luma'], 10):.0f}-{q(s['luma'], 90):.0f} | "
        f"{rgb[0]:.0f} {rgb[1]:.0f} {rgb[2]:.0f} | {100 * np.mean(s['saturated']):.1f}% | "
        f"{q(s['gradient'], 50):.1f} / {q(s['gradient'], 90):.1f} | {np.median(s['pitch']):+.2f} / "
        f"{np.std(s['pitch']):.2f} / {100 * np.mean(np.array(s['pitch']) > 0):.0f}% |"
    )


def figure(stats: dict[str, dict[str, np.ndarray]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    panels = [
        ("luma", "image luma (0-255)", np.linspace(0, 255, 52)),
        ("gradient", "image gradient magnitude (grey levels / px)", np.linspace(0, 40, 41)),
        ("reflectance", "lidar reflectance", np.linspace(0, 1, 51)),
        ("range", "lidar range (m)", np.linspace(0, 80, 41)),
        ("height", "lidar point height z (m, velodyne frame)", np.linspace(-3, 6, 46)),
    ]
    for ax, (key, title, bins) in zip(axes.ravel(), panels):
        for name, s in stats.items():
            ax.hist(
                np.clip(s[key], bins[0], bins[-1]), bins=bins, density=True, histtype="step", linewidth=1.5, label=name
            )
        ax.set_title(title, fontsize=10)
        ax.set_yticks([])
    ax = axes.ravel()[5]
    for name, s in stats.items():
        ax.plot(np.arange(1, len(s["ring_counts"]) + 1), s["ring_counts"], label=name)
    ax.set_title("points per ring, rings sorted by count", fontsize=10)
    ax.set_xlabel("ring rank")
    axes[0, 0].legend(fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    print(f"figure: {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--root",
        action="append",
        required=True,
        metavar="NAME=PATH",
        help="a KITTI-layout root and its label in the figure (repeat)",
    )
    parser.add_argument(
        "--frames", type=int, default=24, help="frames per root, spread over its sequences (default 24)"
    )
    parser.add_argument("--out", type=Path, default=None, help="figure path (PNG); none: table only")
    args = parser.parse_args()
    stats = {}
    for spec in args.root:
        name, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"--root {spec!r}: expected NAME=PATH")
        stats[name] = statistics(frames(Path(path), args.frames))
    print(
        "| data | points / scan | rings | range median / p90 (m) | height median (m) | reflectance median / p90 | "
        "reflectance 0 | luma median / p10-p90 | mean RGB | luma >= 250 | gradient median / p90 | "
        "camera over the ground median / sd (deg) / looking up |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, s in stats.items():
        print(summary(name, s))
    if args.out is not None:
        figure(stats, args.out)


if __name__ == "__main__":
    main()
