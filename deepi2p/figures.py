"""Figures in the paper's style, written as PNG files.

- :func:`classification_figure`: frustum classification (Fig. 5 colours):
  green = inside, predicted inside; yellow = inside, predicted outside;
  red = outside, predicted inside; blue = outside, predicted outside. Left the
  image with the points that truly project into it, right a bird's-eye view
  (camera x-z plane) of every point.
- :func:`error_histograms`: RTE / RRE histograms per solver (Fig. 4).
- :func:`projection_figure`: a scan projected into its image with a pose,
  coloured by depth (``deepi2p register``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .geometry import project_points_masked, transform_points

FIG5_COLOURS = {
    "true_inside": (0.0, 0.75, 0.0),
    "missed_inside": (1.0, 0.85, 0.0),
    "false_inside": (0.9, 0.0, 0.0),
    "true_outside": (0.1, 0.3, 1.0),
}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _image_hwc(image: torch.Tensor) -> np.ndarray:
    return image.detach().cpu().permute(1, 2, 0).clamp(0, 1).numpy()


def classification_figure(
    image: torch.Tensor,
    points: torch.Tensor,
    G_gt: torch.Tensor,
    K: torch.Tensor,
    frustum_label: torch.Tensor,
    frustum_pred: torch.Tensor,
    path: str | Path,
    title: str = "",
) -> Path:
    """Fig. 5 for one sample: ``image (3, H, W)``, ``points (N, 3)`` in the cloud
    frame, ``G_gt (4, 4)``, ``K (3, 3)``, ground truth and predicted inside masks ``(N,)``."""
    plt = _pyplot()
    label = frustum_label.bool().cpu()
    pred = frustum_pred.bool().cpu()
    cam = transform_points(G_gt.double().cpu(), points.double().cpu())
    uv, _ = project_points_masked(cam, K.double().cpu())
    classes = {
        "true_inside": label & pred,
        "missed_inside": label & ~pred,
        "false_inside": ~label & pred,
        "true_outside": ~label & ~pred,
    }
    fig, (ax_img, ax_bev) = plt.subplots(1, 2, figsize=(14, 4), gridspec_kw={"width_ratios": [2.2, 1]})
    ax_img.imshow(_image_hwc(image))
    for name in ("true_inside", "missed_inside"):
        mask = classes[name].numpy()
        ax_img.scatter(uv[mask, 0], uv[mask, 1], s=1, c=[FIG5_COLOURS[name]], label=name.replace("_", " "))
    ax_img.set_axis_off()
    ax_img.set_title(title or "frustum classification")
    for name, mask in classes.items():
        mask = mask.numpy()
        ax_bev.scatter(cam[mask, 0], cam[mask, 2], s=0.5, c=[FIG5_COLOURS[name]], label=f"{name.replace('_', ' ')} ({mask.sum()})")
    ax_bev.set_aspect("equal")
    ax_bev.set_xlabel("camera x (m)")
    ax_bev.set_ylabel("camera z (m)")
    ax_bev.legend(fontsize=7, markerscale=8, loc="upper right")
    return _save(fig, path)


def error_histograms(errors: dict[str, dict[str, np.ndarray]], path: str | Path, bins: int = 30) -> Path:
    """Fig. 4: RTE and RRE histograms; ``errors[solver] = {"rte": (n,), "rre": (n,)}``.

    Failed solves (infinite errors) are counted in the last bin, not dropped."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
    for ax, key, unit, top in ((axes[0], "rte", "m", 10.0), (axes[1], "rre", "deg", 30.0)):
        for solver, values in errors.items():
            values = np.nan_to_num(np.asarray(values[key], dtype=np.float64), nan=np.inf)
            ax.hist(np.minimum(values, top), bins=bins, range=(0, top), histtype="step", linewidth=1.5, label=solver)
        ax.set_xlabel(f"{key.upper()} ({unit}, last bin >= {top:g})")
        ax.set_ylabel("pairs")
        ax.legend(fontsize=7)
    return _save(fig, path)


def projection_figure(image: torch.Tensor, points: torch.Tensor, G: torch.Tensor, K: torch.Tensor, path: str | Path, title: str = "") -> Path:
    """``points (N, 3)`` seen through pose ``G (4, 4)`` and ``K (3, 3)`` on ``image (3, H, W)``, coloured by depth."""
    plt = _pyplot()
    cam = transform_points(G.double().cpu(), points.double().cpu())
    uv, front = project_points_masked(cam, K.double().cpu())
    H, W = image.shape[-2:]
    keep = (front & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)).numpy()
    fig, ax = plt.subplots(figsize=(12, 12 * H / W + 0.6))
    ax.imshow(_image_hwc(image))
    scatter = ax.scatter(uv[keep, 0], uv[keep, 1], s=1.5, c=cam[keep, 2], cmap="jet", vmin=0, vmax=float(np.percentile(cam[keep, 2], 95)) if keep.any() else 1)
    fig.colorbar(scatter, ax=ax, fraction=0.02, label="depth (m)")
    ax.set_axis_off()
    ax.set_title(title or f"{int(keep.sum())} points in the image")
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.tight_layout()
    fig.savefig(tmp, dpi=110)
    _pyplot().close(fig)
    tmp.replace(path)
    return path
